//! End to end: the three real binaries over Zenoh on loopback; the relay cuts the link; the
//! patient must pass Teleoperation → Short-Term → Long-Term → E-Stop, stay in E-Stop after
//! the link returns, and go back to Teleoperation only on the surgeon's reset. Meanwhile a
//! rogue publisher puts malformed and foreign-session packets on the patient's command key;
//! they must be counted and dropped. The patient's recording must then resim identically.

use std::process::Command;
use std::time::Duration;
use teleop_record::records;

use teleop_e2e::{binary, endpoint, free_ports, stop_in_place_config, workspace_file, Proc};
use teleop_node::net::{open_session, ZenohOptions};
use teleop_protocol::keys::SessionKeys;
use teleop_protocol::pose::BimanualDelta;
use teleop_protocol::wire::{flags, Message, ResetRequest, SurgeonCommand};
use zenoh::Wait;

#[test]
fn outage_drives_every_mode_and_only_reset_leaves_estop() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let ports = free_ports(4);
    let (p_patient, p_relay, p_console, p_rogue) = (ports[0], ports[1], ports[2], ports[3]);
    let profile = workspace_file("configs/netem/outage-only.toml");
    // This test times the mode chain and the reset (E-Stop ≈ 5.3 s).
    let config = stop_in_place_config(d);

    let mut patient = Proc::spawn(
        "patient",
        Command::new(binary("patient-side"))
            .args(["run", "--session", "5", "--duration-s", "60", "--listen", &endpoint(p_patient)])
            .arg("--config")
            .arg(&config)
            .arg("--record")
            .arg(d.join("session.mcap"))
            .arg("--summary-out")
            .arg(d.join("patient.json")),
        d,
    );
    let mut relay = Proc::spawn(
        "relay",
        Command::new(binary("netem-relay"))
            .args([
                "run",
                "--session",
                "5",
                "--duration-s",
                "15",
                "--listen",
                &endpoint(p_relay),
                "--connect",
                &endpoint(p_patient),
            ])
            .arg("--profile")
            .arg(&profile)
            .arg("--record")
            .arg(d.join("relay.mcap")),
        d,
    );
    std::thread::sleep(Duration::from_millis(800));
    // Outage 3–7 s after the first packet; the reset comes 3 s after E-Stop (≈ 5.3 s), i.e.
    // after the link is back, so the patient must hold E-Stop against live packets.
    let mut console = Proc::spawn(
        "console",
        Command::new(binary("master-console")).args([
            "stream",
            "--session",
            "5",
            "--duration-s",
            "11",
            "--reset-after-estop-s",
            "3",
            "--listen",
            &endpoint(p_console),
            "--connect",
            &endpoint(p_relay),
            "--connect",
            &endpoint(p_patient),
        ]),
        d,
    );

    // Rogue traffic straight onto the patient's command key.
    let rogue = open_session(&ZenohOptions {
        listen: vec![endpoint(p_rogue)],
        connect: vec![endpoint(p_patient)],
        config_file: None,
    })
    .expect("rogue session");
    let keys = SessionKeys::new(5);
    let rogue_pub = rogue.declare_publisher(keys.patient_cmd).wait().expect("rogue publisher");
    let rogue_reset = rogue.declare_publisher(keys.reset).wait().expect("rogue reset publisher");
    std::thread::sleep(Duration::from_millis(1500));
    let foreign = Message::SurgeonCommand(SurgeonCommand {
        stream_id: 0,
        session_id: 77,
        seq: 1,
        sent_ns: 0,
        flags: flags::PEDAL_ENGAGED,
        delta: BimanualDelta::zero(),
    });
    for i in 0..20u8 {
        rogue_pub.put(vec![i; 7 + i as usize]).wait().expect("put garbage");
        rogue_pub.put(foreign.encode()).wait().expect("put foreign");
        // On the reset key: another session's reset, and a command where a request belongs.
        let reset = Message::ResetRequest(ResetRequest { session_id: 77, request_id: 1000 + u32::from(i), time_ns: 0 });
        rogue_reset.put(reset.encode()).wait().expect("put a foreign reset");
        rogue_reset.put(foreign.encode()).wait().expect("put a command on the reset key");
        std::thread::sleep(Duration::from_millis(5));
    }
    drop((rogue_pub, rogue_reset));
    let _ = rogue.close().wait();

    let c = console.wait(Duration::from_secs(40));
    assert!(c.success(), "console failed:\n{}", console.log());
    // Stop the others at once: the end of the stream would itself be a communication loss.
    relay.terminate();
    patient.terminate();
    let r = relay.wait(Duration::from_secs(30));
    assert!(r.success(), "relay failed:\n{}", relay.log());
    let p = patient.wait(Duration::from_secs(30));
    assert!(p.success(), "patient failed:\n{}", patient.log());

    let summary = patient.stdout_json();
    let relay_stats = relay.stdout_json();
    let console_stats = console.stdout_json();
    let ctx = || format!("patient summary:\n{summary:#}\npatient log:\n{}", patient.log());

    assert!(relay_stats["drops_by_cause"]["outage"].as_u64().unwrap() > 1000, "relay cut the link: {relay_stats:#}");
    assert!(console_stats["resets_sent"].as_u64().unwrap() >= 1, "{console_stats:#}");

    let transitions: Vec<(String, String, String)> = summary["mode_transitions"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| {
            (
                t["from"].as_str().unwrap().to_string(),
                t["to"].as_str().unwrap().to_string(),
                t["reason"].as_str().unwrap().to_string(),
            )
        })
        .collect();
    // Short Teleoperation ↔ Short-Term excursions (the timer firing on late packets) may
    // come before and after; the outage must produce exactly this chain.
    let i_lt = transitions
        .iter()
        .position(|t| t.1 == "long_term_recovery")
        .unwrap_or_else(|| panic!("no Long-Term Recovery: {}", ctx()));
    let chain: Vec<(&str, &str, &str)> = transitions[i_lt - 1..(i_lt + 3).min(transitions.len())]
        .iter()
        .map(|t| (t.0.as_str(), t.1.as_str(), t.2.as_str()))
        .collect();
    assert_eq!(
        chain,
        vec![
            ("teleoperation", "short_term_recovery", "SwitchTimerExpired"),
            ("short_term_recovery", "long_term_recovery", "CommunicationLost"),
            ("long_term_recovery", "e_stop", "SafeStateReached"),
            ("e_stop", "teleoperation", "SurgeonReset"),
        ],
        "{}",
        ctx()
    );
    // Every exit from E-Stop is a reset, and there was exactly one outage's worth.
    for t in &transitions {
        if t.0 == "e_stop" {
            assert_eq!(t.2, "SurgeonReset", "{}", ctx());
        }
    }
    assert_eq!(transitions.iter().filter(|t| t.1 == "long_term_recovery").count(), 1, "{}", ctx());
    // E-Stop held while live packets arrived (link back at 7 s, reset at ≈ 8.3 s).
    let ctl = &summary["controller"];
    assert!(ctl["ignored_in_estop"].as_u64().unwrap() > 100, "E-Stop must ignore live packets: {}", ctx());
    assert_eq!(ctl["resets_honoured"].as_u64(), Some(1), "{}", ctx());
    assert_ne!(summary["final_mode"].as_str(), Some("e_stop"), "{}", ctx());
    // After the reset the surgeon drives again: packets executed after E-Stop.
    assert!(summary["time_in_mode_s"]["e_stop"].as_f64().unwrap() > 2.0, "{}", ctx());
    // Bad input was counted and dropped.
    assert!(summary["malformed_packets"].as_u64().unwrap() >= 15, "{}", ctx());
    assert!(ctl["foreign_session"].as_u64().unwrap() >= 15, "{}", ctx());
    // The reset key's foreign and misplaced messages were refused by the ingress guard,
    // counted, and reset nothing (resets_honoured is 1 above).
    assert!(summary["requests_refused"].as_u64().unwrap() >= 30, "{}", ctx());
    // The recognizer ran on the measured poses, emptied its window at the reset, and the
    // resim below applies each context at the tick that took it.
    let recognizer = &summary["recognizer"]["counters"];
    assert!(recognizer["recognitions"].as_u64().unwrap() > 100, "{}", ctx());
    assert_eq!(recognizer["resets"].as_u64(), Some(1), "{}", ctx());
    assert_eq!(summary["recognizer"]["errors"].as_u64(), Some(0), "{}", ctx());

    // The recording holds the same mode events and the poses.
    let rec = teleop_record::read_recording(&d.join("session.mcap")).expect("recording");
    assert!(rec.truncated.is_none());
    // Every record reads back into its topic's type.
    let events: Vec<_> = rec.records(&records::PATIENT_MODE_EVENT).collect::<Result<_, _>>().expect("mode events");
    assert_eq!(events.len(), transitions.len());
    assert!(rec.on_topic(records::TOOL_POSE[0].name).count() > 500);
    assert!(rec.records(&records::MALFORMED).filter(|r| r.is_ok()).count() >= 15);
    // What the controller executed, one record per non-idle iteration.
    let executed: Vec<_> = rec.records(&records::COMMAND_EXECUTED).collect::<Result<_, _>>().expect("executed");
    assert!(executed.len() > 1000, "{}", executed.len());
    assert!(executed.iter().all(|(_, e)| records::delta_of(&e.arms).is_some()));
    assert!(executed.iter().any(|(_, e)| e.source == "surgeon") && executed.iter().any(|(_, e)| e.source == "planner"));
    assert!(rec.metadata.contains_key("config_toml"));

    // After a crash there is no exit summary: summarize reads the same from the recording.
    let from_rec = d.join("summary-from-recording.json");
    let out = Command::new(binary("patient-side"))
        .args(["summarize", "--patient-mcap"])
        .arg(d.join("session.mcap"))
        .arg("--out")
        .arg(&from_rec)
        .output()
        .expect("run patient-side summarize");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let s: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&from_rec).unwrap()).unwrap();
    assert_eq!(s["modes_visited"], summary["modes_visited"]);
    assert_eq!(s["mode_transitions"].as_array().map(Vec::len), Some(transitions.len()));
    assert_eq!(s["reset"]["estop_left_only_by_reset"], true);
    for m in ["teleoperation", "e_stop"] {
        let (a, b) = (s["time_in_mode_s"][m].as_f64().unwrap(), summary["time_in_mode_s"][m].as_f64().unwrap());
        assert!((a - b).abs() < 0.05, "{m}: {a} s from the recording, {b} s in the exit summary");
    }

    // The determinism gate: the recorded inputs, replayed through the same tick in virtual
    // time, give every executed command and mode transition bit for bit.
    let out = Command::new(binary("patient-side"))
        .args(["resim", "--json"])
        .arg(d.join("session.mcap"))
        .output()
        .expect("run patient-side resim");
    let report: serde_json::Value = serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("resim output ({e}):\n{}", String::from_utf8_lossy(&out.stderr)));
    assert_eq!(report["identical"], true, "resim: {report:#}");
    assert!(out.status.success(), "resim exit status with identical = true: {:?}", out.status);
    assert_eq!(report["transitions"].as_u64(), Some(transitions.len() as u64), "{report:#}");
    assert_eq!(report["executed_commands"].as_u64(), Some(executed.len() as u64), "{report:#}");

    // The relay's recording: one verdict per packet it received, its statistics, its profile.
    let relay_rec = teleop_record::read_recording(&d.join("relay.mcap")).expect("relay recording");
    let verdicts: Vec<_> = relay_rec.records(&records::NETEM_VERDICT).collect::<Result<_, _>>().expect("verdicts");
    assert_eq!(verdicts.len() as u64, relay_stats["received"].as_u64().unwrap());
    let outages = verdicts.iter().filter(|(_, v)| v.outcome == "outage").count() as u64;
    assert_eq!(outages, relay_stats["drops_by_cause"]["outage"].as_u64().unwrap());
    assert!(relay_rec.on_topic(records::NETEM_STATS.name).count() >= 5);
    assert!(relay_rec.metadata.get("profile_toml").is_some_and(|t| t.contains("duration_s")));
}

