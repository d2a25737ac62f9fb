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
//!
//! A third scenario is the whole tick (`PatientLoop::tick` through `patient_stack::runtime`:
//! the controller, the references and envelope, the planner's task tracker, the safe-state
//! judge, the horizon slot) over a session with an outage: the left tool reaches for source
//! pole 2 with a Touch recognized, the link goes for good, Long-Term Recovery plans the
//! transfer with the shipped library and its chosen models, E-Stop, a reset, the link back.
//! Each iteration (inputs, tick, plan hand-off) is timed: `tick_compute_us`. The plan is made
//! on a worker thread, as the live node does; the baseline in the same run makes it inside the
//! iteration, as the loop did before (`tick_compute_us_plan_in_tick`).
//!
//! Prints JSON (`--json`: on one line).

use std::ops::ControlFlow;
use std::sync::mpsc;
use std::time::Instant;

use patient_core::context::{ArmActivity, MotionContext};
use patient_core::controller::ReceivedCommand;
use patient_core::monitor::{MonitorConfig, NetworkMonitor};
use patient_core::tick_inputs::{PlanDelivery, PlanRequest, RequestKind, SurgeonRequest, TickInputs};
use patient_primitives::task_state::{grasp_point, Pole};
use patient_robot::arm::SimulatedArm;
use patient_stack::config::PatientConfig;
use patient_stack::runtime::{self, LoopIo, VirtualClock};
use patient_stack::tick::{PatientLoop, TickOutput};
use teleop_protocol::pose::{ArmPose, BimanualDelta};
use teleop_protocol::task::MotionPrimitive;
use teleop_protocol::wire::{Message, Mode, SurgeonCommand, ARM_COUNT};

const MS: u64 = 1_000_000;
/// The whole-tick scenario: the link goes at 1.5 s and comes back 0.5 s after the reset.
const OUTAGE_AT_NS: u64 = 1500 * MS;

/// Where the plan is made in the whole-tick scenario.
#[derive(Clone, Copy, PartialEq)]
enum Planning {
    /// On a worker thread; the plan comes back as a later tick's input (the live node).
    Worker,
    /// Inside the iteration that asks for it (the loop before planning moved off it).
    InTick,
}

/// The whole-tick scenario as the runtime's adapter (module docs).
struct WholeTick {
    clock: VirtualClock,
    planning: Planning,
    /// The left tool's task-frame position as commanded, and where it reaches for.
    left_m: nalgebra::Vector3<f64>,
    target_m: nalgebra::Vector3<f64>,
    seq: u64,
    resume_at_ns: Option<u64>,
    reset_pending: bool,
    plans: mpsc::Receiver<PlanDelivery>,
    plans_tx: mpsc::Sender<PlanDelivery>,
    workers: Vec<std::thread::JoinHandle<()>>,
    started: Option<Instant>,
    tick_us: Vec<f64>,
    long_term_tick_us: Vec<f64>,
    in_long_term: bool,
    /// A plan is being made on a worker.
    outstanding: bool,
    home: [ArmPose; ARM_COUNT],
}

impl LoopIo for WholeTick {
    /// Virtual time, except while a plan is being made on the worker: then the ticks are
    /// 1 ms apart in wall time too, as in the live loop, so the plan comes after as many
    /// ticks as it would live.
    fn next_tick(&mut self) -> Option<u64> {
        let t = self.clock.next_tick()?;
        if let (true, Some(last)) = (self.outstanding, self.started) {
            while last.elapsed() < std::time::Duration::from_millis(1) {
                std::hint::spin_loop();
            }
        }
        self.started = Some(Instant::now());
        Some(t)
    }

    fn gather(&mut self, inputs: &mut TickInputs) {
        let t = inputs.now_ns;
        let linked = t < OUTAGE_AT_NS || self.resume_at_ns.is_some_and(|r| t >= r);
        if linked && t.is_multiple_of(2 * MS) {
            let mut delta = BimanualDelta::zero();
            let step = (self.target_m - self.left_m) * 0.008;
            self.left_m += step;
            delta.arms[1].delta_position_m = step;
            delta.arms[1].delta_gripper_rad = if t < 300 * MS { 0.003 } else { 0.0 };
            inputs.packets.push(ReceivedCommand::engaged(1, self.seq, t, delta));
            self.seq += 1;
        }
        // The recognizer runs on the measured poses through the outage, as in the live node.
        if t.is_multiple_of(33 * MS) {
            let act = |mp| ArmActivity { mp, confidence: 0.9 };
            let arms = [act(MotionPrimitive::Idle), act(MotionPrimitive::TouchGrasperPeg)];
            inputs.motion_context = Some(MotionContext { time_ns: t, arms });
        }
        if std::mem::take(&mut self.reset_pending) {
            inputs.requests.push(SurgeonRequest { request_id: 1, kind: RequestKind::Reset });
        }
        inputs.plan = self.plans.try_recv().ok();
        if inputs.plan.is_some() {
            self.outstanding = false;
        }
    }

