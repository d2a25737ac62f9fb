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
    for key in ["mean_burst_length", "burst_length_histogram", "mean_gap_length", "reordered", "drops_by_cause"] {
        assert!(v.get(key).is_some(), "simulate JSON lacks {key}: {v}");
    }
    for key in ["p50", "p90", "p99", "max"] {
        assert!(v["delay_ms"].get(key).is_some(), "delay_ms lacks {key}");
    }
}

#[test]
fn trace_recorded_by_simulate_replays_to_the_same_statistics() {
    let dir = tempfile::tempdir().unwrap();
    let profile = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/netem/loss-25.toml");
    let trace = dir.path().join("t.csv");
    let out = relay()
        .args(["simulate", "--packets", "20000", "--profile", profile, "--record-trace"])
        .arg(&trace)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = std::fs::read_to_string(&trace).unwrap();
    assert_eq!(text.lines().count(), 20_001, "header + one line per packet");
    let recs = netem::trace::read_trace(&trace).unwrap();
    let mut p = netem::Pipeline::replay(recs);
    for i in 0..20_000u64 {
        p.process(i * 2_000_000);
    }
    let mut original: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    // simulate adds what made the numbers: the model and its semantics.
    assert_eq!(original["loss_model"], "markov_lomax");
    assert_eq!(original["semantics"], "ours");
    let o = original.as_object_mut().unwrap();
    o.remove("loss_model");
    o.remove("semantics");
    assert_eq!(serde_json::to_value(p.report()).unwrap(), original);
}

/// `fit` and `simulate` under NetFI's and the paper code's readings of eq. 7–8.
#[test]
fn fit_and_simulate_work_under_every_semantics() {
    let dir = tempfile::tempdir().unwrap();
    for (semantics, extra, name) in
        [("netfi", vec![], "netfi"), ("paper-code", vec!["--burst-start-probability", "0.02"], "paper_code")]
    {
        let out_path = dir.path().join(format!("{name}.toml"));
        let out = relay()
            .args([
                "fit",
                "--target-loss",
                "0.15",
                "--seed",
                "2",
                "--packets-per-eval",
                "20000",
                "--semantics",
                semantics,
            ])
            .args(&extra)
            .arg("--out")
            .arg(&out_path)
            .output()
            .unwrap();
        assert!(out.status.success(), "{semantics}: {}", String::from_utf8_lossy(&out.stderr));
        let text = std::fs::read_to_string(&out_path).unwrap();
        assert!(text.contains(&format!("semantics = \"{name}\"")), "{text}");
        let out = relay().args(["simulate", "--packets", "200000", "--profile"]).arg(&out_path).output().unwrap();
        assert!(out.status.success());
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(v["semantics"], name);
        let loss = v["loss_rate"].as_f64().unwrap();
        assert!((loss - 0.15).abs() < 0.015, "{name}: {loss}");
    }
    // paper_code needs its burst-start probability, and only it takes one.
    let out = relay()
        .args(["fit", "--target-loss", "0.1", "--semantics", "paper-code", "--out"])
        .arg(dir.path().join("x"))
        .output()
        .unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("--burst-start-probability"));
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "[loss]\nmodel = \"markov_lomax\"\ntransition = [[1.0,0,0,0],[1.0,0,0,0],[1.0,0,0,0],[1.0,0,0,0]]\nlomax_shape = [2.0,2,2,2]\nlomax_scale = [1.0,1,1,1]\nsemantics = \"paper_code\"\n").unwrap();
    let out = relay().args(["simulate", "--packets", "10", "--profile"]).arg(&bad).output().unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("burst_start_probability"));
}

#[test]
fn fit_writes_a_profile_that_loads_and_says_how_it_was_made() {
    let dir = tempfile::tempdir().unwrap();
    let out_path = dir.path().join("fit.toml");
    let out = relay()
        .args(["fit", "--target-loss", "0.2", "--seed", "5", "--packets-per-eval", "20000", "--out"])
        .arg(&out_path)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let p = netem::Profile::load(&out_path).unwrap();
    let text = std::fs::read_to_string(&out_path).unwrap();
    assert!(text.starts_with("# Markov/Lomax loss profile (ours semantics) fitted to 20.0 % loss"), "{text}");
    assert!(p.meta.contains_key("command") && p.meta.contains_key("measured_loss"));
    let measured = p.meta["measured_loss"].as_float().unwrap();
    assert!((measured - 0.2).abs() <= 0.005, "{measured}");
    let out = relay().args(["fit", "--target-loss", "1.2", "--out"]).arg(&out_path).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--target-loss"));
}

#[test]
fn bench_reports_the_documented_keys() {
    let out = relay()
        .args(["bench", "--rate", "1000", "--seconds", "0.5", "--throughput-messages", "5000", "--json"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for key in ["release_error_us", "passthrough_added_latency_us"] {
        for p in ["p50", "p90", "p99", "max"] {
            assert!(v[key][p].is_number(), "{key}.{p} missing: {v}");
        }
    }
    assert_eq!(v["release_error_us"]["count"].as_u64(), Some(500), "every delayed packet released: {v}");
    assert!(v["throughput_msgs_per_s"].as_f64().unwrap() > 0.0);
    assert_eq!(v["throughput"]["relay_batched"]["delivered"].as_u64(), Some(5000), "nothing lost: {v}");
}
