//! Faults between the two sites, as tests (`deploy/two-site.sh --fault`): the patient site's
//! WAN link down and up (`ip link set down`), a restart of the patient site's router, and
//! `kill -9` of the relay, the console and the patient, one after the other in one session,
//! each started again by the script (the patient with `--start-in-estop`).
//!
//! Each time: the patient goes to E-Stop and holds there (the arm does not move) until the
//! surgeon's reset, which comes only after the fault ended, and the session then resumes; the
//! arm stays inside its envelope; the recording of every killed node is readable up to its
//! last flush before the kill.
//!
//! Needs root and `ip netns`, as `two_site_e2e` (skips on exit 77 unless
//! `TELEOP_REQUIRE_NETNS=1`).

use std::path::Path;
use std::process::Command;

use teleop_e2e::{
    assert_no_two_site_namespaces_left, run_two_site, stop_in_place_config, two_site_command, workspace_file,
};
use teleop_record::records::{self, ModeEventRecord, PatientStateRecord};
use teleop_record::{read_recording, Recorder, RecordingContents};

/// The faults, seconds after the console starts, spaced so that each one's E-Stop is reset
/// before the next: (spec, what ends it in faults.jsonl).
const FAULTS: [(&str, &str); 4] = [
    ("link-down@4+4", "link-up"),
    ("kill@16:router-patient", "restart"),
    ("kill@27:relay+4", "restart"),
    ("kill@38:console+4", "restart"),
];
const PATIENT_KILL: &str = "kill@49:patient";
const DURATION_S: &str = "58";

/// One line of faults.jsonl.
struct Done {
    fault: String,
    node: String,
    unix_ns: u64,
}

fn faults_done(out: &Path) -> Vec<Done> {
    let text = std::fs::read_to_string(out.join("faults.jsonl")).expect("faults.jsonl");
    text.lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).expect("a JSON line");
            assert_eq!(v["was_running"], true, "the node had exited before its fault: {l}");
            Done {
                fault: v["fault"].as_str().unwrap().into(),
                node: v["node"].as_str().unwrap().into(),
                unix_ns: (v["unix_s"].as_f64().unwrap() * 1e9) as u64,
            }
        })
        .collect()
}

fn mode_events(rec: &RecordingContents) -> Vec<(u64, ModeEventRecord)> {
    rec.records(&records::PATIENT_MODE_EVENT).map(|r| r.expect("a mode event")).collect()
}

fn states(rec: &RecordingContents) -> Vec<(u64, PatientStateRecord)> {
    rec.records(&records::PATIENT_STATE).map(|r| r.expect("a state record")).collect()
}

/// The box half extents the patient ran with (its effective config, in the recording).
fn envelope_half_extent_m(rec: &RecordingContents) -> [f64; 3] {
    let cfg: toml::Value = rec.metadata["config_effective_toml"].parse().expect("config_effective_toml");
    let e = cfg["robot"]["envelope"]["workspace_half_extent_m"].as_array().expect("workspace_half_extent_m");
    [0, 1, 2].map(|i| e[i].as_float().unwrap())
}

/// Every state inside the envelope's box around each arm's first (home) position: the
/// reference exactly, the measured tool within 2 mm of tracking error.
fn assert_inside_envelope(rec: &RecordingContents, what: &str) {
    let half = envelope_half_extent_m(rec);
    let st = states(rec);
    let home: Vec<[f64; 3]> = st[0].1.arms.iter().map(|a| a.reference_m).collect();
    for (t, s) in &st {
        for (arm, a) in s.arms.iter().enumerate() {
            for i in 0..3 {
                let (r, m) = (a.reference_m[i] - home[arm][i], a.measured_m[i] - home[arm][i]);
                assert!(
                    r.abs() <= half[i] + 1e-9 && m.abs() <= half[i] + 2e-3,
                    "{what}: arm {arm} axis {i} at {t}: {a:?}"
                );
            }
        }
    }
}

