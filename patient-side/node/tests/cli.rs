//! The patient's command line: help, bad configs, the default config.

use std::path::Path;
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
    let c = patient_stack::config::PatientConfig::parse(&text).unwrap();
    assert_eq!(c, patient_stack::config::PatientConfig::default());
}

#[test]
fn eval_all_writes_every_table_and_figure_and_names_the_data_set() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("eval");
    let run = patient()
        .args(["eval", "all", "--subjects", "2", "--trials-per-subject", "2", "--max-seconds", "12", "--threads", "2"])
        .args(["--record-trial", "1"])
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let printed: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
    assert_eq!(printed["synthetic"], true);
    assert!(printed["speed_vs_real_time"].as_f64().unwrap() > 1.0);
    for f in ["results.md", "fig7.csv", "table2.csv", "fig8_timers.csv", "fig8_packets.csv", "summary.json"] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    let md = std::fs::read_to_string(out.join("results.md")).unwrap();
    assert!(md.contains("SYNTHETIC") && md.contains("Table II") && md.contains("Fig. 7"), "{md}");
    assert!(md.contains("Manifest:") && md.contains("teleop-synthetic-peg-transfer"), "the manifest is named");
    assert!(md.contains("0.008 / 0.19 / 0.83 / 94 / 3.62"), "the paper's adaptive row beside ours");
    assert!(md.contains("Table II, paper protocol") && md.contains("Table II, live protocol"), "both protocols");
    assert!(md.contains("The paper's definitions") && md.contains("Can a timer reach F1"), "{md}");
    let table2 = std::fs::read_to_string(out.join("table2.csv")).unwrap();
    for protocol in ["paper", "live"] {
        for timer in ["mean", "median", "median_std", "median_c_sigma", "never_fire", "adaptive", "adaptive_untuned"] {
            let row = table2
                .lines()
                .find(|l| l.starts_with(&format!("{timer},")) && l.ends_with(&format!(",{protocol},ours")));
            assert!(row.is_some(), "{timer} ({protocol}) missing:\n{table2}");
        }
    }
    // never_fire has no triggers: its latency is empty, with the reason, not 0.
    let never = table2.lines().find(|l| l.starts_with("never_fire,")).unwrap();
    assert!(never.contains(",,") && never.contains("no triggers"), "{never}");
    let fig7 = std::fs::read_to_string(out.join("fig7.csv")).unwrap();
    for m in ["hold", "constant_velocity", "kalman", "ukf"] {
        assert!(fig7.contains(&format!(",{m},")), "{m} missing from fig7.csv");
    }
    // MP names contain commas: quoted, so every row has the header's nine fields.
    assert!(fig7.contains(",\"Touch(Grasper, Peg)\","), "{fig7}");
    let unquoted_fields = |l: &str| l.split('"').step_by(2).map(|p| p.matches(',').count()).sum::<usize>();
    assert!(fig7.lines().all(|l| unquoted_fields(l) == 10), "{fig7}");
    assert!(fig7
        .lines()
        .skip(1)
        .all(|l| l.ends_with(",paper,ours") || l.ends_with(",live,ours") || l.ends_with(",none")));
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["dataset"]["synthetic"], true);
    assert_eq!(summary["protocols"].as_array().unwrap().len(), 2);
    assert_eq!(summary["protocols"][0]["folds"].as_array().unwrap().len(), 2);

    // Every run of the recorded trial is an MCAP with executed and intended poses and modes.
    let recs: Vec<_> = std::fs::read_dir(out.join("recordings")).unwrap().map(|e| e.unwrap().path()).collect();
    assert_eq!(
        recs.len(),
        2 * (20 + 7),
        "per protocol, Fig. 7's 20 runs (4 methods on 5 networks) and Table II's 7: {recs:?}"
    );
    let table2 = recs.iter().find(|p| p.to_string_lossy().contains("live_table2_loss-25+exp50ms_median.mcap")).unwrap();
    let rec = teleop_record::read_recording(table2).unwrap();
    let n = |topic: &str| rec.on_topic(topic).count();
    assert!(n("/psm1/tool_pose") > 1000 && n("/psm2/intended_pose") == n("/psm1/tool_pose"));
    assert!(n("/patient/mode_event") > 10, "the median timer switches often under reordering");

    // Bad input: a trial index past the data set, and a missing data set, are errors that say so.
    let bad = patient()
        .args(["eval", "fig7", "--subjects", "1", "--trials-per-subject", "1", "--record-trial", "5"])
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--record-trial 5"));
    // Bad input: a missing data set is an error that names the path.
    let bad = patient().args(["eval", "fig7", "--data", "/nonexistent/data"]).arg("--out").arg(&out).output().unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("/nonexistent/data"));
}

