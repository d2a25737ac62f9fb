//! The console's command line: help and bad flags.

use std::process::Command;

fn console() -> Command {
    Command::new(env!("CARGO_BIN_EXE_master-console"))
}

#[test]
fn help_explains_every_option() {
    let out = console().args(["stream", "--help"]).output().unwrap();
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    for opt in [
        "--source",
        "--rate-hz",
        "--duration-s",
        "--reset-after-estop-s",
        "--reset-at-s",
        "--interactive",
        "--record",
        "--listen",
        "--connect",
    ] {
        assert!(text.contains(opt), "stream --help lacks {opt}:\n{text}");
    }
}

#[test]
fn bad_flags_fail_with_a_clear_message() {
    let out = console().args(["stream", "--source", "bogus"]).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("compass:PATH"));
    let out = console().args(["stream", "--rate-hz", "0"]).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--rate-hz"));
    let out = console().args(["stream", "--source", "compass:/no/such/trial.csv"]).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("/no/such/trial.csv"));
}
