//! The patient's command line: help, bad configs, the default config.

use std::process::Command;

fn patient() -> Command {
    Command::new(env!("CARGO_BIN_EXE_patient-side"))
}

#[test]
fn help_explains_every_option() {
    let out = patient().args(["run", "--help"]).output().unwrap();
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    for opt in
        ["--session", "--config", "--direct", "--record", "--summary-out", "--duration-s", "--listen", "--connect"]
    {
        assert!(text.contains(opt), "run --help lacks {opt}:\n{text}");
    }
    let out = patient().arg("--help").output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("summarize") && text.contains("run"), "{text}");
}

#[test]
fn bad_config_fails_at_start_naming_the_key() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("bad.toml");
    std::fs::write(&p, "[controller]\nt_max_ms = 0\n").unwrap();
    let out = patient().args(["run", "--config"]).arg(&p).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("controller.t_max_ms"), "{err}");
    std::fs::write(&p, "[robot]\nhome_joint = [0]\n").unwrap();
    let out = patient().args(["run", "--config"]).arg(&p).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("home_joint"));
    let out = patient().args(["run", "--duration-s", "-3"]).output().unwrap();
    assert!(!out.status.success());
}

#[test]
fn default_config_round_trips() {
    let out = patient().arg("default-config").output().unwrap();
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    let c = patient_side::config::PatientConfig::parse(&text).unwrap();
    assert_eq!(c, patient_side::config::PatientConfig::default());
}
