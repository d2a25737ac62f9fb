//! The relay's command line: help, bad profiles, offline simulation.

use std::process::Command;

fn relay() -> Command {
    Command::new(env!("CARGO_BIN_EXE_netem-relay"))
}

#[test]
fn help_explains_every_option() {
    let out = relay().args(["run", "--help"]).output().unwrap();
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    for opt in
        ["--session", "--profile", "--seed", "--duration-s", "--stats-out", "--listen", "--connect", "--zenoh-config"]
    {
        assert!(text.contains(opt), "run --help lacks {opt}:\n{text}");
    }
}

#[test]
fn bad_profile_fails_at_start_naming_the_key() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("bad.toml");
    std::fs::write(&p, "[loss]\nmodel = \"bernoulli\"\np = 2.0\n").unwrap();
    let out = relay().args(["run", "--profile"]).arg(&p).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("loss.p"), "{err}");
    let out = relay().args(["run", "--profile", "/no/such/profile.toml"]).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("/no/such/profile.toml"));
    let out = relay().args(["run", "--connect", "localhost"]).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("tcp/127.0.0.1:7447"), "endpoint hint");
}

#[test]
fn simulate_reports_loss_as_json() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("b.toml");
    std::fs::write(&p, "seed = 4\n[loss]\nmodel = \"bernoulli\"\np = 0.1\n").unwrap();
    let out = relay().args(["simulate", "--packets", "50000", "--profile"]).arg(&p).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let loss = v["loss_rate"].as_f64().unwrap();
    assert!((loss - 0.1).abs() < 0.01, "{loss}");
    assert_eq!(v["received"].as_u64(), Some(50_000));
}
