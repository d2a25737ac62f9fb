//! `deploy/two-site.sh` end to end: a console site and a patient site in network namespaces,
//! joined through a WAN namespace where the relay runs, each site behind its router
//! (`netem-relay router`), every link QUIC with client certificates (mutual TLS 1.3), the
//! access-control list on.
//! The session must run as the one-machine launcher's does (the outage's E-Stop, left only
//! by the reset), over mutual TLS only, with no legitimate message denied by the list.
//!
//! Needs root and `ip netns`; where namespaces are not permitted the script exits 77 and
//! this test skips, unless `TELEOP_REQUIRE_NETNS=1` (set by `.ci/run`).

use teleop_e2e::{assert_no_two_site_namespaces_left, run_two_site, stop_in_place_config, two_site_command};

#[test]
fn a_two_site_session_runs_over_mutual_tls_behind_the_access_control_list() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("session");
    let config = stop_in_place_config(tmp.path());
    let mut cmd = two_site_command("32", &out, &config);
    cmd.arg("--no-report");
    if run_two_site("two_site_e2e", &mut cmd, &out, &["router-patient.log", "patient.log", "console.log"]).is_none() {
        return;
    }
    let log = |name: &str| std::fs::read_to_string(out.join(name)).unwrap_or_default();
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).expect("summary.json")).unwrap();
    let ctx = || format!("summary:\n{s:#}\nrouter-console:\n{}", log("router-console.log"));
    assert_eq!(s["tls"], true, "{}", ctx());
    for router in ["router-console", "router-patient"] {
        let r = &s["routers"][router];
        assert_eq!(r["acl"], true, "{}", ctx());
        assert_eq!(r["acl_denied"], 0, "{router} denied a legitimate message: {}", ctx());
        assert!(r["listen"].as_array().unwrap().iter().all(|e| e.as_str().unwrap().starts_with("quic/")), "{}", ctx());
    }
    // Commands crossed both routers and the relay; feedback came back to the console.
    let p = &s["packets"];
    assert!(p["patient_received"].as_u64().unwrap() > 5000, "{}", ctx());
    assert!(p["dropped_outage"].as_u64().unwrap() > 1000, "{}", ctx());
    let visited: Vec<&str> = s["modes_visited"].as_array().unwrap().iter().map(|m| m.as_str().unwrap()).collect();
    assert!(visited.contains(&"e_stop"), "{}", ctx());
    assert_eq!(s["reset"]["estop_left_by_reset"], true, "{}", ctx());
    assert_eq!(s["reset"]["estop_left_only_by_reset"], true, "{}", ctx());
    assert_no_two_site_namespaces_left();
}
