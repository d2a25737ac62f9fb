//! The foreign-peer attack, as a test: a patient behind a site router (`netem-relay router`,
//! the shipped `configs/zenoh/router-patient.json5`: QUIC with client certificates only, the default-deny list
//! made from the keys module) on loopback, and clients opened by this test with the
//! dev-CA's certificates:
//!
//! - without a certificate, and with a certificate of another CA that claims to be the
//!   console, the client cannot connect;
//! - with a valid certificate of an unknown identity (`intruder`), or of a read-only one
//!   (`dashboard`), forged in-limit commands and a reset are denied: the arm does not move
//!   and the router counts the denials;
//! - the same forged commands from the relay's identity, which may put them, do move the
//!   arm (so the attack would work without the list, and the test can fail);
//! - the dashboard node itself (`master-console top --plain`, the shipped dashboard config)
//!   reads the patient's mode, feedback and status through the same router.

use std::process::Command;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use teleop_e2e::{binary, dev_ca, mtls_client_config, quic_endpoint, workspace_file, Proc};
use teleop_protocol::keys::SessionKeys;
use teleop_protocol::pose::BimanualDelta;
use teleop_protocol::wire::{flags, Message, ResetRequest, SurgeonCommand};
use zenoh::Wait;

const SESSION: u32 = 9;

/// The last feedback seen: (head_seq, PSM1 x in m).
type Seen = Arc<Mutex<Option<(u64, f64)>>>;

/// Forged commands: 1 s at 250 Hz, each moving PSM1 +40 µm (10 mm in all), in limits, with
/// a fresh stream id, on both command keys; and a reset.
fn forge(session: &zenoh::Session, keys: &SessionKeys, stream_id: u64) -> usize {
    let mut denied_or_sent = 0;
    let mut delta = BimanualDelta::zero();
    delta.arms[0].delta_position_m.x = 40e-6;
    let reset = Message::ResetRequest(ResetRequest { session_id: SESSION, request_id: 7, time_ns: 1 });
    session.put(keys.reset.clone(), reset.encode()).wait().expect("a put is queued, allowed or not");
    for seq in 1..=250u64 {
        let cmd = Message::SurgeonCommand(SurgeonCommand {
            session_id: SESSION,
            stream_id,
            seq,
            sent_ns: 0,
            flags: flags::PEDAL_ENGAGED,
            delta,
        });
        for key in [&keys.patient_cmd, &keys.console_cmd] {
            session.put(key.clone(), cmd.encode()).wait().expect("a put is queued, allowed or not");
            denied_or_sent += 1;
        }
        std::thread::sleep(Duration::from_millis(4));
    }
    denied_or_sent
}

