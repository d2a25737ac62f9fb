//! One trial in closed loop, in virtual time: delivered packets → the real
//! [`RecoveryController`] at the control rate → the Cartesian envelope → a simulated PSM per
//! arm at the PD rate. Exactly the parts the live node runs, with the clock replaced by a
//! counter, so a session is deterministic and runs as fast as the CPU allows.
//!
//! The harness plays the surgeon: it does not move during E-Stop and presses reset at the
//! next iteration (a long burst can exceed `T_max`); samples in Long-Term Recovery and
//! E-Stop are marked and left out of the path metrics, as in the live metrics. Long-Term
//! Recovery is the stop in place here, whatever `[long_term]` names: these sessions score
//! short-term recovery; `crate::interruptions` scores the long-term planners.
//!
//! Beside the sampled poses of the whole session, every Short-Term Recovery episode that a
//! timer trigger starts is kept at every control iteration until the mode changes, and scored
//! as the paper scores Table II's RMSE (§IV-E2: "once a timer is triggered, … the resulting
//! (predicted) trajectory's deviation from the ground-truth (intended) trajectory"): the
//! executed against the intended path of the episode, both relative to their pose at the
//! trigger, after DTW ([`crate::path::segment_errors`]).

use std::ops::ControlFlow;
use std::time::Instant;

use nalgebra::UnitQuaternion;
use teleop_protocol::pose::ArmPose;
use teleop_protocol::task::MotionPrimitive;
use teleop_protocol::wire::{flags, Mode, SurgeonCommand, TransitionReason, ARM_COUNT};

use crate::detection::{ClosedLoopScorer, CycleCounts, DetectionCounts, IterationView};
use crate::horizon_feed::{AfterTick, HorizonSource, MpFeedCounters, VirtualWorkers};
use crate::path::{segment_errors, ErrorSums, DTW_BAND_S};
use crate::stream::{Delivery, TrialStream};
use patient_core::controller::{ControllerCounters, ModeTransition, ReceivedCommand};
use patient_core::horizon::HorizonCounters;
use patient_core::predictor::DecelerateToStop;
use patient_core::tick_inputs::{PlanRequest, RequestKind, SurgeonRequest, TickInputs};
use patient_robot::arm::SimulatedArm;
use patient_stack::config::PatientConfig;
use patient_stack::runtime::{self, LoopIo, VirtualClock};
use patient_stack::tick::{PatientLoop, TickOutput};

/// Session id the harness stamps on its packets.
const SESSION_ID: u32 = 1;

/// One recorded sample of the executed and intended tool poses.
#[derive(Clone, Copy, Debug)]
pub struct Sample {
    pub t_ns: u64,
    pub mode: Mode,
    /// Measured tool pose (forward kinematics of the simulated joints), arm base frame.
    pub executed: [ArmPose; ARM_COUNT],
    /// The surgeon's intended pose at this time, mapped into the arm base frame.
    pub intended: [ArmPose; ARM_COUNT],
    pub mp: [Option<MotionPrimitive>; ARM_COUNT],
}

/// One control iteration of the timer trace (Fig. 8).
#[derive(Clone, Copy, Debug)]
pub struct TimerTracePoint {
    pub t_ns: u64,
    pub t_switch_ms: f64,
    pub t_expected_ms: f64,
    pub since_last_packet_ms: f64,
    pub triggered: bool,
}

#[derive(Clone, Debug)]
pub struct SessionOptions {
    /// Pose sampling period for the metrics, milliseconds.
    pub sample_period_ms: u64,
    /// Record the timer trace for iterations in `[from, to)` seconds.
    pub timer_trace_s: Option<(f64, f64)>,
    /// Virtual time simulated after the last packet's arrival, milliseconds.
    pub tail_ms: u64,
    /// The trial's poses are in the task frame (its data set's manifest says so): the arms
    /// start at the registered first pose (`[task_frame]`) instead of the trial's start being
    /// put on the home pose.
    pub poses_in_task_frame: bool,
    /// The learned predictor behind `predictor.short_term = "transformer"` (and
    /// `"transformer_no_mp"`): its horizons are computed from the executed path and offered
    /// after its latency (`crate::horizon_feed`).
    pub horizon_source: Option<HorizonSource>,
}