    fn measured(&mut self) -> [ArmPose; ARM_COUNT] {
        self.home
    }

    fn emit(&mut self, inputs: &TickInputs, out: &TickOutput, _: &PatientLoop) -> ControlFlow<()> {
        let us = self.started.map_or(0.0, |s| s.elapsed().as_secs_f64() * 1e6);
        self.tick_us.push(us);
        if out.step.transitions.iter().any(|t| t.to == Mode::LongTermRecovery) {
            self.in_long_term = true;
        }
        if self.in_long_term {
            self.long_term_tick_us.push(us);
        }
        if out.step.transitions.iter().any(|t| t.to == Mode::EStop) {
            self.in_long_term = false;
            self.reset_pending = true;
            self.resume_at_ns = Some(inputs.now_ns + 500 * MS);
        }
        ControlFlow::Continue(())
    }

    fn submit_plan(&mut self, request: PlanRequest) {
        match self.planning {
            Planning::InTick => {
                if self.plans_tx.send(request.make()).is_err() {
                    eprintln!("bench: the plan channel closed");
                }
            }
            Planning::Worker => {
                self.outstanding = true;
                let tx = self.plans_tx.clone();
                self.workers.push(std::thread::spawn(move || {
                    if tx.send(request.make()).is_err() {
                        eprintln!("bench: the plan channel closed");
                    }
                }));
            }
        }
    }
}

/// Runs the whole-tick scenario; `(every iteration, those in Long-Term Recovery, counters)`.
fn whole_tick(planning: Planning) -> (Vec<f64>, Vec<f64>, serde_json::Value) {
    let cfg = PatientConfig::default();
    let home = [SimulatedArm::new(cfg.robot.clone()).measured(); ARM_COUNT];
    let mut patient = PatientLoop::new(&cfg, 1, home);
    let left_m = patient.task_frame().to_task(&home)[1].position_m;
    let (plans_tx, plans) = mpsc::channel();
    let mut io = WholeTick {
        clock: VirtualClock::until(MS, 40_000 * MS),
        planning,
        left_m,
        target_m: grasp_point(&cfg.task.board, Pole::Source(2)),
        seq: 0,
        resume_at_ns: None,
        reset_pending: false,
        plans,
        plans_tx,
        workers: Vec::new(),
        started: None,
        tick_us: Vec::new(),
        long_term_tick_us: Vec::new(),
        in_long_term: false,
        outstanding: false,
        home,
    };
    patient.start(0);
    runtime::run(&mut patient, &mut io);
    for w in io.workers.drain(..) {
        if w.join().is_err() {
            eprintln!("bench: a plan worker panicked");
        }
    }
    let c = patient.controller().counters();
    let plan = patient.controller().long_term_report();
    let counters = serde_json::json!({
        "plans_deferred": c.plans_deferred, "plans_adopted": c.plans_adopted, "resets_honoured": c.resets_honoured,
        "plan_steps": plan.as_ref().map(|p| p.steps.iter().map(|s| format!("{} ({})", s.mp, s.model)).collect::<Vec<_>>()),
        "fallback_reason": plan.as_ref().and_then(|p| p.fallback_reason.clone()),
        "plan_wait_ms": plan.as_ref().and_then(|p| p.adopted_ns.map(|a| a.saturating_sub(p.started_ns) as f64 / 1e6)),
    });
    (io.tick_us, io.long_term_tick_us, counters)
}

/// p50, p90, p99, max and n of `v` (teleop_stats::quantile), null for none.
fn percentiles(v: Vec<f64>) -> serde_json::Value {
    if v.is_empty() {
        return serde_json::Value::Null;
    }
    serde_json::json!(teleop_stats::quantile::Summary::of(v))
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
    let (tick_us, long_term_us, worker_counters) = whole_tick(Planning::Worker);
    let (in_tick_us, in_tick_long_term_us, in_tick_counters) = whole_tick(Planning::InTick);
    let out = serde_json::json!({
        "tick_compute_us": percentiles(tick_us),
        "tick_compute_us_long_term": percentiles(long_term_us),
        "tick_compute_counters": worker_counters,
        "baseline_tick_compute_us_plan_in_tick": percentiles(in_tick_us),
        "baseline_tick_compute_us_plan_in_tick_long_term": percentiles(in_tick_long_term_us),
        "baseline_plan_in_tick_counters": in_tick_counters,
        "controller_step_us": percentiles(step_us),
        "reordering_network_step_us": reordering,
        "baseline_monitor_record_us": percentiles(mon_us),
        "codec_command_encode_ns": enc_ns,
        "codec_command_decode_ns": dec_ns,
        "arm_step_us": percentiles(arm_us),
        "baseline_forward_kinematics_ns": fk_ns,
        "counters": c.counters(),
    });
    let text = if args.iter().any(|a| a == "--json") {
        serde_json::to_string(&out)
    } else {
        serde_json::to_string_pretty(&out)
    };
    println!("{}", text.unwrap_or_default());
}