fn wait_for(what: &str, timeout: Duration, mut ok: impl FnMut() -> bool) {
    let until = Instant::now() + timeout;
    while !ok() {
        assert!(Instant::now() < until, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn a_foreign_peer_cannot_move_the_arm_or_reset_it() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let certs = d.join("certs");
    dev_ca(&certs, &[]);
    dev_ca(&certs, &["intruder"]);
    let other_ca = d.join("other-ca");
    dev_ca(&other_ca, &["console"]);
    // A free UDP port on loopback for the router's QUIC listener.
    let port = std::net::UdpSocket::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let ep = quic_endpoint(port);

    let mut router = Proc::spawn(
        "router",
        Command::new(binary("netem-relay"))
            .current_dir(d)
            .args(["router", "--router-identity", "router-patient", "--listen", &ep, "--zenoh-config"])
            .arg(workspace_file("configs/zenoh/router-patient.json5")),
        d,
    );
    let mut patient = Proc::spawn(
        "patient",
        Command::new(binary("patient-side"))
            .current_dir(d)
            .args(["run", "--session", &SESSION.to_string(), "--duration-s", "60", "--connect", &ep, "--zenoh-config"])
            .arg(workspace_file("configs/zenoh/patient.json5")),
        d,
    );
    let keys = SessionKeys::new(SESSION);
    let ca = certs.join("ca.pem");

    // Refused at the door: no certificate; a certificate of another CA claiming the console.
    let no_cert = zenoh::open(mtls_client_config(&certs, &ca, None, &ep)).wait();
    assert!(no_cert.is_err(), "a client without a certificate opened a session");
    let forged_ca = zenoh::open(mtls_client_config(&other_ca, &ca, Some("console"), &ep)).wait();
    assert!(forged_ca.is_err(), "a console certificate of another CA was accepted");

    // The dashboard's identity reads the feedback: what the arm does.
    let dashboard = zenoh::open(mtls_client_config(&certs, &ca, Some("dashboard"), &ep)).wait().expect("dashboard");
    let seen: Seen = Arc::default();
    let sink = seen.clone();
    let _feedback = dashboard
        .declare_subscriber(keys.feedback.clone())
        .callback(move |s| {
            if let Ok(Message::RobotFeedback(f)) = Message::decode(&s.payload().to_bytes()) {
                *sink.lock().unwrap() = Some((f.head_seq, f.measured[0].position_m.x));
            }
        })
        .wait()
        .expect("feedback subscriber");
    wait_for("feedback through the router", Duration::from_secs(30), || seen.lock().unwrap().is_some());
    let (head0, x0) = seen.lock().unwrap().unwrap();
    assert_eq!(head0, 0, "the patient executed commands before any console");

    // Inside, but not allowed: an unknown identity, then the read-only dashboard.
    let intruder = zenoh::open(mtls_client_config(&certs, &ca, Some("intruder"), &ep)).wait().expect("intruder");
    assert!(forge(&intruder, &keys, 0xBAD) > 0);
    assert!(forge(&dashboard, &keys, 0xBAD2) > 0);
    std::thread::sleep(Duration::from_millis(500));
    let (head1, x1) = seen.lock().unwrap().unwrap();
    assert_eq!(head1, 0, "a forged command was executed");
    assert!((x1 - x0).abs() < 1e-4, "PSM1 moved {:.3} mm under forged commands", (x1 - x0) * 1e3);

    // The control: the relay's identity may put patient commands, and the same forgery moves the arm.
    let relay = zenoh::open(mtls_client_config(&certs, &ca, Some("relay"), &ep)).wait().expect("relay identity");
    forge(&relay, &keys, 0x600D);
    wait_for("the relay identity's commands to execute", Duration::from_secs(10), || {
        seen.lock().unwrap().is_some_and(|(h, _)| h > 0)
    });
    let (head2, x2) = seen.lock().unwrap().unwrap();
    assert!(x2 - x0 > 5e-3, "PSM1 moved only {:.3} mm under the relay's commands (head {head2})", (x2 - x0) * 1e3);

    // The real dashboard node over the same door: `master-console top --plain` with the
    // shipped dashboard config (QUIC, the dashboard's certificate) reads the patient's mode,
    // feedback and status through the router.
    let mut top = Proc::spawn(
        "top",
        Command::new(binary("master-console"))
            .current_dir(d)
            .args(["top", "--plain", "--session", &SESSION.to_string(), "--duration-s", "5", "--connect", &ep])
            .arg("--zenoh-config")
            .arg(workspace_file("configs/zenoh/dashboard.json5")),
        d,
    );
    assert!(top.wait(Duration::from_secs(30)).success(), "top:\n{}", top.log());
    let lines = top.stdout_text();
    assert!(
        lines.lines().any(|l| !l.starts_with("unknown") && l.contains("| feedback ") && l.contains("T_switch")),
        "the dashboard saw no mode, feedback and status over QUIC:\n{lines}\nlog:\n{}",
        top.log()
    );

    for s in [intruder, relay, dashboard] {
        s.close().wait().expect("close");
    }
    patient.terminate();
    router.terminate();
    assert!(patient.wait(Duration::from_secs(30)).success(), "patient:\n{}", patient.log());
    assert!(router.wait(Duration::from_secs(30)).success(), "router:\n{}", router.log());
    let stats = router.stdout_json();
    assert_eq!(stats["acl"], true, "{stats:#}");
    assert_eq!(stats["mtls_only"], true, "{stats:#}");
    assert!(stats["acl_unknown_identities"].as_u64().unwrap() >= 1, "the intruder was not seen: {stats:#}");
    assert!(stats["acl_denied"].as_u64().unwrap() > 0, "no denial counted: {stats:#}");
    assert!(router.log().contains("access-control denials"), "router log:\n{}", router.log());
    let summary = patient.stdout_json();
    assert_eq!(summary["resets_received"], 0, "a forged reset arrived: {summary:#}");
}