impl Default for SessionOptions {
    fn default() -> Self {
        Self {
            sample_period_ms: 10,
            timer_trace_s: None,
            tail_ms: 200,
            poses_in_task_frame: false,
            horizon_source: None,
        }
    }
}

#[derive(Clone, Debug)]
pub struct SessionResult {
    pub samples: Vec<Sample>,
    pub detection: DetectionCounts,
    /// The paper's per-cycle FN and TN ([`crate::detection`]).
    pub cycles: CycleCounts,
    /// Deviation of the Short-Term Recovery episodes that timer triggers started (module docs).
    pub trigger_deviation: ErrorSums,
    pub counters: ControllerCounters,
    pub time_in_mode_ns: [u64; 4],
    pub estops: u32,
    pub simulated_s: f64,
    pub wall_s: f64,
    pub timer_trace: Vec<TimerTracePoint>,
    /// Every mode change, in order.
    pub transitions: Vec<ModeTransition>,
    /// What a horizon-driven predictor did with its horizons (`None` for the others).
    pub horizon: Option<HorizonCounters>,
    /// How often the MP labels it was fed were wrong (`None` without a learned predictor).
    pub mp_feed: Option<MpFeedCounters>,
}

/// Maps intended poses from the data set's frame into the arm's: `trial` (data set) and `arm`
/// (base frame) are one pose seen from each side, and a displacement from `trial` is turned by
/// `rotation` (the registration's `R`) and applied to `arm`. For a data set in the task frame
/// the first anchor is the registration itself (`arm = to_base(trial)`); otherwise, and after
/// every reset (the surgeon re-clutches), both paths start together at the arm's pose.
#[derive(Clone, Copy)]
struct Anchor {
    trial: ArmPose,
    arm: ArmPose,
    rotation: UnitQuaternion<f64>,
}

impl Anchor {
    fn map(&self, p: &ArmPose) -> ArmPose {
        let r = self.rotation;
        let (dp, dq) = if r == UnitQuaternion::identity() {
            (p.position_m - self.trial.position_m, p.orientation * self.trial.orientation.inverse())
        } else {
            (
                r * (p.position_m - self.trial.position_m),
                r * p.orientation * self.trial.orientation.inverse() * r.inverse(),
            )
        };
        ArmPose {
            position_m: self.arm.position_m + dp,
            orientation: dq * self.arm.orientation,
            gripper_rad: self.arm.gripper_rad + (p.gripper_rad - self.trial.gripper_rad),
        }
    }
}

impl Anchor {
    /// The inverse of [`Anchor::map`]: a base-frame pose in the data set's frame.
    fn unmap(&self, p: &ArmPose) -> ArmPose {
        let r_inv = self.rotation.inverse();
        let (dp, dq) = if self.rotation == UnitQuaternion::identity() {
            (p.position_m - self.arm.position_m, p.orientation * self.arm.orientation.inverse())
        } else {
            (
                r_inv * (p.position_m - self.arm.position_m),
                r_inv * p.orientation * self.arm.orientation.inverse() * self.rotation,
            )
        };
        ArmPose {
            position_m: self.trial.position_m + dp,
            orientation: dq * self.trial.orientation,
            gripper_rad: self.trial.gripper_rad + (p.gripper_rad - self.arm.gripper_rad),
        }
    }
}

/// Places the arms for a session and returns the anchors that map the trial onto them: at
/// the registered first pose when the poses are in the task frame and the arm reaches it
/// (within [`PLACE_TOLERANCE_M`]), else at home with the trial's start on the home pose.
fn place_arms(
    arms: &mut [SimulatedArm; ARM_COUNT],
    first: &[ArmPose; ARM_COUNT],
    cfg: &PatientConfig,
    in_task_frame: bool,
) -> [Anchor; ARM_COUNT] {
    let frame = cfg.task_frame.task_frame();
    std::array::from_fn(|a| {
        let rotation = frame.arms[a].base_from_task.rotation;
        if in_task_frame {
            let registered = frame.arms[a].to_base(&first[a]);
            let mut placed = arms[a].clone();
            let residual_m = placed.place_at(&registered);
            if residual_m <= PLACE_TOLERANCE_M {
                arms[a] = placed;
                return Anchor { trial: first[a], arm: registered, rotation };
            }
            tracing::warn!(
                arm = a,
                residual_mm = residual_m * 1e3,
                "the trial's first pose, registered by [task_frame], is out of the arm's reach: starting it at home"
            );
        }
        Anchor { trial: first[a], arm: arms[a].measured(), rotation }
    })
}