/// A SYNTHETIC console session in the study's device units (a synthetic trial's path at
/// 493 Hz with timing jitter, the clutch released for a second) is evaluated without labels.
#[test]
fn eval_takes_console_sessions_without_labels() {
    let dir = tempfile::tempdir().unwrap();
    let scale = teleop_data::console_csv::ConsoleCsvScale::default();
    let csv = dir.path().join("synthetic-console.csv");
    std::fs::write(&csv, teleop_data::synthetic::console_session_csv(20.0, 493.0, 3, &scale).unwrap()).unwrap();

    let out_dir = dir.path().join("eval");
    let out = patient()
        .args(["eval", "fig7", "--threads", "1", "--data"])
        .arg(format!("console-csv:{}", csv.display()))
        .arg("--out")
        .arg(&out_dir)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out_dir.join("summary.json")).unwrap()).unwrap();
    let live = &summary["protocols"][1];
    assert_eq!(live["protocol"]["protocol"], "live");
    assert!(live["simulated_s"].as_f64().unwrap() > 100.0, "{}", live["simulated_s"]);
    let fig7 = std::fs::read_to_string(out_dir.join("fig7.csv")).unwrap();
    // Pooled rows only (no labels), and recovery beats none at 25 % loss.
    assert!(!fig7.contains("Touch("), "{fig7}");
    let (none, cv) = (pooled_rmse_mm(&fig7, "loss-25", "hold"), pooled_rmse_mm(&fig7, "loss-25", "constant_velocity"));
    assert!(none.is_finite() && cv.is_finite() && cv < none, "hold {none} mm, constant velocity {cv} mm");
}

/// Fig. 7's pooled position RMSE of `method` on `network` (live protocol) in `fig7.csv`.
fn pooled_rmse_mm(fig7: &str, network: &str, method: &str) -> f64 {
    let row = fig7
        .lines()
        .find(|l| {
            l.starts_with(&format!("{network},"))
                && l.contains(&format!(",{method},\"all MPs\","))
                && l.contains(",live,")
        })
        .unwrap_or_else(|| panic!("no pooled row for {network} {method}:\n{fig7}"));
    row.split(',').nth(4).and_then(|v| v.parse().ok()).unwrap_or(f64::NAN)
}

