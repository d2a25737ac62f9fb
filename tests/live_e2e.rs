//! End to end: a person at the keyboard. `master-console stream --source keyboard` runs in a
//! tmux pane against a real patient; the keys arrive with send-keys, as typed. Keys pressed
//! before the dead-man clutch is engaged move nothing; with it engaged, `d` moves PSM1 in +x,
//! Tab selects PSM2 and `w` moves it in +y; the patient's measured tool follows. Read back from
//! the console's MCAP recording (what was sent, and the patient's feedback).

use std::process::Command;
use std::time::Duration;

use teleop_e2e::{binary, endpoint, free_ports, Proc, TmuxSession};
use teleop_protocol::wire::flags;
use teleop_record::{read_recording, records};

/// The newest status line of the console (`live: PSM1 · scale 0.50 · clutch released`).
fn status(screen: &str) -> &str {
    screen.lines().rev().find(|l| l.starts_with("live: ")).unwrap_or("")
}

fn type_keys(pane: &TmuxSession, key: &str, times: usize) {
    for _ in 0..times {
        pane.send_keys(&[key]);
        std::thread::sleep(Duration::from_millis(40));
    }
}

#[test]
fn keys_drive_the_selected_arm_only_while_the_dead_man_clutch_is_engaged() {
    if !teleop_e2e::tmux_available("live_e2e") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let ports = free_ports(2);
    let mut patient = Proc::spawn(
        "patient",
        Command::new(binary("patient-side")).args([
            "run",
            "--direct",
            "--session",
            "8",
            "--duration-s",
            "40",
            "--listen",
            &endpoint(ports[0]),
        ]),
        d,
    );
    let console = format!(
        "{} stream --source keyboard --session 8 --duration-s 14 --record {} --stats-out {} --listen {} --connect {}; echo console-exit=$?; sleep 60",
        binary("master-console").display(),
        d.join("console.mcap").display(),
        d.join("console-stats.json").display(),
        endpoint(ports[1]),
        endpoint(ports[0]),
    );
    let pane = TmuxSession::start(&format!("teleop-live-{}", ports[1]), &console);
    let wait = |what: &str, done: &dyn Fn(&str) -> bool| {
        pane.wait_for(Duration::from_secs(15), done)
            .unwrap_or_else(|screen| panic!("{what}\npane:\n{screen}\npatient log:\n{}", patient.log()))
    };
    wait("no status line", &|s| status(s).contains("PSM1 · scale 0.50 · clutch released"));
    type_keys(&pane, "d", 5);
    std::thread::sleep(Duration::from_millis(300));
    pane.send_keys(&["Space"]);
    wait("Space did not engage the clutch", &|s| status(s).ends_with("clutch ENGAGED"));
    type_keys(&pane, "d", 10);
    std::thread::sleep(Duration::from_millis(400));
    pane.send_keys(&["Tab"]);
    wait("Tab did not select PSM2", &|s| status(s).starts_with("live: PSM2"));
    type_keys(&pane, "w", 10);
    std::thread::sleep(Duration::from_millis(400));
    pane.send_keys(&["-"]);
    wait("- did not lower the scale", &|s| status(s).contains("scale 0.35"));
    pane.send_keys(&["Space"]);
    wait("Space did not release the clutch", &|s| status(s).ends_with("clutch released"));
    let end = pane.wait_for(Duration::from_secs(30), |s| s.contains("console-exit="));
    let screen = end.unwrap_or_else(|s| panic!("the console did not end\n{s}"));
    assert!(screen.contains("console-exit=0"), "{screen}");
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("console-stats.json")).unwrap()).unwrap();
    assert_eq!(stats["live_keys_ignored_while_released"], 5, "the five `d` before Space: {stats}");

    let rec = read_recording(&d.join("console.mcap")).expect("console.mcap");
    let mut moved = [[0.0f64; 3]; 2];
    let (mut engaged, mut moving_while_released) = (0, 0);
    for m in rec.messages.iter().filter(|m| m.topic == records::COMMAND_SENT.name) {
        let c: records::CommandRecord = serde_json::from_value(m.value.clone()).unwrap();
        let pedal = c.flags & flags::PEDAL_ENGAGED != 0;
        engaged += usize::from(pedal);
        for (arm, a) in c.arms.iter().enumerate() {
            if a.dp_m.iter().any(|v| *v != 0.0) && !pedal {
                moving_while_released += 1;
            }
            for (total, dp) in moved[arm].iter_mut().zip(a.dp_m) {
                *total += dp;
            }
        }
    }
    assert_eq!(moving_while_released, 0, "motion sent with the clutch released");
    assert!(engaged > 500, "{engaged} packets with the clutch engaged");
    let [psm1, psm2] = moved;
    // 10 presses 40 ms apart at 0.05 m/s × 0.5 drive ≈ 0.48 s: ≈ 12 mm (send-keys' own latency adds some).
    assert!(psm1[0] > 0.004 && psm1[0] < 0.05, "PSM1 x {psm1:?}");
    assert!(psm1[1].abs() < 1e-12 && psm1[2].abs() < 1e-12, "PSM1 moved off x: {psm1:?}");
    assert!(psm2[1] > 0.004 && psm2[1] < 0.05, "PSM2 y {psm2:?}");
    assert!(psm2[0].abs() < 1e-12 && psm2[2].abs() < 1e-12, "PSM2 moved off y: {psm2:?}");

    // The patient's arms followed: its feedback (recorded by the console) at the start and end.
    let feedback: Vec<records::FeedbackRecord> = rec
        .messages
        .iter()
        .filter(|m| m.topic == records::CONSOLE_FEEDBACK.name)
        .map(|m| serde_json::from_value(m.value.clone()).unwrap())
        .collect();
    let (first, last) = (feedback.first().expect("feedback"), feedback.last().expect("feedback"));
    let executed_x = last.measured_m[0][0] - first.measured_m[0][0];
    let executed_y = last.measured_m[1][1] - first.measured_m[1][1];
    assert!((executed_x - psm1[0]).abs() < 0.25 * psm1[0], "PSM1 executed {executed_x} m of {} m", psm1[0]);
    assert!((executed_y - psm2[1]).abs() < 0.25 * psm2[1], "PSM2 executed {executed_y} m of {} m", psm2[1]);
    patient.terminate();
    assert!(patient.wait(Duration::from_secs(30)).success(), "patient failed:\n{}", patient.log());
}