/// Largest IK residual at which an arm counts as placed at a registered pose, metres.
pub const PLACE_TOLERANCE_M: f64 = 1e-4;

/// Runs one session of the patient loop `cfg` describes.
pub fn run_session(
    stream: &TrialStream,
    delivery: &Delivery,
    cfg: &PatientConfig,
    opts: &SessionOptions,
) -> SessionResult {
    let wall = Instant::now();
    let period_ns = cfg.control_period_us * 1000;
    let pd_substeps = (cfg.control_period_us / cfg.robot.pd_period_us.max(1)).max(1);
    let mut arms: [SimulatedArm; ARM_COUNT] = std::array::from_fn(|_| SimulatedArm::new(cfg.robot.clone()));
    let first = stream.poses.first().copied().unwrap_or([ArmPose::identity(); ARM_COUNT]);
    let anchors = place_arms(&mut arms, &first, cfg, opts.poses_in_task_frame);
    // Long-Term Recovery here is the stop in place whatever `[long_term]` says: these sessions
    // score short-term recovery (its samples are left out), and `eval interruptions` scores
    // the long-term planners.
    let stop = Box::new(DecelerateToStop::new(cfg.predictor.long_term_stop_ms));
    let mut patient = PatientLoop::with_planner(cfg, SESSION_ID, std::array::from_fn(|a| arms[a].measured()), stop);
    let end_ns = delivery.arrivals.last().map_or(0, |a| a.0).max(stream.send_ns(stream.len().saturating_sub(1)))
        + opts.tail_ms * 1_000_000;
    let clock = VirtualClock::until(period_ns, end_ns);
    let mut io = Harness {
        stream,
        delivery,
        clock,
        arms,
        pd_substeps,
        pd_dt_s: period_ns as f64 / 1e9 / pd_substeps as f64,
        first,
        anchors,
        next_arrival: 0,
        resets_sent: 0,
        reset_pending: false,
        sample_every: (opts.sample_period_ms * 1_000_000 / period_ns).max(1),
        trace_ns: opts.timer_trace_s.map(|(a, b)| ((a * 1e9) as u64, (b * 1e9) as u64)),
        samples: Vec::with_capacity(
            (clock.iterations() / (opts.sample_period_ms * 1_000_000 / period_ns).max(1) + 1) as usize,
        ),
        scorer: ClosedLoopScorer::default(),
        trace: Vec::new(),
        episode: TriggerEpisode::new(period_ns),
        estops: 0,
        transitions: Vec::new(),
        workers: VirtualWorkers::new(opts.horizon_source.as_ref(), stream.period_ns, virtual_plan_latency_ns(cfg)),
    };
    patient.start(0);
    runtime::run(&mut patient, &mut io);
    io.episode.close();
    let controller = patient.controller();
    SessionResult {
        samples: io.samples,
        detection: io.scorer.counts,
        cycles: io.scorer.cycles,
        trigger_deviation: io.episode.errors,
        counters: controller.counters().clone(),
        time_in_mode_ns: controller.time_in_mode_ns(end_ns),
        estops: io.estops,
        simulated_s: clock.iterations() as f64 * period_ns as f64 / 1e9,
        wall_s: wall.elapsed().as_secs_f64(),
        timer_trace: io.trace,
        transitions: io.transitions,
        horizon: controller.horizon_counters(),
        mp_feed: io.workers.mp_counters(),
    }
}

