//! The evaluation harness on a small synthetic data set: the tuning replay agrees with the
//! real controller, runs are deterministic, and the paper's qualitative findings hold.

use netem::Profile;
use patient_core::timer::{AdaptiveTimer, AdaptiveTimerConfig};
use patient_eval::experiments::{default_loss_profiles, evaluate, table2_profile, EvalPlan};
use patient_eval::protocol::StreamSpec;
use patient_eval::session::{run_session, SessionOptions};
use patient_eval::stream::{Delivery, TrialStream};
use patient_eval::tuning::{gap_records, score, tune, TuningGrid};
use patient_stack::config::{PatientConfig, TimerConfig};
use patient_stack::registry::{self, build_timer, ShortTermKind, TIMER_KINDS};
use teleop_data::dataset::Dataset;
use teleop_data::interpolation::Interpolation;

/// A synthetic data set of `subjects × trials`, each cut to `seconds`.
fn dataset(subjects: usize, trials: u32, seconds: f64) -> (tempfile::TempDir, Dataset) {
    let dir = tempfile::tempdir().unwrap();
    teleop_data::synthetic::generate_dataset(dir.path(), subjects, trials, 7).unwrap();
    let mut ds = Dataset::load(dir.path()).unwrap();
    ds.truncate_to_seconds(seconds);
    (dir, ds)
}

fn loss25() -> Profile {
    default_loss_profiles().into_iter().find(|p| p.name == "loss-25").unwrap().profile
}

#[test]
fn tuning_replay_scores_exactly_what_the_closed_loop_controller_does() {
    let (_dir, ds) = dataset(1, 1, 40.0);
    let stream = TrialStream::from_trial(&ds.trials[0], &StreamSpec::live(500.0, Interpolation::Cubic));
    // Reordering delay (Table II's network) and plain bursty loss.
    for (name, mut profile) in [("table2", table2_profile(&loss25(), false)), ("loss-25", loss25())] {
        profile.seed = 3;
        let delivery = Delivery::through(&stream, &profile);
        let mut cfg = PatientConfig::default();
        cfg.predictor.short_term = &registry::HOLD;
        let gaps = gap_records(&stream, &delivery, &cfg.controller.monitor, 1_000_000);
        for &kind in TIMER_KINDS {
            cfg.timer = TimerConfig { kind, min_margin_ms: 0.0, ..TimerConfig::default() };
            let closed = run_session(&stream, &delivery, &cfg, &SessionOptions::default()).detection;
            let replay = score(&gaps, build_timer(&cfg.timer).as_ref(), 1_000_000);
            if kind == &registry::NEVER_FIRE {
                assert_eq!(closed.tp + closed.fp, 0, "never_fire fired: {closed:?}");
            } else {
                assert!(closed.tp + closed.fp > 50, "{kind:?}: too few triggers to compare: {closed:?}");
            }
            assert_eq!(
                (closed.tp, closed.fp, closed.fn_, closed.tn, closed.masked),
                (replay.tp, replay.fp, replay.fn_, replay.tn, replay.masked),
                "{kind:?}, {name}"
            );
            assert!((closed.latency_sum_ms - replay.latency_sum_ms).abs() < 1e-6);
        }
        // The grid search's fast path scores its winner exactly as `score` does.
        let base = patient_core::timer::AdaptiveTimerConfig::default();
        let t = tune(&gaps, &base, &TuningGrid::default(), 1_000_000);
        let winner = AdaptiveTimer { cfg: AdaptiveTimerConfig { c1: t.c1, gamma: t.gamma, delta: t.delta, ..base } };
        assert_eq!(score(&gaps, &winner, 1_000_000), t.train_counts, "{name}");
        assert!(t.candidates >= 100);
    }
}

fn plan(fig7: bool, table2: bool, predictors: Vec<&'static ShortTermKind>) -> EvalPlan {
    EvalPlan {
        fig7,
        table2,
        fig7_predictors: predictors,
        loss_profiles: default_loss_profiles(),
        table2_predictors: vec![&registry::KALMAN],
        table2_in_order: false,
        base: PatientConfig::default(),
        stream: StreamSpec::live(500.0, Interpolation::Cubic),
        seed: 11,
        threads: 2,
        grid: TuningGrid::default(),
        fig8_trial: 0,
        fig8_window_s: (2.0, 4.0),
        session: SessionOptions::default(),
        record_trial: None,
        horizon_sources: Default::default(),
        tune_predictors: false,
    }
}

