//! Bench: cost of one recovery-controller iteration and of the codec, on this machine.
//!
//! `cargo run --release -p patient-side --example bench_step [-- --steps N]`
//!
//! Drives the controller at 1 kHz virtual time with a 500 Hz packet stream that loses bursts
//! of 10 packets every 100 packets (so in-order steps, fills, short-term predictions and
//! reconciliations all occur), timing every `step` call. Baseline in the same run: the
//! network monitor's update alone (the least the controller must do per packet). Also times
//! one simulated-arm PD period (IK, PD, dynamics) against one forward-kinematics evaluation.
//! Prints JSON.

use std::time::Instant;

use patient_core::controller::ReceivedCommand;
use patient_core::monitor::{MonitorConfig, NetworkMonitor};
use patient_stack::config::PatientConfig;
use teleop_protocol::pose::BimanualDelta;
use teleop_protocol::wire::{flags, Message, SurgeonCommand};

fn percentiles(mut v: Vec<f64>) -> serde_json::Value {
    v.sort_by(|a, b| a.total_cmp(b));
    let p = |q: f64| v[((v.len() as f64 - 1.0) * q).round() as usize];
    serde_json::json!({"p50": p(0.5), "p90": p(0.9), "p99": p(0.99), "max": p(1.0), "n": v.len()})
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
            pk.push(ReceivedCommand {
                recv_ns: t * 1_000_000,
                command: SurgeonCommand { session_id: 1, seq, sent_ns: 0, flags: flags::PEDAL_ENGAGED, delta },
            });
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
    let msg = Message::SurgeonCommand(SurgeonCommand { session_id: 1, seq: 42, sent_ns: 1, flags: 1, delta });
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
    let out = serde_json::json!({
        "controller_step_us": percentiles(step_us),
        "baseline_monitor_record_us": percentiles(mon_us),
        "codec_command_encode_ns": enc_ns,
        "codec_command_decode_ns": dec_ns,
        "arm_step_us": percentiles(arm_us),
        "baseline_forward_kinematics_ns": fk_ns,
        "counters": c.counters(),
    });
    println!("{}", serde_json::to_string_pretty(&out).unwrap_or_default());
}