/// The harness as the runtime's adapter: virtual time, the virtual network's deliveries and
/// a surgeon who resets at the next iteration after an E-Stop, simulated PSMs, and the
/// metrics' observations after every tick.
struct Harness<'a> {
    stream: &'a TrialStream,
    delivery: &'a Delivery,
    clock: VirtualClock,
    arms: [SimulatedArm; ARM_COUNT],
    pd_substeps: u64,
    pd_dt_s: f64,
    first: [ArmPose; ARM_COUNT],
    anchors: [Anchor; ARM_COUNT],
    next_arrival: usize,
    /// Resets the harness's surgeon pressed (their request ids).
    resets_sent: u32,
    reset_pending: bool,
    sample_every: u64,
    trace_ns: Option<(u64, u64)>,
    samples: Vec<Sample>,
    scorer: ClosedLoopScorer,
    trace: Vec<TimerTracePoint>,
    episode: TriggerEpisode,
    estops: u32,
    transitions: Vec<ModeTransition>,
    workers: VirtualWorkers,
}

/// `[long_term.primitives] virtual_plan_latency_ms`: how long a plan made off the control
/// thread takes in virtual time.
pub fn virtual_plan_latency_ns(cfg: &PatientConfig) -> u64 {
    (cfg.long_term.primitives.virtual_plan_latency_ms * 1e6).round() as u64
}

impl LoopIo for Harness<'_> {
    fn next_tick(&mut self) -> Option<u64> {
        self.clock.next_tick()
    }

    /// The packets delivered by now, the surgeon's reset after an E-Stop, the horizons ready.
    fn gather(&mut self, inputs: &mut TickInputs) {
        let now_ns = inputs.now_ns;
        while let Some(&(recv_ns, seq)) = self.delivery.arrivals.get(self.next_arrival) {
            if recv_ns > now_ns {
                break;
            }
            self.next_arrival += 1;
            let Some(delta) = self.stream.commands.get(seq as usize) else { continue };
            inputs.packets.push(ReceivedCommand {
                recv_ns,
                command: SurgeonCommand {
                    session_id: SESSION_ID,
                    stream_id: 0,
                    seq,
                    sent_ns: self.stream.send_ns(seq as usize),
                    flags: flags::PEDAL_ENGAGED,
                    delta: *delta,
                },
            });
        }
        if std::mem::take(&mut self.reset_pending) {
            self.resets_sent += 1;
            inputs.requests.push(SurgeonRequest { request_id: self.resets_sent, kind: RequestKind::Reset });
        }
        self.workers.gather(inputs);
    }

    fn submit_plan(&mut self, request: PlanRequest) {
        self.workers.submit_plan(request);
    }

    fn measured(&mut self) -> [ArmPose; ARM_COUNT] {
        std::array::from_fn(|a| self.arms[a].measured())
    }

    fn emit(&mut self, inputs: &TickInputs, tick: &TickOutput, patient: &PatientLoop) -> ControlFlow<()> {
        let now_ns = inputs.now_ns;
        let out = &tick.step;
        let controller = patient.controller();
        let (anchors, references, arms) = (&self.anchors, patient.references(), &self.arms);
        let executed = || std::array::from_fn(|a| anchors[a].unmap(references[a].target()));
        let measured = || std::array::from_fn(|a| anchors[a].unmap(&arms[a].measured()));
        let at = AfterTick {
            now_ns,
            head_seq: out.head_seq.unwrap_or(0),
            s_last: controller.monitor_stats().s_last,
            mode: out.mode,
            resets_honoured: controller.counters().resets_honoured,
            stream: self.stream,
        };
        self.workers.after_tick(&at, executed, measured);
        if let (Some(base), true) =
            (out.anchor_base_seq, self.clock.index() > 0 && controller.counters().resets_honoured > 0)
        {
            let trial = self.stream.poses.get(base as usize).copied().unwrap_or(self.first);
            self.anchors =
                std::array::from_fn(|a| Anchor { trial: trial[a], arm: self.arms[a].measured(), ..self.anchors[a] });
        }
        let triggered = out
            .transitions
            .iter()
            .any(|t| t.to == Mode::ShortTermRecovery && t.reason == TransitionReason::SwitchTimerExpired);
        self.transitions.extend_from_slice(&out.transitions);
        if out.transitions.iter().any(|t| t.to == Mode::EStop) {
            self.estops += 1;
            self.reset_pending = true;
        }
        // The PD loop tracks the tick's setpoint until the next tick, as the live robot thread does.
        for a in 0..ARM_COUNT {
            for _ in 0..self.pd_substeps {
                self.arms[a].step(&tick.setpoints[a], self.pd_dt_s);
            }
        }
        self.observe(now_ns, out.mode, triggered, patient);
        ControlFlow::Continue(())
    }
}

