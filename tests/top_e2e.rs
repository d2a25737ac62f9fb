//! End to end: the dashboard (`master-console top --allow-reset`) runs in tmux against a real
//! local session (patient, relay with an outage, console) and is read back with
//! capture-pane, in both views: the terminal UI and `--plain`. Each must show the outage's
//! E-Stop, hold it after the link returns, and its reset key (`r` in the UI, `r` + Enter in
//! the plain view, sent with send-keys) must bring the patient back to Teleoperation.

use std::process::Command;
use std::time::Duration;

use teleop_e2e::{binary, endpoint, free_ports, stop_in_place_config, workspace_file, Proc, TmuxSession};

const MODES: [&str; 5] = ["teleoperation", "short_term_recovery", "long_term_recovery", "e_stop", "unknown"];

/// The mode the screen shows: the newest status line's first word (plain), or the title's
/// mode (`session 6 · E_STOP for 1.0 s`, the UI).
fn shown_mode(screen: &str, plain: bool) -> Option<String> {
    if plain {
        // The newest status line (a line starts with a mode name; a long one may wrap).
        let line = screen.lines().rev().find(|l| MODES.iter().any(|m| l.starts_with(m)))?;
        return line.split_whitespace().next().map(str::to_string);
    }
    let title = screen.lines().find(|l| l.contains(" session 6 · "))?;
    let after = title.split(" session 6 · ").nth(1)?;
    after.split(" for ").next().map(str::to_lowercase)
}

fn dashboard_shows_the_e_stop_and_its_reset_key_leaves_it(plain: bool) {
    if !teleop_e2e::tmux_available("top_e2e") {
        return;
    }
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
        "{} top --session 6 {} --allow-reset --duration-s 60 --listen {} --connect {} --connect {}",
        binary("master-console").display(),
        if plain { "--plain" } else { "" },
        endpoint(ports[3]),
        endpoint(ports[0]),
        endpoint(ports[1])
    );
    let pane = TmuxSession::start(&format!("teleop-top-{}", ports[3]), &top);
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
    let ctx = |what: &str, screen: &str| format!("{what}\npane:\n{screen}\npatient log:\n{}", patient.log());
    let in_mode = |mode: &str, timeout_s: u64| {
        pane.wait_for(Duration::from_secs(timeout_s), |s| shown_mode(s, plain).as_deref() == Some(mode))
    };
    let screen = in_mode("e_stop", 30).unwrap_or_else(|s| panic!("{}", ctx("no E-Stop shown", &s)));
    let key_hint = if plain { "type r + Enter to reset" } else { "Press r to reset" };
    assert!(screen.contains(key_hint), "{screen}");
    // The link is back at 7 s; the patient holds E-Stop until the reset.
    std::thread::sleep(Duration::from_secs(3));
    in_mode("e_stop", 2).unwrap_or_else(|s| panic!("{}", ctx("left E-Stop without a reset", &s)));
    if plain {
        pane.send_keys(&["r", "Enter"]);
    } else {
        pane.send_keys(&["r"]);
    }
    let after = in_mode("teleoperation", 10)
        .unwrap_or_else(|s| panic!("{}", ctx("the reset key did not bring Teleoperation back", &s)));
    let reset_shown =
        if plain { "e_stop -> teleoperation (SurgeonReset)" } else { "e_stop -> teleoperation  (SurgeonReset)" };
    assert!(after.contains(reset_shown), "{}", ctx("no SurgeonReset shown", &after));
    if !plain {
        // The UI's other panels are fed: the timers trace, the round trip, the relay's bursts.
        let full = pane
            .wait_for(Duration::from_secs(5), |s| {
                s.contains("round trip (console clock): newest") && s.contains("relay: loss")
            })
            .unwrap_or_else(|s| panic!("{}", ctx("the live panels are empty", &s)));
        assert!(full.contains("now: T_switch") && full.contains("ms ago"), "{full}");
    }
    assert!(console.wait(Duration::from_secs(60)).success(), "console failed:\n{}", console.log());
    relay.terminate();
    patient.terminate();
    assert!(relay.wait(Duration::from_secs(30)).success(), "relay failed:\n{}", relay.log());
    assert!(patient.wait(Duration::from_secs(30)).success(), "patient failed:\n{}", patient.log());
}

#[test]
fn the_terminal_ui_shows_the_e_stop_and_its_reset_key_leaves_it() {
    dashboard_shows_the_e_stop_and_its_reset_key_leaves_it(false);
}

#[test]
fn the_plain_view_shows_the_e_stop_and_its_reset_key_leaves_it() {
    dashboard_shows_the_e_stop_and_its_reset_key_leaves_it(true);
}