/// A SYNTHETIC console session as the study's emulator logs it (`netfi-log:`), received in
/// bunches: the packets of each 6 ms slot arrive 20 µs apart at its end (a Wi-Fi-like link;
/// most gaps under 0.1 ms, one of 6 ms per slot). Streamed at those recorded times, nothing
/// lost: no E-Stop and no method more than 10 % worse than holding still; under loss on top,
/// constant velocity and Kalman no worse than holding still. `--timing even` removes the
/// bunching, and with it the false triggers.
#[test]
fn eval_streams_a_bunched_packet_log_at_its_recorded_times() {
    use teleop_data::netfi_log::{deliver_in_slots, netfi_records_from_csv, write_netfi_log};
    let dir = tempfile::tempdir().unwrap();
    let scale = teleop_data::console_csv::ConsoleCsvScale::default();
    let csv = teleop_data::synthetic::console_session_csv(20.0, 500.0, 3, &scale).unwrap();
    let mut records = netfi_records_from_csv(&csv, Path::new("synthetic.csv")).unwrap();
    deliver_in_slots(&mut records, 6_000_000, 20_000);
    let log = dir.path().join("synthetic-bunched.bin");
    std::fs::write(&log, write_netfi_log(&records).unwrap()).unwrap();
    let run = |timing: &str| {
        let out_dir = dir.path().join(timing);
        let out = patient()
            .args(["eval", "fig7", "--threads", "2", "--protocol", "live", "--timing", timing, "--data"])
            .arg(format!("netfi-log:{}", log.display()))
            .arg("--out")
            .arg(&out_dir)
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let summary: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out_dir.join("summary.json")).unwrap()).unwrap();
        (std::fs::read_to_string(out_dir.join("fig7.csv")).unwrap(), summary)
    };
    let (fig7, summary) = run("recorded");
    let cells = summary["protocols"][0]["cells"].as_array().unwrap().clone();
    let lossless: Vec<&serde_json::Value> = cells.iter().filter(|c| c["network"] == "loss-00").collect();
    assert_eq!(lossless.len(), 4, "every method runs lossless too");
    assert!(lossless.iter().all(|c| c["estops"] == 0), "{lossless:?}");
    let false_triggers = lossless[0]["detection"]["fp"].as_u64().unwrap();
    assert!(false_triggers > 100, "bunching makes the paper's timer fire: {false_triggers}");
    let hold = pooled_rmse_mm(&fig7, "loss-00", "hold");
    for method in ["constant_velocity", "kalman", "ukf"] {
        let e = pooled_rmse_mm(&fig7, "loss-00", method);
        assert!(e <= 1.1 * hold, "lossless {method} {e} mm against hold {hold} mm");
    }
    for network in ["loss-25", "loss-50"] {
        let hold = pooled_rmse_mm(&fig7, network, "hold");
        for method in ["constant_velocity", "kalman"] {
            let e = pooled_rmse_mm(&fig7, network, method);
            assert!(e <= hold, "{network}: {method} {e} mm against hold {hold} mm");
        }
    }
    let (_, even) = run("even");
    let even_fp = even["protocols"][0]["cells"].as_array().unwrap().iter().find(|c| c["network"] == "loss-00").unwrap()
        ["detection"]["fp"]
        .as_u64()
        .unwrap();
    assert!(even_fp * 10 < false_triggers, "evenly timed: {even_fp} false triggers against {false_triggers}");
}

/// COMPASS kinematics without `motion_primitives/` (SYNTHETIC here) give the pooled
/// deviation only, not 0 s of evaluation.
#[test]
fn eval_takes_compass_trials_without_labels() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("syn");
    teleop_data::synthetic::generate_dataset(&data, 1, 2, 5).unwrap();
    std::fs::remove_dir_all(data.join("motion_primitives")).unwrap();
    let out_dir = dir.path().join("eval");
    let out = patient()
        .args(["eval", "fig7", "--threads", "1", "--max-seconds", "20", "--data"])
        .arg(&data)
        .arg("--out")
        .arg(&out_dir)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let fig7 = std::fs::read_to_string(out_dir.join("fig7.csv")).unwrap();
    let pooled: Vec<&str> = fig7.lines().filter(|l| l.contains("\"all MPs\"")).collect();
    assert_eq!(pooled.len(), 2 * 20, "one pooled row per protocol, network and method:\n{fig7}");
    assert!(fig7.lines().count() == 2 * 20 + 1, "no per-MP rows without labels:\n{fig7}");
    assert!(pooled.iter().all(|l| l.split(',').nth(6).is_some_and(|seg| seg.parse::<u64>().unwrap() > 0)), "{fig7}");
}