fn rmse(res: &patient_eval::experiments::EvalResults, exp: &str, net: &str, method: &str) -> f64 {
    res.cells[&(exp.to_string(), net.to_string(), method.to_string())].deviation.all.position_rmse_mm()
}

#[test]
fn deviation_rises_with_loss_without_recovery_and_predictors_reduce_it() {
    let (_dir, ds) = dataset(2, 1, 30.0);
    let res =
        evaluate(&ds, &plan(true, false, vec![&registry::HOLD, &registry::KALMAN, &registry::UKF]), &|_, _, _| {});
    let nets = ["loss-00", "loss-05", "loss-10", "loss-25", "loss-50"];
    let hold: Vec<f64> = nets.iter().map(|n| rmse(&res, "fig7", n, "hold")).collect();
    assert!(hold[0] < 0.1, "lossless deviation is the arm's tracking floor: {hold:?}");
    for w in hold.windows(2) {
        assert!(w[1] > w[0], "no-recovery deviation must rise with the loss rate: {hold:?}");
    }
    for pred in ["kalman", "ukf"] {
        for n in ["loss-25", "loss-50"] {
            let (h, p) = (rmse(&res, "fig7", n, "hold"), rmse(&res, "fig7", n, pred));
            assert!(p < h, "{pred} at {n}: {p} mm, not below no recovery {h} mm");
        }
    }
    // Same seed, same numbers.
    let again = evaluate(&ds, &plan(true, false, vec![&registry::HOLD]), &|_, _, _| {});
    assert_eq!(rmse(&again, "fig7", "loss-25", "hold"), rmse(&res, "fig7", "loss-25", "hold"));
}

#[test]
fn table2_tuned_adaptive_timer_meets_its_false_positive_bound() {
    let (_dir, ds) = dataset(3, 2, 30.0);
    let res = evaluate(&ds, &plan(false, true, vec![]), &|_, _, _| {});
    assert_eq!(res.folds.len(), 2, "one fold per super-trial");
    let cell = |m: &str| &res.cells[&("table2".to_string(), "loss-25+exp50ms".to_string(), m.to_string())];
    for f in &res.folds {
        assert!(f.tuning.met_max_fpr, "{:?}", f.tuning);
    }
    let adaptive = &cell("adaptive").detection;
    assert!(adaptive.fpr() <= 0.02, "held-out FPR {}", adaptive.fpr());
    // Median is the most trigger-happy baseline; Mean the least sensitive of the two.
    assert!(cell("median").detection.fpr() > adaptive.fpr());
    assert!(cell("median").detection.fnr() <= cell("mean").detection.fnr());
    assert!(!res.fig8_traces.is_empty() && !res.fig8_packets.is_empty());
}

/// The default `[task_frame]` registration puts each synthetic grasper's rest pose on the
/// simulated PSM's home pose: a synthetic trial starts where the arms are.
#[test]
fn the_default_registration_puts_the_synthetic_rest_pose_on_home() {
    let cfg = patient_stack::config::PatientConfig::default();
    let frame = cfg.task_frame.task_frame();
    let home = patient_robot::arm::SimulatedArm::new(cfg.robot.clone()).measured();
    for a in 0..teleop_protocol::wire::ARM_COUNT {
        let rest = teleop_data::synthetic::rest_pose(a);
        let registered = frame.arms[a].to_base(&rest);
        assert!((registered.position_m - home.position_m).norm() < 1e-9, "arm {a}: {registered:?} vs {home:?}");
        assert!(registered.orientation.angle_to(&home.orientation) < 1e-9, "arm {a}");
        let back = frame.arms[a].to_task(&home);
        assert!((back.position_m - rest.position_m).norm() < 1e-9, "arm {a}");
    }
}