impl Harness<'_> {
    /// The surgeon's intended pose at `now_ns` (mapped onto the arms), with its command index.
    fn intended_at(&self, now_ns: u64) -> (usize, [ArmPose; ARM_COUNT]) {
        let i = self.stream.seq_sent_by(now_ns).min(self.stream.len().saturating_sub(1));
        let intended_trial = self.stream.poses.get(i).copied().unwrap_or(self.first);
        (i, std::array::from_fn(|a| self.anchors[a].map(&intended_trial[a])))
    }

    /// After the robot moved: detection scoring, the trigger episode, the timer trace, the
    /// sampled poses.
    fn observe(&mut self, now_ns: u64, mode: Mode, triggered: bool, patient: &PatientLoop) {
        let controller = patient.controller();
        let stats = controller.monitor_stats();
        let delivery = self.delivery;
        self.scorer.observe(
            &IterationView {
                now_ns,
                s_last: stats.s_last,
                t_last_ns: stats.t_last_ns,
                t_expected_ns: controller.t_expected_ns(),
                triggered,
                in_teleoperation: mode == Mode::Teleoperation,
            },
            |s| delivery.is_dropped(s),
        );
        if triggered || mode != Mode::ShortTermRecovery {
            self.episode.close();
        }
        if (triggered || self.episode.is_open()) && mode == Mode::ShortTermRecovery {
            let intended = self.intended_at(now_ns).1;
            self.episode.push(std::array::from_fn(|a| self.arms[a].measured()), intended);
        }
        if let Some((from, to)) = self.trace_ns {
            if (from..to).contains(&now_ns) {
                self.trace.push(TimerTracePoint {
                    t_ns: now_ns,
                    t_switch_ms: controller.t_switch_ns() / 1e6,
                    t_expected_ms: controller.t_expected_ns() / 1e6,
                    since_last_packet_ms: stats.t_last_ns.map_or(0.0, |t| now_ns.saturating_sub(t) as f64 / 1e6),
                    triggered,
                });
            }
        }
        // Samples stop with the stream: after the last packet the arm no longer follows anyone.
        let last_send_ns = self.stream.send_ns(self.stream.len().saturating_sub(1));
        if self.clock.index().is_multiple_of(self.sample_every) && now_ns <= last_send_ns {
            let (i, intended) = self.intended_at(now_ns);
            self.samples.push(Sample {
                t_ns: now_ns,
                mode,
                executed: std::array::from_fn(|a| self.arms[a].measured()),
                intended,
                mp: self.stream.mp.get(i).copied().unwrap_or([None; ARM_COUNT]),
            });
        }
    }
}

/// The Short-Term Recovery episode a trigger started, at every control iteration, and the
/// errors of the episodes closed so far (module docs).
struct TriggerEpisode {
    executed: Vec<[ArmPose; ARM_COUNT]>,
    intended: Vec<[ArmPose; ARM_COUNT]>,
    band: usize,
    errors: ErrorSums,
}

impl TriggerEpisode {
    fn new(period_ns: u64) -> Self {
        let band = ((DTW_BAND_S * 1e9 / period_ns.max(1) as f64).round() as usize).max(1);
        Self { executed: Vec::new(), intended: Vec::new(), band, errors: ErrorSums::default() }
    }

    fn is_open(&self) -> bool {
        !self.executed.is_empty()
    }

    fn push(&mut self, executed: [ArmPose; ARM_COUNT], intended: [ArmPose; ARM_COUNT]) {
        self.executed.push(executed);
        self.intended.push(intended);
    }

    /// Scores the open episode, if it has two poses or more, and clears it.
    fn close(&mut self) {
        if self.executed.len() >= 2 {
            for a in 0..ARM_COUNT {
                let e: Vec<ArmPose> = self.executed.iter().map(|p| p[a]).collect();
                let i: Vec<ArmPose> = self.intended.iter().map(|p| p[a]).collect();
                self.errors.merge(&segment_errors(&e, &i, self.band));
            }
        }
        self.executed.clear();
        self.intended.clear();
    }
}
