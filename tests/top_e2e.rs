//! End to end: the dashboard (`master-console top --plain --allow-reset`) runs in tmux
//! against a real local session (patient, relay with an outage, console) and is read back
//! with capture-pane. It must show the outage's E-Stop, and its reset key (`r` + Enter, sent
//! with send-keys) must bring the patient back to Teleoperation.

use std::process::Command;
use std::time::{Duration, Instant};

use teleop_e2e::{binary, endpoint, free_ports, stop_in_place_config, tmux, workspace_file, Proc, TmuxSession};

const MODES: [&str; 5] = ["teleoperation", "short_term_recovery", "long_term_recovery", "e_stop", "unknown"];

/// Waits until the newest status line of the pane starts with `mode`; returns the pane.
fn wait_for_line(pane: &str, mode: &str, timeout: Duration) -> Option<String> {
    let until = Instant::now() + timeout;
    while Instant::now() < until {
        let screen = tmux(&["capture-pane", "-p", "-t", pane]);
        // The newest status line (a line starts with a mode name; a long one may wrap).
        let newest = screen.lines().rev().find(|l| MODES.iter().any(|m| l.starts_with(m)));
        if newest.is_some_and(|l| l.starts_with(mode)) {
            return Some(screen);
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    None
}

#[test]
fn the_dashboard_shows_the_e_stop_and_its_reset_key_leaves_it() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let ports = free_ports(4);
    let config = stop_in_place_config(d);
    let mut patient = Proc::spawn(
        "patient",
        Command::new(binary("patient-side"))
            .args(["run", "--session", "6", "--duration-s", "60", "--listen", &endpoint(ports[0])])
            .arg("--config")
            .arg(&config),
        d,
    );
    let mut relay = Proc::spawn(
        "relay",
        Command::new(binary("netem-relay"))
            .args(["run", "--session", "6", "--duration-s", "60", "--listen", &endpoint(ports[1])])
            .args(["--connect", &endpoint(ports[0])])
            .arg("--profile")
            .arg(workspace_file("configs/netem/outage-only.toml")),
        d,
    );
    let top = format!(
        "{} top --session 6 --plain --allow-reset --duration-s 60 --listen {} --connect {} --connect {}",
        binary("master-console").display(),
        endpoint(ports[3]),
        endpoint(ports[0]),
        endpoint(ports[1])
    );
    let name = format!("teleop-top-{}", ports[3]);
    let _guard = TmuxSession::start(&name, &top);
    std::thread::sleep(Duration::from_millis(800));
    let mut console = Proc::spawn(
        "console",
        Command::new(binary("master-console")).args([
            "stream",
            "--session",
            "6",
            "--duration-s",
            "16",
            "--listen",
            &endpoint(ports[2]),
            "--connect",
            &endpoint(ports[1]),
            "--connect",
            &endpoint(ports[0]),
        ]),
        d,
    );
    let ctx = |what: &str| {
        format!("{what}\npane:\n{}\npatient log:\n{}", tmux(&["capture-pane", "-p", "-t", &name]), patient.log())
    };
    let screen =
        wait_for_line(&name, "e_stop", Duration::from_secs(30)).unwrap_or_else(|| panic!("{}", ctx("no E-Stop shown")));
    assert!(screen.contains("type r + Enter to reset"), "{screen}");
    // The link is back at 7 s; the patient holds E-Stop until the reset.
    std::thread::sleep(Duration::from_secs(3));
    assert!(wait_for_line(&name, "e_stop", Duration::from_secs(2)).is_some(), "{}", ctx("left E-Stop without a reset"));
    tmux(&["send-keys", "-t", &name, "r", "Enter"]);
    let after = wait_for_line(&name, "teleoperation", Duration::from_secs(10));
    assert!(after.is_some(), "{}", ctx("the reset key did not bring Teleoperation back"));
    assert!(
        after.unwrap_or_default().contains("e_stop -> teleoperation (SurgeonReset)"),
        "{}",
        ctx("no SurgeonReset shown")
    );
    assert!(console.wait(Duration::from_secs(60)).success(), "console failed:\n{}", console.log());
    relay.terminate();
    patient.terminate();
    assert!(relay.wait(Duration::from_secs(30)).success(), "relay failed:\n{}", relay.log());
    assert!(patient.wait(Duration::from_secs(30)).success(), "patient failed:\n{}", patient.log());
}