/// Largest tool displacement (m) of any arm over the states in `[from_ns, to_ns]`.
fn largest_motion_m(st: &[(u64, PatientStateRecord)], from_ns: u64, to_ns: u64) -> f64 {
    let held: Vec<&PatientStateRecord> =
        st.iter().filter(|(t, _)| (from_ns..=to_ns).contains(t)).map(|(_, s)| s).collect();
    assert!(held.len() > 10, "too few states in the window ({})", held.len());
    let first = held[0];
    held.iter()
        .flat_map(|s| s.arms.iter().zip(&first.arms))
        .map(|(a, f)| (0..3).map(|i| (a.measured_m[i] - f.measured_m[i]).powi(2)).sum::<f64>().sqrt())
        .fold(0.0, f64::max)
}

/// Commands executed from the surgeon's stream in `[from_ns, to_ns]`.
fn surgeon_commands(rec: &RecordingContents, from_ns: u64, to_ns: u64) -> usize {
    rec.records(&records::COMMAND_EXECUTED)
        .map(|r| r.expect("an executed command"))
        .filter(|(t, c)| (from_ns..=to_ns).contains(t) && c.mode == "teleoperation")
        .count()
}

/// The killed node's recording is readable up to its last flush before the kill.
fn assert_cut_at_kill(path: &Path, kill_ns: u64) -> RecordingContents {
    let rec = read_recording(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let last = rec.messages.iter().map(|m| m.log_time_ns).max().expect("messages");
    let lost_ns = kill_ns.saturating_sub(last);
    let allowed_ns = Recorder::FLUSH_PERIOD.as_nanos() as u64 + 300_000_000;
    assert!(
        lost_ns <= allowed_ns,
        "{}: the last message is {} ms before the kill",
        path.display(),
        lost_ns / 1_000_000
    );
    rec
}

/// For each fault: one E-Stop entered after it, held while latched, left by the surgeon's
/// reset only after the fault ended, and followed by the surgeon's commands again.
fn assert_each_fault_latched_then_reset(rec: &RecordingContents, done: &[Done], next_fault_ns: &[u64]) {
    let events = mode_events(rec);
    let st = states(rec);
    let entries: Vec<&(u64, ModeEventRecord)> = events.iter().filter(|(_, e)| e.to == "e_stop").collect();
    assert_eq!(entries.len(), FAULTS.len(), "one E-Stop per fault: {entries:?}");
    for (k, (spec, end_kind)) in FAULTS.iter().enumerate() {
        let start = done.iter().filter(|d| d.fault == "link-down" || d.fault == "kill").nth(k).expect("fault done");
        let end = done.iter().find(|d| d.fault == *end_kind && d.unix_ns > start.unix_ns).expect("fault ended");
        let (entered_ns, entry) = entries[k];
        assert!(*entered_ns > start.unix_ns && *entered_ns < start.unix_ns + 8_000_000_000, "{spec}: E-Stop {entry:?}");
        let (left_ns, exit) = events
            .iter()
            .find(|(t, e)| *t > *entered_ns && e.from == "e_stop")
            .unwrap_or_else(|| panic!("{spec}: E-Stop never left: {events:?}"));
        assert_eq!(exit.reason, "SurgeonReset", "{spec}: {exit:?}");
        assert!(*left_ns > end.unix_ns, "{spec}: reset before the fault ended ({})", end.node);
        let moved = largest_motion_m(&st, entered_ns + 100_000_000, left_ns - 10_000_000);
        assert!(moved < 1e-3, "{spec}: the arm moved {:.2} mm while latched", moved * 1e3);
        let resumed = surgeon_commands(rec, *left_ns, next_fault_ns[k]);
        assert!(resumed > 100, "{spec}: {resumed} surgeon commands executed after the reset");
    }
    assert!(events.iter().filter(|(_, e)| e.from == "e_stop").all(|(_, e)| e.reason == "SurgeonReset"), "{events:?}");
}

#[test]
fn every_fault_latches_e_stop_keeps_the_arm_safe_and_loses_no_recording() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("session");
    let config = stop_in_place_config(tmp.path());
    let mut cmd = two_site_command(DURATION_S, &out, &config);
    cmd.arg("--profile").arg(workspace_file("configs/netem/passthrough.toml"));
    for spec in FAULTS.iter().map(|(s, _)| *s).chain([PATIENT_KILL]) {
        cmd.args(["--fault", spec]);
    }
    let logs = ["patient.log", "console.log", "console.1.log", "relay.1.log", "router-patient.1.log"];
    if run_two_site("two_site_faults_e2e", &mut cmd, &out, &logs).is_none() {
        return;
    }
    let log = |name: &str| std::fs::read_to_string(out.join(name)).unwrap_or_default();
    let done = faults_done(&out);
    assert_eq!(done.len(), 2 * (FAULTS.len() + 1), "every fault done and ended");
    let kill_of = |node: &str| done.iter().find(|d| d.fault == "kill" && d.node == node).expect("kill").unix_ns;

    // The patient's first run, cut by its kill: one latched E-Stop per fault before it.
    let patient_kill_ns = kill_of("patient");
    let rec = assert_cut_at_kill(&out.join("session.mcap"), patient_kill_ns);
    let starts: Vec<u64> =
        done.iter().filter(|d| d.fault == "link-down" || d.fault == "kill").map(|d| d.unix_ns).collect();
    assert_each_fault_latched_then_reset(&rec, &done, &starts[1..]);
    assert_inside_envelope(&rec, "the patient's first run");

    // Its restart starts latched, holds, and moves on the surgeon's commands after the reset.
    let rec1 = read_recording(&out.join("session.1.mcap")).expect("the restarted patient's recording");
    let ev = mode_events(&rec1);
    assert_eq!((ev[0].1.to.as_str(), ev[0].1.reason.as_str()), ("e_stop", "StartedLatched"), "{ev:?}");
    let (reset_ns, exit) = &ev[1];
    assert_eq!((exit.from.as_str(), exit.reason.as_str()), ("e_stop", "SurgeonReset"), "{ev:?}");
    let st1 = states(&rec1);
    assert!(largest_motion_m(&st1, st1[0].0, reset_ns - 10_000_000) < 1e-3, "the restarted arm moved before the reset");
    assert!(surgeon_commands(&rec1, *reset_ns, u64::MAX) > 100, "the session did not resume after the reset");
    assert_inside_envelope(&rec1, "the restarted patient");

    // The other killed nodes' recordings, up to their kill, and their restarts'.
    assert!(assert_cut_at_kill(&out.join("relay.mcap"), kill_of("relay")).count(records::NETEM_VERDICT.name) > 1000);
    assert!(assert_cut_at_kill(&out.join("console.mcap"), kill_of("console")).count(records::COMMAND_SENT.name) > 1000);
    for restarted in ["relay.1.mcap", "console.1.mcap"] {
        let r = read_recording(&out.join(restarted)).unwrap_or_else(|e| panic!("{restarted}: {e}"));
        assert!(r.truncated.is_none() && !r.messages.is_empty(), "{restarted} (stopped cleanly)");
    }
    let router: serde_json::Value =
        serde_json::from_str(&log("router-patient.1.json")).expect("the restarted router's statistics");
    assert_eq!(router["acl"], true);
    assert_eq!(router["acl_denied"], 0, "{router}");
    assert_no_two_site_namespaces_left();
}

/// A bad `--fault`, or one at or after the end of `--duration`, is refused (exit 2, saying
/// what is wrong) before anything is set up: no root is needed to see it.
#[test]
fn a_bad_or_late_fault_is_refused_before_the_session_starts() {
    let cases = [
        (vec!["--fault", "kill@3:nobody"], "link-down@T+D or kill@T:NODE[+R]"),
        (vec!["--fault", "link-down@4"], "link-down@T+D or kill@T:NODE[+R]"),
        (vec!["--duration", "10", "--fault", "kill@10:relay"], "not before the end of the session"),
        (vec!["--fault", "link-down@12.5+1", "--duration", "12"], "not before the end of the session"),
    ];
    for (args, said) in cases {
        let out = Command::new(workspace_file("deploy/two-site.sh")).args(&args).output().expect("two-site.sh");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {stderr}");
        assert!(stderr.contains(said), "{args:?}: {stderr}");
    }
}