/// `train recognizer` on a tiny SYNTHETIC set writes the weights, a header that says where
/// they come from, and the loss curve; a second run with the seed gives the same bytes.
#[test]
fn train_recognizer_writes_weights_header_and_curve_reproducibly() {
    let dir = tempfile::tempdir().unwrap();
    let train = |out: &std::path::Path| {
        let run = patient()
            .args(["train", "recognizer", "--subjects", "4", "--trials-per-subject", "1", "--max-seconds", "20"])
            .args(["--max-epochs", "2", "--seed", "5", "--out"])
            .arg(out)
            .output()
            .unwrap();
        assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
        let printed: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
        assert_eq!(printed["synthetic"], true);
        std::fs::read(out.join("recognizer_all.safetensors")).unwrap()
    };
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    assert_eq!(train(&a), train(&b), "same data, seed and threads: the same weights");
    let header: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(a.join("recognizer_all.json")).unwrap()).unwrap();
    assert_eq!(header["model"], "teleop-mp-recognizer");
    assert_eq!(header["training"]["train"]["seed"], 5);
    assert_eq!(header["training"]["fold"], "all");
    assert!(header["training"]["data_set"]["manifest"]["synthetic"].as_bool().unwrap());
    assert!(header["training"]["revision"].as_str().is_some_and(|r| !r.is_empty()));
    let curve = std::fs::read_to_string(a.join("recognizer_all_curve.csv")).unwrap();
    assert_eq!(curve.lines().count(), 3, "a header and two epochs:\n{curve}");
    // A fold that the data set does not have is an error that lists the ones it has.
    let bad = patient()
        .args([
            "train",
            "recognizer",
            "--subjects",
            "1",
            "--trials-per-subject",
            "2",
            "--max-seconds",
            "5",
            "--fold",
            "7",
            "--out",
        ])
        .arg(dir.path().join("c"))
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(
        String::from_utf8_lossy(&bad.stderr).contains("trial numbers are [1, 2]"),
        "{}",
        String::from_utf8_lossy(&bad.stderr)
    );
}

/// A COMPASS-layout set in the real format: the four **real** DESK label files of
/// `shared/data` (COMPASS object names, two-label lines, irregularities), each used for two
/// of eight trials (S01–S04 × T01–T02), beside kinematics in
/// the real 16-column layout, scaled like the real first row and with its quaternion sign
/// flips, but whose motion is **synthetic** (a pattern per labelled MP), and no manifest.
fn real_format_set(root: &std::path::Path) {
    let fixtures = concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared/data/tests/fixtures/motion_primitives");
    std::fs::create_dir_all(root.join("kinematics")).unwrap();
    std::fs::create_dir_all(root.join("motion_primitives")).unwrap();
    // First data row of the real Peg_Transfer_S01_T01.csv, for scale.
    let base = [
        [0.0909959, -0.0478707, 0.0816966, 0.2208655, -0.184743, 0.7276337, 0.6226055, 0.98496472],
        [-0.0340709, -0.0472889, 0.0906154, -0.2631081, -0.2482106, 0.6702761, -0.6479935, 0.57513446],
    ];
    let real = ["Peg_Transfer_S01_T02", "Peg_Transfer_S04_T01", "Peg_Transfer_S06_T01", "Peg_Transfer_S08_T01"];
    // Four subjects × trial numbers 1 and 2, each taking one of the real label files.
    for (i, name) in (1..=4).flat_map(|s| (1..=2).map(move |t| format!("Peg_Transfer_S0{s}_T0{t}"))).enumerate() {
        let labels = std::fs::read_to_string(format!("{fixtures}/{}.txt", real[i % 4])).unwrap();
        std::fs::write(root.join("motion_primitives").join(format!("{name}.txt")), &labels).unwrap();
        let ranges: Vec<(usize, usize, u8)> = labels
            .lines()
            .skip(1)
            .filter_map(|line| {
                let f: Vec<&str> = line.split_whitespace().collect();
                Some((f.first()?.parse().ok()?, f.get(1)?.parse().ok()?, 1 + (f.get(2)?.len() % 5) as u8))
            })
            .collect();
        let frames = ranges.iter().map(|r| r.1 + 1).max().unwrap() + 30;
        let mut phase = vec![0u8; frames];
        for (a, b, code) in ranges {
            phase[a..=b].fill(code);
        }
        let mut kin = String::from("PSM1_position_x\tPSM1_position_y\tPSM1_position_z\tPSM1_orientation_x\tPSM1_orientation_y\tPSM1_orientation_z\tPSM1_orientation_w\tPSM1_gripper_angle\tPSM2_position_x\tPSM2_position_y\tPSM2_position_z\tPSM2_orientation_x\tPSM2_orientation_y\tPSM2_orientation_z\tPSM2_orientation_w\tPSM2_gripper_angle\n");
        for (k, code) in phase.iter().enumerate() {
            let t = k as f64 / 30.0;
            let row: Vec<String> = (0..2)
                .flat_map(|a| {
                    let c = f64::from(*code);
                    let sign = if (k / 97) % 2 == 1 { -1.0 } else { 1.0 };
                    let b = base[a];
                    let v = [
                        b[0] + 0.004 * c * (0.7 * t).sin(),
                        b[1] + 0.002 * c,
                        b[2] + 0.003 * (c * t).cos(),
                        sign * b[3],
                        sign * b[4],
                        sign * b[5],
                        sign * b[6],
                        0.2 * c,
                    ];
                    v.into_iter().map(|x| format!("{x:.7}")).collect::<Vec<_>>()
                })
                .collect();
            kin.push_str(&row.join("\t"));
            kin.push('\n');
        }
        std::fs::write(root.join("kinematics").join(format!("{name}.csv")), kin).unwrap();
    }
}