/// The surgeon aborts the autonomy: real processes on loopback, the default configuration
/// (the primitives planner), the 4 s outage during a synthetic trial's first transfer (so
/// there is a transfer to complete). One second into Long-Term Recovery the console
/// aborts (re-sending until acknowledged); the patient stops the plan and latches E-Stop at
/// once, its mode event acknowledges the abort, and only the reset resumes teleoperation.
#[test]
fn an_abort_stops_the_plan_at_once_and_only_a_reset_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let ports = free_ports(3);
    let (p_patient, p_relay, p_console) = (ports[0], ports[1], ports[2]);
    let profile = workspace_file("configs/netem/outage-only.toml");
    let mut patient = Proc::spawn(
        "patient",
        Command::new(binary("patient-side"))
            .args(["run", "--session", "6", "--duration-s", "60", "--listen", &endpoint(p_patient)])
            .arg("--record")
            .arg(d.join("session.mcap")),
        d,
    );
    let mut relay = Proc::spawn(
        "relay",
        Command::new(binary("netem-relay"))
            .args(["run", "--session", "6", "--duration-s", "20", "--listen", &endpoint(p_relay)])
            .args(["--connect", &endpoint(p_patient)])
            .arg("--profile")
            .arg(&profile),
        d,
    );
    std::thread::sleep(Duration::from_millis(800));
    let mut console = Proc::spawn(
        "console",
        Command::new(binary("master-console"))
            .args(["stream", "--session", "6", "--duration-s", "13", "--source", "synthetic:7"])
            .args(["--abort-after-long-term-s", "1", "--reset-after-estop-s", "2"])
            .args(["--listen", &endpoint(p_console), "--connect", &endpoint(p_relay)])
            .args(["--connect", &endpoint(p_patient)]),
        d,
    );
    let c = console.wait(Duration::from_secs(40));
    assert!(c.success(), "console failed:\n{}", console.log());
    relay.terminate();
    patient.terminate();
    assert!(relay.wait(Duration::from_secs(30)).success(), "relay failed:\n{}", relay.log());
    assert!(patient.wait(Duration::from_secs(30)).success(), "patient failed:\n{}", patient.log());
    let summary = patient.stdout_json();
    let console_stats = console.stdout_json();
    let ctx = || format!("patient summary:\n{summary:#}\nconsole:\n{console_stats:#}\npatient log:\n{}", patient.log());

    let transitions = summary["mode_transitions"].as_array().unwrap();
    let at = |to: &str, reason: &str| {
        transitions
            .iter()
            .find(|t| t["to"] == to && t["reason"] == reason)
            .and_then(|t| t["time_s"].as_f64())
            .unwrap_or_else(|| panic!("no transition to {to} ({reason}): {}", ctx()))
    };
    let entered = at("long_term_recovery", "CommunicationLost");
    let aborted = at("e_stop", "SurgeonAbort");
    let resumed = at("teleoperation", "SurgeonReset");
    assert!(
        aborted - entered > 0.9 && aborted - entered < 2.0,
        "abort {:.2} s into the plan: {}",
        aborted - entered,
        ctx()
    );
    assert!(resumed > aborted, "{}", ctx());
    assert!(!transitions.iter().any(|t| t["reason"] == "SafeStateReached"), "the plan did not finish: {}", ctx());
    assert_eq!(summary["controller"]["aborts_honoured"].as_u64(), Some(1), "{}", ctx());
    assert!(console_stats["aborts_sent"].as_u64().unwrap() >= 1, "{}", ctx());
    assert_eq!(console_stats["aborts_acknowledged"].as_u64(), Some(1), "{}", ctx());
    // The judge still checks the state the abort left.
    assert_eq!(summary["long_term"]["episodes"].as_u64(), Some(1), "{}", ctx());
    assert!(summary["long_term"]["safe_state"].is_object(), "{}", ctx());
    // The abort is recorded, so resim replays it bit for bit.
    let resim = std::process::Command::new(binary("patient-side"))
        .args(["resim", "--json"])
        .arg(d.join("session.mcap"))
        .output()
        .expect("resim");
    let r: serde_json::Value = serde_json::from_slice(&resim.stdout).expect("resim json");
    assert_eq!(r["identical"], true, "{r:#}");
}
