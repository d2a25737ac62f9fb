//! Bench: cost of one recovery-controller iteration and of the codec, on this machine.
//!
//! `cargo run --release -p patient-side --example bench_step [-- --steps N]`
//!
//! Drives the controller at 1 kHz virtual time with a 500 Hz packet stream that loses bursts
//! of 10 packets every 100 packets (so in-order steps, fills, short-term predictions and
//! reconciliations all occur), timing every `step` call. Baseline in the same run: the
//! network monitor's update alone (the least the controller must do per packet). Also times
//! one simulated-arm PD period (IK, PD, dynamics) against one forward-kinematics evaluation.
//!
//! A second scenario is Table II's reordering network: 25 % independent loss and an
//! exponential delay of 50 ms mean per packet, released in arrival order, so most packets
//! arrive after newer ones and are reconciled. It times `step` for each stateful predictor
//! with late commands fed back (`late_window_packets` = 64, rewind and replay) against the
//! same predictor with a window of 0, which feeds nothing late back (the baseline).
//! Prints JSON.

use std::time::Instant;

use patient_core::controller::ReceivedCommand;
use patient_core::monitor::{MonitorConfig, NetworkMonitor};
use patient_stack::config::PatientConfig;
use teleop_protocol::pose::BimanualDelta;
use teleop_protocol::wire::{Message, SurgeonCommand};

fn percentiles(mut v: Vec<f64>) -> serde_json::Value {
    v.sort_by(|a, b| a.total_cmp(b));
    let p = |q: f64| v[((v.len() as f64 - 1.0) * q).round() as usize];
    serde_json::json!({"p50": p(0.5), "p90": p(0.9), "p99": p(0.99), "max": p(1.0), "n": v.len()})
}