#[test]
fn predictor_constants_are_tuned_on_each_folds_training_trials_only() {
    let (_dir, ds) = dataset(2, 3, 15.0);
    let mut p = plan(true, false, vec![&registry::HOLD, &registry::CONSTANT_VELOCITY, &registry::KALMAN]);
    p.stream = StreamSpec::paper();
    p.loss_profiles.retain(|n| n.name == "loss-25");
    p.tune_predictors = true;
    let res = evaluate(&ds, &p, &|_, _, _| {});
    let name = |i: &usize| format!("{}_T{:02}", ds.trials[*i].subject, ds.trials[*i].trial);
    let folds = ds.loso_folds();
    assert_eq!(res.folds.len(), folds.len());
    for (fold, info) in folds.iter().zip(&res.folds) {
        let test: Vec<String> = fold.test.iter().map(name).collect();
        let train: Vec<String> = fold.train.iter().map(name).collect();
        let kinds: Vec<&str> = info.predictors.iter().map(|t| t.kind).collect();
        assert_eq!(kinds, ["constant_velocity", "kalman"], "hold has nothing to tune");
        for t in &info.predictors {
            assert_eq!(t.tuned_on, train, "fold T{:02}, {}", fold.held_out_trial, t.kind);
            assert!(t.tuned_on.iter().all(|n| !test.contains(n)), "a test trial reached the tuning: {test:?}");
            assert!(t.objective.is_finite() && t.candidates >= 6, "{t:?}");
        }
    }
}

/// The Transformer in closed loop, fed its fold's recognizer online (as live) and the data
/// set's labels (`transformer_oracle_mp`), on a trial neither model saw (synthetic, another
/// seed than the shipped models' set): the recognizer's MPs are mostly right and not always
/// (it reads the measured poses, the labels are the truth), and a model without MP input
/// reports no MP feed.
#[test]
fn the_transformer_reads_its_mps_from_the_recognizer_or_from_the_labels() {
    use patient_eval::horizon_feed::{HorizonSource, RecognizerSource};
    use patient_learned::shipped;
    use std::sync::Arc;
    let (_dir, ds) = dataset(1, 1, 20.0);
    let spec = StreamSpec::paper();
    let stream = TrialStream::from_trial(&ds.trials[0], &spec);
    let mut profile = loss25();
    profile.seed = 5;
    let delivery = Delivery::through(&stream, &profile);
    let run = |kind: &'static ShortTermKind, src: HorizonSource| {
        let mut cfg = PatientConfig::default();
        cfg.predictor.short_term = kind;
        cfg.controller.monitor.nominal_period_ms = stream.period_ns as f64 / 1e6;
        let opts = SessionOptions { horizon_source: Some(src), ..SessionOptions::default() };
        run_session(&stream, &delivery, &cfg, &opts)
    };
    let model = Arc::new(shipped::fold_predictor("predictor", 1).unwrap().unwrap().0);
    let recognizer = RecognizerSource::new(shipped::fold_recognizer(1).unwrap().unwrap().0, 1_000_000, "T01".into());
    let fed = HorizonSource { model, latency_ns: 1_000_000, recognizer: Some(recognizer.unwrap()) };
    let oracle = HorizonSource { recognizer: None, ..fed.clone() };
    let by_recognizer = run(&registry::TRANSFORMER, fed).mp_feed.unwrap();
    let by_labels = run(&registry::TRANSFORMER, oracle).mp_feed.unwrap();
    assert!(by_recognizer.arm_frames > 800 && by_recognizer.arm_frames_in_recovery > 0, "{by_recognizer:?}");
    assert!(by_recognizer.wrong > 0, "a recognizer that is never wrong: {by_recognizer:?}");
    assert!(by_recognizer.wrong_fraction() < 0.3, "{by_recognizer:?}");
    assert!(by_labels.wrong_fraction() < by_recognizer.wrong_fraction(), "{by_labels:?} vs {by_recognizer:?}");
    let no_mp = Arc::new(shipped::fold_predictor("predictor_no_mp", 1).unwrap().unwrap().0);
    let no_mp = HorizonSource { model: no_mp, latency_ns: 1_000_000, recognizer: None };
    assert_eq!(run(&registry::TRANSFORMER_NO_MP, no_mp).mp_feed, None);
}
