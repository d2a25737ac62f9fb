//! Bench: the live MP recognizer's cost, and what it does to the 1 kHz loop beside it.
//!
//! `cargo run --release -p patient-side --example bench_recognizer [-- --frames N --phase-s S --phases P]`
//!
//! 1. **Inference at batch 1, one thread** (`RAYON_NUM_THREADS=1`, as the live node sets it):
//!    the shipped model (`models/recognizer/recognizer_all`, embedded) pushed one frame at a
//!    time through a synthetic trial, timing each [`OnlineRecognizer::push`] with a full
//!    window: K11 features, standardisation and the forward pass, what the live thread pays
//!    per frame. Baseline in the same run: a push while the window is filling (the
//!    bookkeeping alone: no features, no inference).
//! 2. **The 1 kHz loop's period jitter**, with and without the model running: a thread ticks
//!    the patient loop (`PatientLoop::tick`, no packets) every 1 ms with the node's own
//!    `sleep_until`, and the recognizer thread runs at 30 Hz on the measured poses, as in the
//!    node, in `P` phases of `S` seconds cycling through three conditions: no model, the
//!    model on a normal thread, and the model on a `SCHED_IDLE` thread (what the node does,
//!    `teleop_node::clock::make_current_thread_background`). Reports |period − 1 ms|
//!    percentiles per condition.
//!
//! Prints JSON.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use patient_learned::live::OnlineRecognizer;
use patient_stack::config::PatientConfig;
use patient_stack::tick::PatientLoop;
use teleop_node::clock::{make_current_thread_background, sleep_until, Clock, MonotonicClock};
use teleop_protocol::pose::ArmPose;
use teleop_protocol::wire::ARM_COUNT;

/// p50, p90, p99, max and n of `v` (teleop_stats::quantile).
fn percentiles(v: Vec<f64>) -> serde_json::Value {
    serde_json::json!(teleop_stats::quantile::Summary::of(v))
}

fn arg(name: &str, default: f64) -> f64 {
    let args: Vec<String> = std::env::args().collect();
    args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).and_then(|v| v.parse().ok()).unwrap_or(default)
}

fn trial_frames() -> Vec<[ArmPose; ARM_COUNT]> {
    let g = teleop_data::synthetic::generate_trial("S01", 1, teleop_data::dataset::Skill::Intermediate, 3);
    let t = teleop_data::compass::parse_kinematics(&g.kinematics_tsv, std::path::Path::new("bench.csv"))
        .expect("the generator writes valid kinematics");
    t.frames
}

fn online() -> OnlineRecognizer {
    let (model, _) = patient_learned::shipped::live_recognizer().expect("the shipped recognizer loads");
    OnlineRecognizer::new(model).expect("the shipped header has a frame rate")
}

/// Per-push time (µs) over `n` frames: with a full window, and the feature-only baseline.
fn inference_us(frames: &[[ArmPose; ARM_COUNT]], n: usize) -> (Vec<f64>, Vec<f64>) {
    let mut r = online();
    let w = r.window_frames();
    let mut timed = Vec::with_capacity(n);
    for k in 0..n + w {
        let t0 = Instant::now();
        let out = r.push(k as u64, frames[k % frames.len()]).expect("inference");
        if k >= w {
            assert!(out.is_some());
            timed.push(t0.elapsed().as_secs_f64() * 1e6);
        }
    }
    // Baseline: a fresh window never fills when it is reset every w − 1 frames.
    let mut b = online();
    let mut base = Vec::with_capacity(n);
    for k in 0..n {
        if k % (w - 1) == 0 {
            b.reset();
        }
        let t0 = Instant::now();
        let out = b.push(k as u64, frames[k % frames.len()]).expect("push");
        base.push(t0.elapsed().as_secs_f64() * 1e6);
        assert!(out.is_none());
    }
    (timed, base)
}

/// The 1 kHz loop for `seconds`, with the recognizer thread beside it or not; |period − 1 ms|, µs.
fn loop_jitter_us(seconds: f64, with_model: bool, background: bool, frames: &[[ArmPose; ARM_COUNT]]) -> Vec<f64> {
    let stop = Arc::new(AtomicBool::new(false));
    let recognizer = with_model.then(|| {
        let (stop, frames) = (stop.clone(), frames.to_vec());
        std::thread::spawn(move || {
            if background {
                make_current_thread_background().expect("SCHED_IDLE");
            }
            let mut r = online();
            let clock = MonotonicClock::new();
            let period = r.frame_period_ns();
            let (mut next, mut k) = (clock.now_ns(), 0usize);
            while !stop.load(Ordering::Relaxed) {
                next += period;
                r.push(clock.now_ns(), frames[k % frames.len()]).expect("inference");
                k += 1;
                sleep_until(clock.instant_at(next), 0);
            }
            r.counters.recognitions
        })
    });
    let cfg = PatientConfig::default();
    let mut patient = PatientLoop::new(&cfg, 1, [ArmPose::identity(); ARM_COUNT]);
    let clock = MonotonicClock::new();
    let period_ns = 1_000_000u64;
    let iterations = (seconds * 1e3) as usize;
    let mut wake_ns = Vec::with_capacity(iterations);
    patient.start(clock.now_ns());
    let mut next = clock.now_ns();
    for _ in 0..iterations {
        next += period_ns;
        let now = clock.now_ns();
        wake_ns.push(now);
        patient.tick(&mut patient_core::tick_inputs::TickInputs::at(now), || [ArmPose::identity(); ARM_COUNT]);
        if next < clock.now_ns() {
            next = clock.now_ns();
        }
        sleep_until(clock.instant_at(next), 0);
    }
    stop.store(true, Ordering::Relaxed);
    if let Some(h) = recognizer {
        let n = h.join().expect("the recognizer thread");
        assert!(n > 0, "the recognizer ran");
    }
    wake_ns.windows(2).map(|w| ((w[1] - w[0]) as f64 - period_ns as f64).abs() / 1e3).collect()
}

fn main() {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        std::env::set_var("RAYON_NUM_THREADS", "1");
    }
    let n = arg("--frames", 5000.0) as usize;
    let phase_s = arg("--phase-s", 10.0);
    let phases = (arg("--phases", 6.0) as usize).max(3);
    let frames = trial_frames();
    let (timed, base) = inference_us(&frames, n);
    // Phases cycle: no model, model as a normal thread, model under SCHED_IDLE (the node's).
    let mut by_condition: [Vec<f64>; 3] = Default::default();
    for phase in 0..phases {
        let c = phase % 3;
        by_condition[c].extend(loop_jitter_us(phase_s, c > 0, c == 2, &frames));
    }
    let [off, on_normal, on_idle] = by_condition;
    let report = serde_json::json!({
        "inference_batch1_one_thread_us": percentiles(timed),
        "baseline_push_while_filling_us": percentiles(base),
        "loop_1khz_period_error_us": {
            "without_model": percentiles(off),
            "with_model_normal_thread": percentiles(on_normal),
            "with_model_sched_idle": percentiles(on_idle),
            "phases": phases, "phase_s": phase_s,
        },
        "rayon_num_threads": std::env::var("RAYON_NUM_THREADS").ok(),
    });
    println!("{}", serde_json::to_string_pretty(&report).expect("json"));
}
