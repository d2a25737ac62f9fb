//! End to end: the dashboard (`master-console top --allow-reset`) runs in tmux against a real
//! local session (patient, relay with an outage, console) and is read back with
//! capture-pane, in both views: the terminal UI and `--plain`. Each must show the outage's
//! E-Stop, hold it after the link returns, and its reset key (`r` in the UI, `r` + Enter in
//! the plain view, sent with send-keys) must bring the patient back to Teleoperation. And
//! each view must end when its terminal goes away.

use std::process::Command;
use std::time::Duration;

use teleop_e2e::{binary, endpoint, free_ports, stop_in_place_config, tmux, workspace_file, Proc, TmuxSession};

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

/// Whether process `pid` still runs (a zombie has ended; its parent has not reaped it yet).
fn running(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .is_ok_and(|stat| stat.rsplit(')').next().and_then(|rest| rest.split_whitespace().next()) != Some("Z"))
}

/// Killing the dashboard's tmux session (its terminal hangs up) ends the dashboard within
/// seconds, saying why (`said`, in its log or on its stderr). Without the watchdog in
/// `top_cmd` the terminal UI spun on a core past `--duration-s` and ignored SIGTERM, stuck in
/// crossterm's `event::poll` (crossterm-rs/crossterm#793). The plain view ends on the
/// terminal's SIGHUP, as on Ctrl-C.
fn dashboard_exits_when_its_terminal_hangs_up(plain: bool, said: &str) {
    if !teleop_e2e::tmux_available("top_e2e") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let (log, stderr) = (dir.path().join("top.log"), dir.path().join("top.stderr"));
    let port = free_ports(1)[0];
    let name = format!("teleop-top-hangup-{port}");
    // `exec`: the pane's process is the dashboard itself, not a shell around it. Its stderr
    // goes to a file, so what it says as it ends is not lost with the pane.
    let top = format!(
        "exec {} top --session 6 {} --duration-s 120 --listen {} --log {} 2>{}",
        binary("master-console").display(),
        if plain { "--plain" } else { "" },
        endpoint(port),
        log.display(),
        stderr.display()
    );
    let pane = TmuxSession::start(&name, &top);
    let said_so_far = || {
        let read = |p: &std::path::Path| std::fs::read_to_string(p).unwrap_or_default();
        format!("log:\n{}\nstderr:\n{}", read(&log), read(&stderr))
    };
    let pid = tmux(&["display-message", "-p", "-t", &name, "#{pane_pid}"]);
    let pid: u32 = pid.trim().parse().unwrap_or_else(|e| panic!("no pane pid ({e}: '{pid}'); {}", said_so_far()));
    let shown = pane.wait_for(Duration::from_secs(20), |s| shown_mode(s, plain).is_some());
    shown.unwrap_or_else(|s| panic!("the dashboard did not start:\n{s}\n{}", said_so_far()));
    assert!(running(pid), "the dashboard ended before its terminal went away; {}", said_so_far());
    drop(pane); // kill-session: the pane's terminal hangs up.
    let until = std::time::Instant::now() + Duration::from_secs(10);
    while running(pid) && std::time::Instant::now() < until {
        std::thread::sleep(Duration::from_millis(100));
    }
    let still_running = running(pid);
    if still_running {
        // SIGKILL: SIGTERM did not end it in this state.
        Command::new("kill").args(["-9", &pid.to_string()]).status().unwrap();
    }
    let told = said_so_far();
    assert!(!still_running, "the dashboard still ran 10 s after its terminal hung up; {told}");
    assert!(told.contains(said), "{told}");
    assert!(!told.contains("panicked"), "{told}");
}

#[test]
fn the_terminal_ui_exits_when_its_terminal_hangs_up() {
    dashboard_exits_when_its_terminal_hangs_up(false, "the terminal hung up");
}

#[test]
fn the_plain_view_exits_when_its_terminal_hangs_up() {
    dashboard_exits_when_its_terminal_hangs_up(true, "top done");
}