/// A 500 Hz stream through 25 % loss and a 50 ms-mean exponential delay (seeded LCG), as
/// the packets each 1 ms tick receives.
fn reordering_arrivals(steps: u64, delta: BimanualDelta) -> Vec<Vec<ReceivedCommand>> {
    let mut rng = 0x2545_f491_4f6c_dd1du64;
    let mut uniform = move || {
        rng = rng.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((rng >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    };
    let mut ticks = vec![Vec::new(); steps as usize];
    for seq in 0..steps / 2 {
        if uniform() < 0.25 {
            continue;
        }
        let sent_ms = seq * 2;
        let arrive_ms = sent_ms + (-50.0 * uniform().ln()).ceil() as u64;
        if let Some(tick) = ticks.get_mut(arrive_ms as usize) {
            tick.push(ReceivedCommand::engaged(1, seq, arrive_ms * 1_000_000, delta));
        }
    }
    ticks
}

/// Times every `step` of a controller with short-term predictor `kind` and the given late
/// window on the reordering arrivals.
fn reordering_step_us(kind: &str, window: u64, arrivals: &[Vec<ReceivedCommand>]) -> serde_json::Value {
    let mut cfg = PatientConfig::default();
    cfg.predictor.short_term = patient_stack::registry::lookup::<patient_stack::registry::ShortTermKind>(kind)
        .unwrap_or(&patient_stack::registry::KALMAN);
    cfg.predictor.late_window_packets = window;
    let mut c = patient_stack::build_controller(&cfg, 1);
    c.start(0);
    let mut us = Vec::with_capacity(arrivals.len());
    let mut pk = Vec::with_capacity(16);
    for (t, tick) in arrivals.iter().enumerate() {
        pk.clear();
        pk.extend_from_slice(tick);
        let t0 = Instant::now();
        let out = c.step(t as u64 * 1_000_000, &mut pk);
        us.push(t0.elapsed().as_nanos() as f64 / 1e3);
        std::hint::black_box(out);
    }
    let mut v = percentiles(us);
    v["reconciled"] = serde_json::json!(c.counters().reconciled);
    v["late_outside_predictor_window"] = serde_json::json!(c.counters().late_outside_predictor_window);
    v
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let steps: u64 = args
        .iter()
        .position(|a| a == "--steps")
        .and_then(|i| args.get(i + 1))
        .and_then(|s| s.parse().ok())
        .unwrap_or(200_000);
    let cfg = PatientConfig::default();
    let mut c = patient_stack::build_controller(&cfg, 1);
    c.start(0);
    let mut delta = BimanualDelta::zero();
    delta.arms[0].delta_position_m.x = 2e-5;
    delta.arms[1].delta_position_m.z = -1e-5;
    let mut step_us = Vec::with_capacity(steps as usize);
    let mut pk = Vec::with_capacity(4);
    for t in 0..steps {
        pk.clear();
        let seq = t / 2;
        if t % 2 == 0 && seq % 100 >= 10 {
            pk.push(ReceivedCommand::engaged(1, seq, t * 1_000_000, delta));
        }
        let t0 = Instant::now();
        let out = c.step(t * 1_000_000, &mut pk);
        step_us.push(t0.elapsed().as_nanos() as f64 / 1e3);
        std::hint::black_box(out);
    }
    let mut m = NetworkMonitor::new(MonitorConfig::default());
    let mut mon_us = Vec::with_capacity(steps as usize);
    for s in 0..steps {
        let t0 = Instant::now();
        m.record(s * 2_000_000 + (s % 7) * 10_000, s);
        mon_us.push(t0.elapsed().as_nanos() as f64 / 1e3);
        std::hint::black_box(m.stats());
    }
    let msg =
        Message::SurgeonCommand(SurgeonCommand { session_id: 1, stream_id: 1, seq: 42, sent_ns: 1, flags: 1, delta });
    let mut buf = Vec::with_capacity(128);
    let n = 1_000_000;
    let t0 = Instant::now();
    for _ in 0..n {
        buf.clear();
        msg.encode_into(&mut buf);
        std::hint::black_box(&buf);
    }
    let enc_ns = t0.elapsed().as_nanos() as f64 / n as f64;
    let t0 = Instant::now();
    for _ in 0..n {
        std::hint::black_box(Message::decode(std::hint::black_box(&buf)).ok());
    }
    let dec_ns = t0.elapsed().as_nanos() as f64 / n as f64;

    // One PD period of a simulated arm (IK + PD + dynamics) following a moving setpoint;
    // baseline: one forward-kinematics evaluation.
    let mut arm = patient_robot::arm::SimulatedArm::new(cfg.robot.clone());
    let mut sp = arm.measured();
    let mut arm_us = Vec::with_capacity(steps as usize);
    for t in 0..steps {
        sp.position_m.x += 2e-5 * ((t as f64) * 1e-3).cos();
        sp.position_m.z += 1e-5 * ((t as f64) * 7e-4).sin();
        let t0 = Instant::now();
        arm.step(&sp, 1e-3);
        arm_us.push(t0.elapsed().as_nanos() as f64 / 1e3);
    }
    let q = *arm.joints();
    let t0 = Instant::now();
    for _ in 0..n {
        std::hint::black_box(patient_robot::psm::forward(std::hint::black_box(&q[..6])));
    }
    let fk_ns = t0.elapsed().as_nanos() as f64 / n as f64;
    let arrivals = reordering_arrivals(steps, delta);
    let mut reordering = serde_json::Map::new();
    for kind in ["constant_velocity", "kalman", "ukf"] {
        let fed = reordering_step_us(kind, patient_core::in_sequence::DEFAULT_LATE_WINDOW_PACKETS, &arrivals);
        let baseline = reordering_step_us(kind, 0, &arrivals);
        reordering.insert(kind.into(), serde_json::json!({"late_fed_back": fed, "baseline_not_fed_back": baseline}));
    }
    let out = serde_json::json!({
        "controller_step_us": percentiles(step_us),
        "reordering_network_step_us": reordering,
        "baseline_monitor_record_us": percentiles(mon_us),
        "codec_command_encode_ns": enc_ns,
        "codec_command_decode_ns": dec_ns,
        "arm_step_us": percentiles(arm_us),
        "baseline_forward_kinematics_ns": fk_ns,
        "counters": c.counters(),
    });
    println!("{}", serde_json::to_string_pretty(&out).unwrap_or_default());
}