/// The same commands train and evaluate the recognizer unchanged on a set in the real COMPASS
/// format ([`real_format_set`]): the folds are the trial numbers, nothing matches the shipped
/// models, so every fold trains; results say they are not synthetic.
#[test]
fn the_recognizer_trains_and_evaluates_on_the_real_compass_format() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("compass");
    real_format_set(&data);
    let out = dir.path().join("models");
    let run = patient()
        .args(["train", "recognizer", "--fold", "1", "--max-epochs", "2", "--max-seconds", "30", "--data"])
        .arg(&data)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let header: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("recognizer_T01.json")).unwrap()).unwrap();
    assert_eq!(header["frame_rate_hz"], 30.0);
    assert_eq!(header["training"]["data_set"]["manifest"]["synthetic"], false);
    assert!(out.join("recognizer_T01.safetensors").exists() && out.join("recognizer_T01_curve.png").exists());
    let eval_dir = dir.path().join("recognition");
    let recognition = |out: &std::path::Path, models: Option<&std::path::Path>| {
        let mut cmd = patient();
        cmd.args(["eval", "recognition", "--max-seconds", "30", "--data"]).arg(&data).arg("--out").arg(out);
        if let Some(m) = models {
            cmd.arg("--models").arg(m);
        }
        cmd.output().unwrap()
    };
    let read = |out: &std::path::Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(out.join("recognition.json")).unwrap()).unwrap()
    };
    let run = recognition(&eval_dir, None);
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let r = read(&eval_dir);
    assert!(r["accuracy"].as_f64().is_some_and(|a| (0.0..=1.0).contains(&a)), "{r}");
    assert_eq!(r["synthetic"], false);
    assert_eq!(r["models"], serde_json::json!(["trained", "trained"]), "trial numbers 1 and 2, both trained");
    assert_eq!(r["folds"].as_array().map(Vec::len), Some(2));
    // Scoring the saved fold models again, without training, gives the same numbers.
    let saved = eval_dir.join("models");
    let again = dir.path().join("again");
    let run = recognition(&again, Some(&saved));
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let r2 = read(&again);
    assert_eq!(r2["accuracy"], r["accuracy"]);
    assert!(r2["models"][0].as_str().is_some_and(|m| m.ends_with("recognizer_T01")), "{r2}");
    // A corrupt model file is an error at start that names it.
    std::fs::write(saved.join("recognizer_T02.safetensors"), b"not safetensors").unwrap();
    let run = recognition(&dir.path().join("bad"), Some(&saved));
    assert!(!run.status.success());
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(stderr.contains("recognizer_T02.safetensors"), "{stderr}");
    assert!(!dir.path().join("bad").join("recognition.json").exists(), "nothing scored before the error");
}

/// A user error is one clear message, not a stack trace, even with RUST_BACKTRACE=1.
#[test]
fn user_errors_print_no_backtrace() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("bad.toml");
    std::fs::write(&p, "[robot]\nhome_joints = [0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 0.4]\n").unwrap();
    let out = patient().env("RUST_BACKTRACE", "1").args(["run", "--config"]).arg(&p).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("error: ") && err.contains("robot.home_joints[2]") && err.contains("bad.toml"), "{err}");
    assert!(!err.to_lowercase().contains("backtrace"), "{err}");
}
