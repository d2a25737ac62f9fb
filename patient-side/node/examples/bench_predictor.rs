//! Bench: one horizon of the MP-conditioned predictor at batch 1 on one thread.
//!
//! `cargo run --release -p patient-side --example bench_predictor -- MODEL_STEM [--windows N]`
//!
//! MODEL_STEM is a saved predictor (`runs/models/predictor_T01` for
//! `runs/models/predictor_T01.safetensors` and `.json`, from `patient-side train predictor`).
//! Times `Predictor::predict` (window features, standardisation, the forward pass and the
//! poses of the 1 s horizon) over windows of a synthetic trial. Baseline in the same run: the
//! Kalman filter predicting the same horizon command by command at the 30 Hz frame rate
//! (30 steps), what the horizon replaces. Prints JSON.

use std::time::Instant;

use patient_core::in_sequence::InSequence;
use patient_core::predictor::{KalmanConfig, KalmanPredictor, ShortTermPredictor};
use patient_learned::predictor::{Predictor, WindowInput};
use teleop_protocol::pose::BimanualDelta;

/// p50, p90, p99, max and n of `v` (teleop_stats::quantile).
fn percentiles(v: Vec<f64>) -> serde_json::Value {
    serde_json::json!(teleop_stats::quantile::Summary::of(v))
}

fn main() {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        std::env::set_var("RAYON_NUM_THREADS", "1");
    }
    let args: Vec<String> = std::env::args().collect();
    let stem = args.get(1).expect("usage: bench_predictor MODEL_STEM [--windows N]");
    let n: usize =
        args.iter().position(|a| a == "--windows").and_then(|i| args.get(i + 1)?.parse().ok()).unwrap_or(3000);
    let (model, _) = Predictor::load(std::path::Path::new(stem)).expect("a saved predictor");
    let g = teleop_data::synthetic::generate_trial("S01", 1, teleop_data::dataset::Skill::Intermediate, 3);
    let trial = teleop_data::compass::parse_kinematics(&g.kinematics_tsv, std::path::Path::new("bench.csv"))
        .expect("kinematics");
    let labels = teleop_data::labels::parse_labels(&g.labels_txt, std::path::Path::new("bench.txt"))
        .expect("labels")
        .per_frame(trial.frames.len(), Default::default())
        .expect("labels per frame");
    let mp: Vec<_> = labels.iter().map(|l| l.arm).collect();
    let w = model.cfg.window;
    let ends = trial.frames.len() - w;
    let mut timed = Vec::with_capacity(n);
    for k in 0..n {
        let s = k % ends;
        let input = WindowInput { poses: &trial.frames[s..s + w], mp: model.cfg.use_mp.then(|| &mp[s..s + w]) };
        let t0 = Instant::now();
        let h = model.predict(&input).expect("inference");
        timed.push(t0.elapsed().as_secs_f64() * 1e6);
        assert_eq!(h.len(), model.cfg.horizon);
    }
    let mut kalman = InSequence::new(KalmanPredictor::new(KalmanConfig::default()), 64);
    let mut base = Vec::with_capacity(n);
    let mut seq = 0u64;
    for _ in 0..n {
        kalman.observe(seq, &BimanualDelta::zero());
        let t0 = Instant::now();
        for i in 1..=model.cfg.horizon as u64 {
            kalman.predict(seq + i).expect("kalman");
        }
        base.push(t0.elapsed().as_secs_f64() * 1e6);
        seq += model.cfg.horizon as u64 + 1;
    }
    let report = serde_json::json!({
        "model": stem, "config": model.cfg,
        "horizon_batch1_one_thread_us": percentiles(timed),
        "baseline_kalman_horizon_us": percentiles(base),
        "rayon_num_threads": std::env::var("RAYON_NUM_THREADS").ok(),
    });
    println!("{}", serde_json::to_string_pretty(&report).expect("json"));
}
