//! `inspect`, `stream --record` and `replay` on real files: a labelled COMPASS-format trial,
//! a console-session CSV, and an MCAP recording the console itself wrote.

use std::process::Command;

fn console() -> Command {
    Command::new(env!("CARGO_BIN_EXE_master-console"))
}

fn fixture(rel: &str) -> String {
    format!("{}/tests/fixtures/{rel}", env!("CARGO_MANIFEST_DIR"))
}

fn inspect(source: &str) -> serde_json::Value {
    let out = console().args(["inspect", "--json", "--source", source]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn inspect_a_labelled_compass_trial() {
    let v = inspect(&format!("compass:{}", fixture("labelled")));
    assert_eq!(v["kind"], "compass");
    assert_eq!(v["samples"], 31);
    assert!((v["duration_s"].as_f64().unwrap() - 1.0).abs() < 1e-9);
    assert!((v["rate_hz"].as_f64().unwrap() - 30.0).abs() < 1e-9);
    // L is PSM2 (index 1): Touch, Grasp, then the peg it holds: Untouch(Peg, Pole).
    let l = &v["motion_primitive_counts"][1];
    assert_eq!(l["Touch(Grasper, Peg)"], 1);
    assert_eq!(l["Grasp(Grasper, Peg)"], 1);
    assert_eq!(l["Untouch(Peg, Pole)"], 1);
    assert_eq!(v["motion_primitive_counts"][0]["Touch(Grasper, Peg)"], 1);
}

#[test]
fn inspect_a_console_session() {
    let v = inspect(&format!("console-csv:{}", fixture("Synthetic_console_session.csv")));
    assert_eq!(v["kind"], "console-csv");
    assert_eq!(v["samples"], 500);
    assert!((v["rate_hz"].as_f64().unwrap() - 500.0).abs() < 1.0, "{v}");
}

#[test]
fn record_inspect_and_replay_an_mcap() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("console.mcap");
    let out = console()
        .args(["stream", "--source", "scripted", "--duration-s", "1", "--wait-for-subscriber-s", "0", "--record"])
        .arg(&rec)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stats: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(stats["sent"], 500);
    // The source's motion primitives are recorded when they change (the left grasper,
    // PSM2, touches first in the scripted cycle).
    let contents = teleop_record::read_recording(&rec).unwrap();
    let mps: Vec<&serde_json::Value> = contents.on_topic("/console/motion_primitive").map(|m| &m.value).collect();
    assert!(!mps.is_empty());
    assert!(mps.iter().any(|v| v["arms"][1] == "Touch(Grasper, Peg)"), "{mps:?}");
    // A recording whose command topic carries another schema is refused, naming the record.
    let odd = dir.path().join("odd.mcap");
    let mut r = teleop_record::Recorder::create(&odd, 0, Default::default()).unwrap();
    r.add_channel("/console/command_sent", teleop_record::schemas::STATS).unwrap();
    r.write("/console/command_sent", 1, &serde_json::json!({"seq": 1})).unwrap();
    r.finish().unwrap();
    let out = console().args(["inspect", "--source"]).arg(format!("mcap:{}", odd.display())).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("odd.mcap") && err.contains("record 1") && err.contains("teleop.Stats"), "{err}");

    let v = inspect(&format!("mcap:{}", rec.display()));
    assert_eq!(v["samples"], 500);
    assert!((v["duration_s"].as_f64().unwrap() - 1.0).abs() < 0.1, "{v}");

    // The recorded deltas integrate back to the scripted motion.
    use master_console::source::{open_source, SourceOptions};
    let mut from_mcap = open_source(&format!("mcap:{}", rec.display()), &SourceOptions::default()).unwrap();
    let mut scripted = open_source("scripted", &SourceOptions::default()).unwrap();
    let end = from_mcap.sample(from_mcap.duration_s().unwrap()).unwrap();
    let (s0, s1) = (scripted.sample(0.0).unwrap(), scripted.sample(1.0).unwrap());
    for a in 0..2 {
        let moved = s1.poses[a].position_m - s0.poses[a].position_m;
        assert!(
            (end.poses[a].position_m - moved).norm() < 1e-6,
            "arm {a}: {:?} vs {:?}",
            end.poses[a].position_m,
            moved
        );
    }

    // Replay at double speed: the same number of packets in about half the time.
    let out = console().args(["replay", "--rate", "2", "--wait-for-subscriber-s", "0"]).arg(&rec).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stats: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(stats["sent"], 499, "every recorded delta after the first sample");
    let d = stats["duration_s"].as_f64().unwrap();
    assert!(d > 0.4 && d < 0.7, "replay took {d} s");
}

/// `stream --timing recorded` sends a packet log's packets at their receive times: a
/// SYNTHETIC 400 Hz session whose packets arrive in 10 ms slots, 20 µs apart inside a slot,
/// goes out one packet per record (800 in 2 s, where `--timing rate` sends 1 000 at
/// 500 Hz) and keeps its slots' gaps on the wire. A generated source has no recorded times
/// and is refused.
#[test]
fn stream_at_recorded_times_keeps_a_logs_bunching() {
    use teleop_data::netfi_log::{deliver_in_slots, netfi_records_from_csv, write_netfi_log};
    let dir = tempfile::tempdir().unwrap();
    let scale = teleop_data::console_csv::ConsoleCsvScale::default();
    let csv = teleop_data::synthetic::console_session_csv(3.0, 400.0, 4, &scale).unwrap();
    let mut records = netfi_records_from_csv(&csv, std::path::Path::new("synthetic.csv")).unwrap();
    deliver_in_slots(&mut records, 10_000_000, 20_000);
    let first_ns = records[0].time_ns;
    let within_2_s = records.iter().filter(|r| r.time_ns - first_ns <= 2_000_000_000).count();
    let log = dir.path().join("synthetic-bunched.bin");
    std::fs::write(&log, write_netfi_log(&records).unwrap()).unwrap();
    let send_gaps_ms = |timing: &str| {
        let rec = dir.path().join(format!("{timing}.mcap"));
        let out = console()
            .args(["stream", "--timing", timing, "--duration-s", "2", "--wait-for-subscriber-s", "0", "--source"])
            .arg(format!("netfi-log:{}", log.display()))
            .arg("--record")
            .arg(&rec)
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let contents = teleop_record::read_recording(&rec).unwrap();
        let times: Vec<u64> = contents.on_topic("/console/command_sent").map(|m| m.log_time_ns).collect();
        times.windows(2).map(|w| (w[1] - w[0]) as f64 / 1e6).collect::<Vec<f64>>()
    };
    let recorded = send_gaps_ms("recorded");
    assert_eq!(recorded.len() + 1, within_2_s - 1, "one packet per record after the first");
    // A slot's gap is 10 ms (a loaded machine's sleeps may round it to its 4 ms tick); a
    // quarter of the sends wait one out. Short gaps are not compared: a loaded machine
    // bunches a steady sender's late sends too.
    let waits = recorded.iter().filter(|g| **g > 6.0).count() as f64 / recorded.len() as f64;
    assert!(waits > 0.15, "sends after a slot's gap: {waits:.2}");
    let rate = send_gaps_ms("rate");
    assert!((990..=1_000).contains(&rate.len()), "{} packets at 500 Hz", rate.len() + 1);

    let out = console().args(["stream", "--timing", "recorded", "--source", "scripted"]).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--timing recorded needs a recorded source") && err.contains("scripted"), "{err}");
}
