//! The dual-mode recovery controller (§III-B, Fig. 3) as a sans-IO state machine.
//!
//! Each control iteration `k` calls [`RecoveryController::step`] with the time `t_k` and the
//! surgeon packets received since the last iteration; it returns the single consolidated
//! command to execute and any mode transitions. No clock, thread or socket is touched here:
//! the live node calls it at 1 kHz, the evaluation harness in virtual time.
//!
//! ## Modes and transitions
//!
//! ```text
//!               T_switch expired                 no packet for T_max
//! Teleoperation ───────────────> ShortTermRecovery ───────────────> LongTermRecovery
//!      ^   <─────────────────────        │                                │ safe state
//!      │        packet resumed           │                                v
//!      └──────────────────────────────── surgeon reset ──────────────── EStop (latched)
//! ```
//!
//! - In-order packets (`s = head + 1`) are executed; several in one iteration are accumulated
//!   into one command.
//! - A gap (`s > head + 1`, an *Out_of_Order* event) is filled first with `s − head − 1`
//!   predicted commands, then `s` is executed. The fill is instantaneous, so it is counted
//!   (`out_of_order_fills`) rather than reported as a mode change.
//! - In short-term recovery a predicted command is issued per sequence slot of the sender's,
//!   at its cadence as the monitor measures it (`stream_period_ns`). The paper issues one every
//!   `T_expected(k) = M̂(k)`; on a regular stream the two agree, but bunched arrivals (Wi-Fi,
//!   LTE/5G slots, a release of packets held in order) shrink `M̂` towards 0, and predictions
//!   every 0.1 ms then carry a whole packet's motion each, far ahead of the surgeon.
//! - After `T_max` without a packet the long-term planner drives the arm to the safe state;
//!   packets arriving in Long-Term Recovery are counted and ignored (autonomy finishes first),
//!   and the safe state leads to E-Stop, which only a surgeon reset leaves.
//! - The timers are armed only once a packet has arrived since start or since the last reset:
//!   a stream that has not started cannot be lost, and without commands the arm holds still.
//!
//! ## Sequence bookkeeping and the handover back to the surgeon
//!
//! `head` is the highest sequence number executed, real or predicted. Predicted commands are
//! remembered by sequence number. When the real packet of a predicted sequence number arrives
//! late (delay, reordering, or the burst ending), the difference `real − predicted` is added
//! to a pending correction that is blended in with time constant `handover_blend_ms`, so the
//! arm returns to the surgeon's intended path without a jump; the predictor takes the late
//! command in its slot too (`patient_core::in_sequence`), so it predicts from the real
//! commands in sequence order, not only from those that arrived as a new highest number. A packet whose sequence number
//! is at or below `head` and was not predicted is a duplicate or stale and is discarded.
//!
//! After a reset the stream is re-synchronised: the first packet newer than anything seen
//! before is executed without filling the gap (the surgeon's motion during E-Stop must not be
//! replayed) and the node re-anchors the reference at the measured pose.

use std::collections::VecDeque;

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};
use teleop_protocol::pose::{ArmPose, BimanualDelta};
use teleop_protocol::wire::{flags, Mode, SurgeonCommand, TransitionReason, ARM_COUNT};

use crate::context::{ContextSlot, MotionContext};
use crate::monitor::{MonitorConfig, MonitorStats, NetworkMonitor};
use crate::predictor::{
    LongTermPlanner, Observation, PlanBegin, PlanOutcome, PlannerStart, PredictorError, ShortTermPredictor,
};
use crate::tick_inputs::{PlanDelivery, PlanRequest};
use crate::timer::SwitchingTimer;

/// Floor on the interval between predictions in Short-Term Recovery (the sender's cadence), ns.
/// Packets bunched into one iteration give a median inter-arrival time near 0, which would
/// ask for a prediction at every loop pass; 100 µs allows ten per 1 kHz iteration, more than
/// a console streaming at up to 1 kHz needs (`max_predictions_per_step` caps one step too).
pub const MIN_PREDICTION_INTERVAL_NS: f64 = 100_000.0;

/// Replaced console streams remembered, so their late packets are recognised as stale.
const RETIRED_STREAMS: usize = 8;

/// Bounds on one incoming surgeon command; a packet beyond them is rejected as if lost.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CommandLimits {
    /// Largest accepted |Δp| per packet, metres (0.01 m at 500 Hz is 5 m/s).
    pub max_delta_position_m: f64,
    /// Largest accepted rotation per packet, radians.
    pub max_delta_rotation_rad: f64,
    /// Largest accepted |Δg| per packet, radians.
    pub max_delta_gripper_rad: f64,
}

impl Default for CommandLimits {
    fn default() -> Self {
        Self { max_delta_position_m: 0.01, max_delta_rotation_rad: 0.2, max_delta_gripper_rad: 0.5 }
    }
}

impl CommandLimits {
    fn accepts(&self, d: &BimanualDelta) -> bool {
        d.is_finite()
            && d.arms.iter().all(|a| {
                a.delta_position_m.norm() <= self.max_delta_position_m
                    && a.rotation_angle_rad() <= self.max_delta_rotation_rad
                    && a.delta_gripper_rad.abs() <= self.max_delta_gripper_rad
            })
    }
}

/// Controller settings (`[controller]` in the patient config).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControllerConfig {
    /// `T_max`: no packet for this long ends short-term recovery, milliseconds.
    pub t_max_ms: f64,
    /// Time constant of the correction blended in when real packets replace predictions, ms.
    pub handover_blend_ms: f64,
    /// Upper bound on predictions issued in one iteration (guards a tiny `T_expected`).
    pub max_predictions_per_step: u32,
    /// Predicted commands remembered for reconciliation.
    pub predicted_history: usize,
    /// Time constant of the tool-velocity estimate handed to the long-term planner, ms.
    pub velocity_time_constant_ms: f64,
    /// The fastest a real stream's sequence numbers advance, per second of arrival time: a
    /// packet further ahead of the newest one seen than this rate allows since that one
    /// arrived (plus `sequence_jump_slack`) is implausible, counted and ignored, so a single
    /// forged or corrupt number cannot make the real stream stale. Set above the console's
    /// command rate.
    pub max_sequence_rate_hz: f64,
    /// Sequence numbers a packet may be ahead beyond `max_sequence_rate_hz`, for delay spread
    /// and bunching (1024: 2 s at 500 Hz).
    pub sequence_jump_slack: u64,
    /// Whether a predicted command may open the jaw of a grasper that holds a peg (as the
    /// long-term planner's task state says: [`LongTermPlanner::holds_peg`]). By default it
    /// may not (the predicted `Δgripper > 0` becomes 0, counted as `predicted_jaw_held`): a
    /// filter extrapolating the end of a grasp's closing (its deceleration read as an opening
    /// acceleration) would open the jaw and drop the peg mid-air. Closing is still predicted;
    /// only real commands or the plan's Release open it. A planner without a task state
    /// holds no peg, so this changes nothing there.
    pub predictions_may_open_jaw: bool,
    /// Whether the controller starts latched in E-Stop (its first step enters it, reason
    /// `StartedLatched`) instead of following the first commands: for a node restarted after
    /// a crash mid-session (`patient-side run --start-in-estop`, the systemd unit), where the
    /// surgeon must see the arm and reset before it moves again. Off by default: a session
    /// started by hand begins in Teleoperation.
    pub start_in_estop: bool,
    pub limits: CommandLimits,
    pub monitor: MonitorConfig,
}

impl Default for ControllerConfig {
    fn default() -> Self {
        Self {
            t_max_ms: 2000.0,
            handover_blend_ms: 50.0,
            max_predictions_per_step: 16,
            predicted_history: 4096,
            velocity_time_constant_ms: 20.0,
            max_sequence_rate_hz: 2000.0,
            sequence_jump_slack: 1024,
            predictions_may_open_jaw: false,
            start_in_estop: false,
            limits: CommandLimits::default(),
            monitor: MonitorConfig::default(),
        }
    }
}

/// A surgeon packet as received, with its reception time.
#[derive(Clone, Debug, PartialEq)]
pub struct ReceivedCommand {
    pub recv_ns: u64,
    pub command: SurgeonCommand,
}

impl ReceivedCommand {
    /// A command with the clutch engaged (it drives the robot), sent and received at
    /// `recv_ns`: what scripted streams, the harness and tests feed the controller.
    pub fn engaged(session_id: u32, seq: u64, recv_ns: u64, delta: BimanualDelta) -> Self {
        Self {
            recv_ns,
            command: SurgeonCommand {
                session_id,
                stream_id: 0,
                seq,
                sent_ns: recv_ns,
                flags: flags::PEDAL_ENGAGED,
                delta,
            },
        }
    }
}

/// A mode change.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct ModeTransition {
    pub time_ns: u64,
    pub from: Mode,
    pub to: Mode,
    pub reason: TransitionReason,
    pub head_seq: Option<u64>,
}

/// Where this iteration's command came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum CommandOrigin {
    /// Nothing to execute.
    Hold,
    /// Only real surgeon commands (and blended corrections).
    Surgeon,
    /// At least one predicted command.
    Predicted,
    /// The long-term planner.
    Planner,
}

impl CommandOrigin {
    /// The name in recordings and reports (as serialised).
    pub fn name(self) -> &'static str {
        match self {
            Self::Hold => "hold",
            Self::Surgeon => "surgeon",
            Self::Predicted => "predicted",
            Self::Planner => "planner",
        }
    }
}

/// What one iteration has accumulated so far (the phases of [`RecoveryController::step`]).
struct Iteration {
    delta: BimanualDelta,
    origin: CommandOrigin,
    reanchor: bool,
    anchor_base_seq: Option<u64>,
    fault: Option<PredictorError>,
    new_stream: Option<u64>,
}

impl Default for Iteration {
    fn default() -> Self {
        Self {
            delta: BimanualDelta::zero(),
            origin: CommandOrigin::Hold,
            reanchor: false,
            anchor_base_seq: None,
            new_stream: None,
            fault: None,
        }
    }
}

/// The result of one control iteration.
#[derive(Clone, Debug, PartialEq)]
pub struct StepOutput {
    pub mode: Mode,
    /// The consolidated command to execute this iteration.
    pub delta: BimanualDelta,
    pub origin: CommandOrigin,
    pub transitions: Vec<ModeTransition>,
    /// The node must set its reference to the measured pose before applying `delta`
    /// (a reset was honoured).
    pub reanchor: bool,
    /// The reference now corresponds to the surgeon's intended pose after this sequence
    /// number (first packet after start or reset); recorded for the metrics.
    pub anchor_base_seq: Option<u64>,
    pub head_seq: Option<u64>,
    /// A predictor or planner failed this iteration (already handled by falling back).
    pub fault: Option<PredictorError>,
    /// A new console stream (this id) replaced the followed one this iteration.
    pub new_stream: Option<u64>,
}

/// Counters of everything the controller saw and did.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct ControllerCounters {
    pub received: u64,
    pub executed_in_order: u64,
    pub out_of_order_fills: u64,
    pub predicted: u64,
    pub reconciled: u64,
    /// Reconciled packets too late to revise the predictor's state (beyond
    /// `[predictor] late_window_packets`); the arm still took their correction.
    pub late_outside_predictor_window: u64,
    pub duplicate_or_stale: u64,
    /// New console streams taken over (a console restarted: the stream id changed).
    pub new_streams: u64,
    /// Packets of a stream that was replaced, dropped.
    pub stale_stream: u64,
    /// Switches to Short-Term Recovery whose awaited packet (`s_last + 1` at the switch) then
    /// arrived: the link was late, not lost.
    pub false_triggers: u64,
    /// Packets numbered further ahead than the stream can have advanced (see
    /// `ControllerConfig::max_sequence_rate_hz`), ignored.
    pub implausible_sequence_jump: u64,
    pub foreign_session: u64,
    pub rejected_out_of_limits: u64,
    pub ignored_in_long_term: u64,
    /// Predicted openings of a holding jaw set to 0 (`predictions_may_open_jaw = false`), per
    /// arm command.
    pub predicted_jaw_held: u64,
    pub ignored_in_estop: u64,
    pub resets_honoured: u64,
    pub resets_ignored: u64,
    /// Surgeon aborts that stopped Long-Term Recovery, and those that came in another mode.
    pub aborts_honoured: u64,
    pub aborts_ignored: u64,
    pub predictor_faults: u64,
    /// Long-term plans asked of a worker (off the control thread) at `T_max`, and those
    /// adopted when they came.
    pub plans_deferred: u64,
    pub plans_adopted: u64,
    /// Plans that came for a request no longer awaited (the surgeon aborted, or reset), or
    /// for another request, dropped.
    pub plans_stale: u64,
    /// Deliveries that held no plan (a recording replayed without making it), ignored.
    pub plans_missing: u64,
}

/// The recovery controller.
pub struct RecoveryController {
    cfg: ControllerConfig,
    session_id: u32,
    monitor: NetworkMonitor,
    timer: Box<dyn SwitchingTimer>,
    short_term: Box<dyn ShortTermPredictor>,
    long_term: Box<dyn LongTermPlanner>,
    mode: Mode,
    mode_since_ns: u64,
    time_in_mode_ns: [u64; 4],
    head: Option<u64>,
    /// Highest sequence number seen while not executing (E-Stop, long-term).
    seen_watermark: Option<u64>,
    /// The newest plausible packet seen in any mode: its sequence number and arrival time.
    newest_seen: Option<(u64, u64)>,
    /// The packet the last switch to Short-Term Recovery was waiting for (`s_last + 1`).
    awaited_at_trigger: Option<u64>,
    /// The console stream whose sequence numbers are followed (the first one seen).
    stream_id: Option<u64>,
    /// Streams replaced by a newer one: their late packets are stale.
    retired_streams: VecDeque<u64>,
    /// Start or reset time: stands in for `t_last` until the first packet of a stream.
    t_stream_start_ns: u64,
    next_prediction_ns: f64,
    predicted: VecDeque<(u64, BimanualDelta)>,
    pending_correction: BimanualDelta,
    /// `ũ_{k−1}` for the timer: the motion of the newest surgeon packet (`s_last`'s).
    last_surgeon_command: BimanualDelta,
    velocity_m_s: [Vector3<f64>; ARM_COUNT],
    last_step_ns: Option<u64>,
    reset_requested: bool,
    abort_requested: bool,
    counters: ControllerCounters,
    transitions: Vec<ModeTransition>,
    /// The latest recognized activity (`crate::context`); cleared when a reset is honoured.
    context: ContextSlot,
    /// The long-term plan asked for and not yet handed to a worker
    /// ([`RecoveryController::take_plan_job`]).
    plan_job: Option<PlanRequest>,
    /// The job id of the plan Long-Term Recovery waits for, and the last id given.
    awaited_plan: Option<u64>,
    plans_requested: u64,
    /// A plan handed over for this step, taken in phase 4.
    delivered_plan: Option<(u64, Option<PlanOutcome>)>,
}

impl RecoveryController {
    pub fn new(
        cfg: ControllerConfig,
        session_id: u32,
        timer: Box<dyn SwitchingTimer>,
        short_term: Box<dyn ShortTermPredictor>,
        long_term: Box<dyn LongTermPlanner>,
    ) -> Self {
        Self {
            monitor: NetworkMonitor::new(cfg.monitor.clone()),
            cfg,
            session_id,
            timer,
            short_term,
            long_term,
            mode: Mode::Teleoperation,
            mode_since_ns: 0,
            time_in_mode_ns: [0; 4],
            head: None,
            seen_watermark: None,
            newest_seen: None,
            awaited_at_trigger: None,
            stream_id: None,
            retired_streams: VecDeque::with_capacity(RETIRED_STREAMS),
            t_stream_start_ns: 0,
            next_prediction_ns: 0.0,
            predicted: VecDeque::new(),
            pending_correction: BimanualDelta::zero(),
            last_surgeon_command: BimanualDelta::zero(),
            velocity_m_s: [Vector3::zeros(); ARM_COUNT],
            last_step_ns: None,
            reset_requested: false,
            abort_requested: false,
            counters: ControllerCounters::default(),
            transitions: Vec::new(),
            context: ContextSlot::default(),
            plan_job: None,
            awaited_plan: None,
            plans_requested: 0,
            delivered_plan: None,
        }
    }

    /// The long-term plan asked for at `T_max`, for the caller to make off the control
    /// thread and hand back with [`RecoveryController::deliver_plan`].
    pub fn take_plan_job(&mut self) -> Option<PlanRequest> {
        self.plan_job.take()
    }

    /// Hands a plan made off the control thread to the next step (taking it out of `d`,
    /// which keeps its id). A plan nobody waits for any more is dropped and counted there.
    pub fn deliver_plan(&mut self, d: &mut PlanDelivery) {
        if self.delivered_plan.replace((d.job_id, d.take_outcome())).is_some() {
            self.counters.plans_stale += 1;
        }
    }

    /// Offers the recognizer's newest output to the `MotionContext` slot (between steps; the
    /// controller never waits for one). Returns whether it was kept.
    pub fn set_motion_context(&mut self, ctx: MotionContext) -> bool {
        self.context.offer(ctx)
    }

    /// Offers a learned model's horizon to the short-term predictor (`crate::horizon`).
    pub fn offer_horizon(&mut self, h: crate::horizon::Horizon) -> bool {
        self.short_term.offer_horizon(h)
    }

    /// What the short-term predictor did with horizons, if it uses them.
    pub fn horizon_counters(&self) -> Option<crate::horizon::HorizonCounters> {
        self.short_term.horizon_counters()
    }

    /// The `MotionContext` slot.
    /// Hands the executed tool poses (task frame) of the iteration just run to the long-term
    /// planner ([`LongTermPlanner::observe_executed`]).
    pub fn observe_executed(&mut self, now_ns: u64, poses: &[ArmPose; ARM_COUNT]) {
        self.long_term.observe_executed(now_ns, poses, self.context.latest());
    }

    /// The long-term planner's last plan, if it plans.
    pub fn long_term_report(&self) -> Option<crate::predictor::PlanReport> {
        self.long_term.report()
    }

    pub fn motion_context(&self) -> &ContextSlot {
        &self.context
    }

    pub fn mode(&self) -> Mode {
        self.mode
    }

    pub fn head_seq(&self) -> Option<u64> {
        self.head
    }

    pub fn counters(&self) -> &ControllerCounters {
        &self.counters
    }

    pub fn monitor_stats(&self) -> MonitorStats {
        self.monitor.stats()
    }

    /// `T_switch(k)` in nanoseconds as the timer sees it now.
    pub fn t_switch_ns(&self) -> f64 {
        self.timer.t_switch_ns(&self.monitor.stats(), &self.last_surgeon_command)
    }

    /// The timer's `T_expected(k)`: when the next packet is due after `t_last`.
    pub fn t_expected_ns(&self) -> f64 {
        self.timer.t_expected_ns(&self.monitor.stats())
    }

    pub fn timer_name(&self) -> &'static str {
        self.timer.name()
    }

    /// Time spent in each mode up to `now_ns`, in [`Mode::ALL`] order.
    pub fn time_in_mode_ns(&self, now_ns: u64) -> [u64; 4] {
        let mut t = self.time_in_mode_ns;
        t[self.mode as usize] += now_ns.saturating_sub(self.mode_since_ns);
        t
    }

    /// Starts the mode clock (the node's start time).
    pub fn start(&mut self, now_ns: u64) {
        self.mode_since_ns = now_ns;
        self.t_stream_start_ns = now_ns;
    }

    /// The surgeon asked for a reset; honoured at the next step if in E-Stop.
    pub fn request_reset(&mut self) {
        self.reset_requested = true;
    }

    /// The surgeon aborted the autonomy; honoured at the next step if in Long-Term Recovery
    /// (the plan stops and E-Stop latches at once), counted and ignored otherwise.
    pub fn request_abort(&mut self) {
        self.abort_requested = true;
    }

    /// Phase 1b: an abort stops Long-Term Recovery's plan: E-Stop now.
    fn honour_abort(&mut self, now_ns: u64) {
        if !std::mem::take(&mut self.abort_requested) {
            return;
        }
        if self.mode == Mode::LongTermRecovery {
            self.counters.aborts_honoured += 1;
            self.transition(now_ns, Mode::EStop, TransitionReason::SurgeonAbort);
        } else {
            self.counters.aborts_ignored += 1;
        }
    }

    fn transition(&mut self, now_ns: u64, to: Mode, reason: TransitionReason) {
        if to == self.mode {
            return;
        }
        if self.mode == Mode::LongTermRecovery {
            // A plan still being made is no longer wanted.
            self.awaited_plan = None;
            self.plan_job = None;
        }
        self.time_in_mode_ns[self.mode as usize] += now_ns.saturating_sub(self.mode_since_ns);
        self.transitions.push(ModeTransition { time_ns: now_ns, from: self.mode, to, reason, head_seq: self.head });
        self.mode = to;
        self.mode_since_ns = now_ns;
    }

    /// One control iteration at `now_ns` with the packets received since the last one, in
    /// the phases of the paper's Fig. 3: the surgeon's reset, the packets in sequence order,
    /// the timers (and short-term predictions), the long-term planner, the handover blend.
    pub fn step(&mut self, now_ns: u64, packets: &mut [ReceivedCommand]) -> StepOutput {
        self.transitions.clear();
        if self.last_step_ns.is_none() && self.cfg.start_in_estop {
            self.mode_since_ns = now_ns;
            self.transition(now_ns, Mode::EStop, TransitionReason::StartedLatched);
        }
        let dt_ns = self.last_step_ns.map_or(0, |t| now_ns.saturating_sub(t));
        self.last_step_ns = Some(now_ns);
        let mut it = Iteration::default();
        self.honour_reset(now_ns, &mut it);
        self.honour_abort(now_ns);
        let any_new = self.take_packets(now_ns, packets, &mut it);
        self.run_timers(now_ns, any_new, &mut it);
        self.run_planner(now_ns, &mut it);
        self.blend_correction(dt_ns, &mut it);
        self.finish(dt_ns, it)
    }

    /// Phase 1: A surgeon reset leaves E-Stop (and only E-Stop) and re-synchronises the stream.
    fn honour_reset(&mut self, now_ns: u64, it: &mut Iteration) {
        if !std::mem::take(&mut self.reset_requested) {
            return;
        }
        if self.mode != Mode::EStop {
            self.counters.resets_ignored += 1;
            return;
        }
        self.counters.resets_honoured += 1;
        // The newest *real* packet seen is the watermark: `head` may be a predicted number,
        // and predictions can run ahead of the stream (arrivals bunched by the link make
        // T_expected small), so real packets below it would be dropped as stale for as long
        // as the stream needs to catch up after the reset.
        self.seen_watermark = self.seen_watermark.max(self.newest_seen.map(|(seq, _)| seq));
        self.head = None;
        self.predicted.clear();
        self.pending_correction = BimanualDelta::zero();
        self.velocity_m_s = [Vector3::zeros(); ARM_COUNT];
        self.short_term.reset();
        self.context.clear();
        self.monitor.restart_stream();
        self.t_stream_start_ns = now_ns;
        it.reanchor = true;
        self.transition(now_ns, Mode::Teleoperation, TransitionReason::SurgeonReset);
    }

    /// Phase 2: The packets in sequence order. Returns whether one of them was *new* (raised
    /// `s_last`): only that resumes the stream and restarts the timers; a late packet older
    /// than `s_last` is reconciled but says nothing new about the link
    /// (`Δt_k = t_k − t_{p,s_last}`, §III-B2).
    fn take_packets(&mut self, now_ns: u64, packets: &mut [ReceivedCommand], it: &mut Iteration) -> bool {
        packets.sort_by_key(|p| p.command.seq);
        let s_last_before = self.monitor.stats().s_last;
        for p in packets.iter() {
            self.take_packet(p, it);
        }
        let any_new = self.monitor.stats().s_last != s_last_before;
        if any_new && self.mode == Mode::ShortTermRecovery {
            self.transition(now_ns, Mode::Teleoperation, TransitionReason::PacketsResumed);
        }
        any_new
    }

    /// One packet: counted, and dropped, reconciled with its prediction or executed (after
    /// filling the gap before it).
    fn take_packet(&mut self, p: &ReceivedCommand, it: &mut Iteration) {
        self.counters.received += 1;
        let c = &p.command;
        if c.session_id != self.session_id {
            self.counters.foreign_session += 1;
            return;
        }
        if !self.cfg.limits.accepts(&c.delta) {
            self.counters.rejected_out_of_limits += 1;
            return;
        }
        if !self.follow_stream(c.stream_id, p.recv_ns, it) {
            self.counters.stale_stream += 1;
            return;
        }
        if !self.plausible(c.seq, p.recv_ns) {
            self.counters.implausible_sequence_jump += 1;
            return;
        }
        match self.mode {
            Mode::LongTermRecovery => {
                self.counters.ignored_in_long_term += 1;
                self.seen_watermark = self.seen_watermark.max(Some(c.seq));
                return;
            }
            Mode::EStop => {
                self.counters.ignored_in_estop += 1;
                self.seen_watermark = self.seen_watermark.max(Some(c.seq));
                return;
            }
            Mode::Teleoperation | Mode::ShortTermRecovery => {}
        }
        let motion = if c.drives_robot() { c.delta } else { BimanualDelta::zero() };
        match self.head {
            None => {
                if self.seen_watermark.is_some_and(|w| c.seq <= w) {
                    self.counters.duplicate_or_stale += 1;
                    return;
                }
                // Start or re-synchronisation: no gap fill.
                it.anchor_base_seq = Some(c.seq.saturating_sub(1));
                self.execute_real(c.seq, &motion, it);
            }
            Some(head) if c.seq <= head => {
                if !self.reconcile(c.seq, &motion) {
                    self.counters.duplicate_or_stale += 1;
                    return;
                }
            }
            Some(head) => {
                self.fill_gap(head, c.seq, it);
                self.execute_real(c.seq, &motion, it);
            }
        }
        self.monitor.record(p.recv_ns, c.seq);
        if self.monitor.stats().s_last == Some(c.seq) {
            // ũ for the timer: the newest surgeon command (the one that set s_last).
            self.last_surgeon_command = motion;
        }
        if it.origin == CommandOrigin::Hold {
            it.origin = CommandOrigin::Surgeon;
        }
    }

    /// Whether a packet of `stream_id` belongs to the followed stream. A stream not seen before
    /// is a restarted console: it replaces the followed one, whose sequence numbers say
    /// nothing about the new one's, and the stream is re-synchronised as after a reset
    /// (without leaving the mode). A replaced stream's packets are stale (false).
    fn follow_stream(&mut self, stream_id: u64, recv_ns: u64, it: &mut Iteration) -> bool {
        match self.stream_id {
            None => self.stream_id = Some(stream_id),
            Some(cur) if cur == stream_id => {}
            Some(_) if self.retired_streams.contains(&stream_id) => return false,
            Some(cur) => {
                if self.retired_streams.len() == RETIRED_STREAMS {
                    self.retired_streams.pop_front();
                }
                self.retired_streams.push_back(cur);
                self.stream_id = Some(stream_id);
                self.counters.new_streams += 1;
                it.new_stream = Some(stream_id);
                self.head = None;
                self.seen_watermark = None;
                self.newest_seen = None;
                self.awaited_at_trigger = None;
                self.predicted.clear();
                self.pending_correction = BimanualDelta::zero();
                self.short_term.reset();
                self.monitor.restart_stream();
                self.t_stream_start_ns = recv_ns;
            }
        }
        true
    }

    /// Whether `seq`, arriving at `recv_ns`, can follow the newest packet seen (and records it
    /// as the newest when it is newer). The first packet of a stream cannot be judged.
    fn plausible(&mut self, seq: u64, recv_ns: u64) -> bool {
        if let Some((newest, at_ns)) = self.newest_seen {
            if seq <= newest {
                return true;
            }
            let elapsed_s = recv_ns.saturating_sub(at_ns) as f64 / 1e9;
            let allowed = self.cfg.sequence_jump_slack as f64 + elapsed_s * self.cfg.max_sequence_rate_hz;
            if (seq - newest) as f64 > allowed {
                return false;
            }
        }
        self.newest_seen = Some((seq, recv_ns));
        true
    }

    /// Executes real command `seq` as the new head.
    fn execute_real(&mut self, seq: u64, motion: &BimanualDelta, it: &mut Iteration) {
        self.head = Some(seq);
        it.delta = it.delta.then(motion);
        // A new head is always in sequence: `Placed`.
        self.short_term.observe(seq, motion);
        self.counters.executed_in_order += 1;
    }

    /// A late real packet whose number was predicted: `real − predicted` becomes the pending
    /// correction, applied after what was executed, and the predictor takes the real command
    /// in its slot. False when `seq` was never predicted (a duplicate or a stale packet).
    fn reconcile(&mut self, seq: u64, motion: &BimanualDelta) -> bool {
        let Ok(i) = self.predicted.binary_search_by_key(&seq, |e| e.0) else { return false };
        let (_, pred) = self.predicted.remove(i).unwrap_or((seq, BimanualDelta::zero()));
        let corr = pred.inverse().then(motion);
        self.pending_correction = self.pending_correction.then(&corr);
        self.counters.reconciled += 1;
        if self.awaited_at_trigger == Some(seq) {
            self.counters.false_triggers += 1;
            self.awaited_at_trigger = None;
        }
        if self.short_term.observe(seq, motion) == Observation::OutsideWindow {
            self.counters.late_outside_predictor_window += 1;
        }
        true
    }

    /// Out of order (`seq > head + 1`): predicts the missing commands before `seq` runs. A very
    /// long gap is only partly filled (bounded work per iteration); the rest is skipped.
    fn fill_gap(&mut self, head: u64, seq: u64, it: &mut Iteration) {
        let missing = seq - head - 1;
        if missing == 0 {
            return;
        }
        self.counters.out_of_order_fills += 1;
        let fill = missing.min(self.cfg.predicted_history as u64);
        for k in 0..fill {
            match self.predict(seq - fill + k) {
                Ok(pred) => {
                    it.delta = it.delta.then(&pred);
                    it.origin = CommandOrigin::Predicted;
                }
                Err(e) => {
                    it.fault = Some(e);
                    break;
                }
            }
        }
    }

    /// Phase 3: The switching timer (Teleoperation → Short-Term), `T_max` (→ Long-Term) and the
    /// short-term predictions at the sender's cadence.
    fn run_timers(&mut self, now_ns: u64, any_new: bool, it: &mut Iteration) {
        let stats = self.monitor.stats();
        let since_rx_ns = now_ns.saturating_sub(stats.t_last_ns.unwrap_or(self.t_stream_start_ns)) as f64;
        let armed = self.head.is_some();
        if self.mode == Mode::Teleoperation && armed && !any_new {
            let t_switch = self.timer.t_switch_ns(&stats, &self.last_surgeon_command);
            if since_rx_ns >= t_switch {
                self.transition(now_ns, Mode::ShortTermRecovery, TransitionReason::SwitchTimerExpired);
                self.awaited_at_trigger = stats.s_last.map(|s| s + 1);
                self.next_prediction_ns = now_ns as f64;
            }
        }
        if self.mode != Mode::ShortTermRecovery {
            return;
        }
        if since_rx_ns >= self.cfg.t_max_ms * 1e6 {
            self.transition(now_ns, Mode::LongTermRecovery, TransitionReason::CommunicationLost);
            self.pending_correction = BimanualDelta::zero();
            let start =
                PlannerStart { now_ns, velocity_m_s: self.velocity_m_s, context: self.context.latest().copied() };
            match self.long_term.begin(&start) {
                Ok(PlanBegin::Started) => {}
                Ok(PlanBegin::Deferred(job)) => {
                    self.plans_requested += 1;
                    self.counters.plans_deferred += 1;
                    self.awaited_plan = Some(self.plans_requested);
                    self.plan_job = Some(PlanRequest { job_id: self.plans_requested, requested_ns: now_ns, job });
                }
                Err(e) => {
                    self.counters.predictor_faults += 1;
                    it.fault = Some(e);
                    self.transition(now_ns, Mode::EStop, TransitionReason::PredictorFault);
                }
            }
        } else {
            // One prediction per sequence slot of the sender's: at its cadence, never faster,
            // however bunched the arrivals (the paper predicts every T_expected = M̂, which a
            // bunched link shrinks towards 0; on a regular stream the two agree).
            let period_ns = stats.stream_period_ns.max(MIN_PREDICTION_INTERVAL_NS);
            self.issue_predictions(now_ns, period_ns, it);
        }
    }

    /// Short-Term Recovery: one prediction per `period_ns` that has elapsed, at most
    /// `max_predictions_per_step` per iteration.
    fn issue_predictions(&mut self, now_ns: u64, period_ns: f64, it: &mut Iteration) {
        let mut issued = 0;
        while self.next_prediction_ns <= now_ns as f64 && issued < self.cfg.max_predictions_per_step {
            let seq = self.head.map_or(0, |h| h + 1);
            match self.predict(seq) {
                Ok(pred) => {
                    self.head = Some(seq);
                    it.delta = it.delta.then(&pred);
                    it.origin = CommandOrigin::Predicted;
                }
                Err(e) => {
                    it.fault = Some(e);
                    break;
                }
            }
            self.next_prediction_ns += period_ns;
            issued += 1;
        }
        if issued == self.cfg.max_predictions_per_step {
            // Do not accumulate a backlog of predictions after a stall.
            self.next_prediction_ns = self.next_prediction_ns.max(now_ns as f64);
        }
    }

    /// Phase 4: Long-Term Recovery: the planner drives until the safe state; any fault ends in
    /// E-Stop. In E-Stop nothing moves.
    fn run_planner(&mut self, now_ns: u64, it: &mut Iteration) {
        self.adopt_delivered_plan(now_ns, it);
        if self.mode == Mode::LongTermRecovery {
            let failure = match self.long_term.step(now_ns) {
                Ok(st) if st.delta.is_finite() => {
                    it.delta = st.delta;
                    it.origin = CommandOrigin::Planner;
                    if st.safe_state_reached {
                        self.transition(now_ns, Mode::EStop, TransitionReason::SafeStateReached);
                    }
                    None
                }
                Ok(_) => Some(PredictorError::NonFinite),
                Err(e) => Some(e),
            };
            if let Some(e) = failure {
                self.counters.predictor_faults += 1;
                it.fault = Some(e);
                it.delta = BimanualDelta::zero();
                self.transition(now_ns, Mode::EStop, TransitionReason::PredictorFault);
            }
        }
        if self.mode == Mode::EStop {
            it.delta = BimanualDelta::zero();
            it.origin = CommandOrigin::Hold;
        }
    }

    /// Phase 4a: a plan made off the control thread, if one came for this step: the planner
    /// adopts the one Long-Term Recovery waits for (a failure to adopt ends in E-Stop); any
    /// other is counted and dropped.
    fn adopt_delivered_plan(&mut self, now_ns: u64, it: &mut Iteration) {
        let Some((job_id, outcome)) = self.delivered_plan.take() else { return };
        let awaited = self.mode == Mode::LongTermRecovery && self.awaited_plan == Some(job_id);
        let outcome = match outcome {
            Some(o) if awaited => o,
            Some(_) => {
                self.counters.plans_stale += 1;
                return;
            }
            None => {
                self.counters.plans_missing += 1;
                return;
            }
        };
        self.awaited_plan = None;
        match self.long_term.adopt(outcome, now_ns) {
            Ok(()) => self.counters.plans_adopted += 1,
            Err(e) => {
                self.counters.predictor_faults += 1;
                it.fault = Some(e);
                self.transition(now_ns, Mode::EStop, TransitionReason::PredictorFault);
            }
        }
    }

    /// Phase 5: Blends the pending handover correction in with time constant `handover_blend_ms`.
    fn blend_correction(&mut self, dt_ns: u64, it: &mut Iteration) {
        if !matches!(self.mode, Mode::Teleoperation | Mode::ShortTermRecovery) {
            return;
        }
        let tau_ns = self.cfg.handover_blend_ms * 1e6;
        let alpha = if tau_ns <= 0.0 { 1.0 } else { (dt_ns as f64 / tau_ns).min(1.0) };
        if alpha > 0.0 {
            let applied = self.pending_correction.scaled(alpha);
            self.pending_correction = self.pending_correction.scaled(1.0 - alpha);
            it.delta = it.delta.then(&applied);
        }
    }

    /// Phase 6: A last finiteness check, the velocity estimate for the planner, the output.
    fn finish(&mut self, dt_ns: u64, mut it: Iteration) -> StepOutput {
        if !it.delta.is_finite() {
            it.fault = Some(PredictorError::NonFinite);
            it.delta = BimanualDelta::zero();
        }
        if dt_ns > 0 {
            let dt_s = dt_ns as f64 / 1e9;
            let beta = (dt_ns as f64 / (self.cfg.velocity_time_constant_ms * 1e6)).min(1.0);
            for a in 0..ARM_COUNT {
                let v = it.delta.arms[a].delta_position_m / dt_s;
                self.velocity_m_s[a] += (v - self.velocity_m_s[a]) * beta;
            }
        }
        StepOutput {
            mode: self.mode,
            delta: it.delta,
            origin: it.origin,
            transitions: self.transitions.clone(),
            reanchor: it.reanchor,
            anchor_base_seq: it.anchor_base_seq,
            head_seq: self.head,
            fault: it.fault,
            new_stream: it.new_stream,
        }
    }

    /// Predicts the command of `seq` and remembers it for reconciliation.
    fn predict(&mut self, seq: u64) -> Result<BimanualDelta, PredictorError> {
        let mut pred = match self.short_term.predict(seq) {
            Ok(p) if p.is_finite() && self.cfg.limits.accepts(&p) => p,
            Ok(_) => {
                self.counters.predictor_faults += 1;
                return Err(PredictorError::NonFinite);
            }
            Err(e) => {
                self.counters.predictor_faults += 1;
                return Err(e);
            }
        };
        self.counters.predicted += 1;
        if !self.cfg.predictions_may_open_jaw {
            for (a, arm) in pred.arms.iter_mut().enumerate() {
                if arm.delta_gripper_rad > 0.0 && self.long_term.holds_peg(a) {
                    arm.delta_gripper_rad = 0.0;
                    self.counters.predicted_jaw_held += 1;
                }
            }
        }
        if self.predicted.len() == self.cfg.predicted_history.max(1) {
            self.predicted.pop_front();
        }
        self.predicted.push_back((seq, pred));
        Ok(pred)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::in_sequence::{InSequence, DEFAULT_LATE_WINDOW_PACKETS};
    use crate::predictor::{ConstantVelocity, DecelerateToStop, Hold};
    use crate::timer::MedianStdTimer;
    use teleop_protocol::wire::flags;

    const MS: u64 = 1_000_000;

    fn controller() -> RecoveryController {
        RecoveryController::new(
            ControllerConfig::default(),
            1,
            Box::new(MedianStdTimer),
            Box::new(InSequence::new(ConstantVelocity::new(5), DEFAULT_LATE_WINDOW_PACKETS)),
            Box::new(DecelerateToStop::new(100.0)),
        )
    }

    fn pkt(seq: u64, recv_ns: u64, dx: f64) -> ReceivedCommand {
        let mut delta = BimanualDelta::zero();
        delta.arms[0].delta_position_m.x = dx;
        ReceivedCommand::engaged(1, seq, recv_ns, delta)
    }

    /// Runs a 1 kHz loop from `from_ms` to `to_ms`, delivering a packet every 2 ms for the
    /// sequence numbers that `deliver` accepts. Returns every transition.
    fn run(c: &mut RecoveryController, from_ms: u64, to_ms: u64, deliver: impl Fn(u64) -> bool) -> Vec<ModeTransition> {
        let mut out = Vec::new();
        for t in from_ms..to_ms {
            let mut pk = Vec::new();
            if t % 2 == 0 && deliver(t / 2) {
                pk.push(pkt(t / 2, t * MS, 1e-5));
            }
            out.extend(c.step(t * MS, &mut pk).transitions);
        }
        out
    }

    /// A lossless 500 Hz stream delivered in 10 ms slots (five packets 10 us apart) for
    /// `to_ms`: the predicted commands and the Teleoperation → Short-Term triggers.
    fn bunched_session(c: &mut RecoveryController, to_ms: u64) -> (u64, u64) {
        let mut triggers = 0;
        let mut next_seq = 0;
        for t in 0..to_ms {
            let mut pk = Vec::new();
            if t % 10 == 0 && t > 0 {
                for i in 0..5 {
                    pk.push(pkt(next_seq, t * MS + i * 10_000, 1e-5));
                    next_seq += 1;
                }
            }
            let out = c.step(t * MS + 50_000, &mut pk);
            triggers += out.transitions.iter().filter(|tr| tr.to == Mode::ShortTermRecovery).count() as u64;
        }
        (c.counters().predicted, triggers)
    }

    #[test]
    fn predictions_keep_the_senders_cadence_on_a_bunched_link() {
        // The paper's statistics on bunched arrivals: M̂ ≈ 10 us and T_switch with it, so the
        // timer fires in every gap between slots. Each gap of ~10 ms may then be filled with
        // at most the five commands the sender sent in it (its cadence, 2 ms), never the 100 of
        // a prediction every 0.1 ms (M̂ floored): 5 a slot at most, over 199 gaps.
        let mut c = controller();
        let (predicted, triggers) = bunched_session(&mut c, 2000);
        // (With a prediction every T_expected this run predicted 15 569 commands.)
        assert!(predicted <= 5 * 199, "predicted {predicted} commands for 199 gaps of five");
        assert!(triggers > 150, "the paper's timer fires between slots: {triggers}");
        assert!((c.monitor_stats().stream_period_ns - 2e6).abs() < 0.1e6);
    }

    #[test]
    fn merged_bunches_stop_the_false_triggers_of_a_bunched_lossless_link() {
        let mut cfg = ControllerConfig::default();
        cfg.monitor.bunched_gap_fraction = 0.25;
        let mut c = RecoveryController::new(
            cfg,
            1,
            Box::new(MedianStdTimer),
            Box::new(InSequence::new(ConstantVelocity::new(5), DEFAULT_LATE_WINDOW_PACKETS)),
            Box::new(DecelerateToStop::new(100.0)),
        );
        let (predicted, triggers) = bunched_session(&mut c, 2000);
        // Only while the timers' window still holds the first samples (the nominal 2 ms): one
        // in this run, against 199 with every packet's sample.
        assert!(triggers <= 3, "{triggers} triggers on a lossless link");
        assert!(predicted <= 15, "{predicted}");
        assert_eq!(c.mode(), Mode::Teleoperation);
    }

    #[test]
    fn in_order_stream_stays_in_teleoperation_and_accumulates() {
        let mut c = controller();
        c.start(0);
        let tr = run(&mut c, 0, 200, |_| true);
        assert!(tr.is_empty(), "{tr:?}");
        assert_eq!(c.head_seq(), Some(99));
        // Two packets in one iteration are one consolidated command.
        let out = c.step(200 * MS, &mut [pkt(100, 200 * MS, 1e-5), pkt(101, 200 * MS, 2e-5)]);
        assert!((out.delta.arms[0].delta_position_m.x - 3e-5).abs() < 1e-12);
        assert_eq!(out.origin, CommandOrigin::Surgeon);
    }

    #[test]
    fn gap_is_filled_with_predictions_then_packet_executed() {
        let mut c = controller();
        c.start(0);
        run(&mut c, 0, 100, |_| true); // head 49
        let out = c.step(100 * MS, &mut [pkt(53, 100 * MS, 1e-5)]);
        // 50, 51, 52 predicted (1e-5 each by constant velocity) + 53 real.
        assert!((out.delta.arms[0].delta_position_m.x - 4e-5).abs() < 1e-12, "{:?}", out.delta);
        assert_eq!(out.origin, CommandOrigin::Predicted);
        assert_eq!(c.counters().out_of_order_fills, 1);
        assert_eq!(c.counters().predicted, 3);
        assert_eq!(c.mode(), Mode::Teleoperation);
        // The late real 51 reconciles against its prediction instead of being executed twice.
        c.step(101 * MS, &mut [pkt(51, 101 * MS, 3e-5)]);
        assert_eq!(c.counters().reconciled, 1);
        // Duplicate of an executed real packet is discarded.
        c.step(102 * MS, &mut [pkt(53, 102 * MS, 1e-5)]);
        assert_eq!(c.counters().duplicate_or_stale, 1);
    }

    #[test]
    fn reconciliation_converges_to_the_real_path() {
        let mut c = controller();
        c.start(0);
        let mut x = 0.0;
        for t in 0..100u64 {
            let mut pk = if t % 2 == 0 { vec![pkt(t / 2, t * MS, 1e-5)] } else { vec![] };
            x += c.step(t * MS, &mut pk).delta.arms[0].delta_position_m.x;
        }
        // Packet 50 is late: its slot is predicted (1e-5) but it really carried 5e-5.
        let mut pk = vec![pkt(51, 102 * MS, 1e-5)];
        x += c.step(102 * MS, &mut pk).delta.arms[0].delta_position_m.x;
        let mut pk = vec![pkt(50, 103 * MS, 5e-5)];
        x += c.step(103 * MS, &mut pk).delta.arms[0].delta_position_m.x;
        // The stream continues (52, 53, …) while the correction blends in over ~5 τ.
        for t in 104..800u64 {
            let mut pk = if t % 2 == 0 { vec![pkt(t / 2, t * MS, 1e-5)] } else { vec![] };
            x += c.step(t * MS, &mut pk).delta.arms[0].delta_position_m.x;
        }
        assert_eq!(c.mode(), Mode::Teleoperation);
        assert_eq!(c.counters().reconciled, 1);
        let intended = 400.0 * 1e-5 + 4e-5; // seqs 0..=399 at 1e-5, plus 50's extra 4e-5
        assert!((x - intended).abs() < 2e-6, "x = {x}, intended = {intended}");
    }

    #[test]
    fn late_packets_reach_the_predictor_in_sequence_order() {
        // Constant velocity over the last 5 real commands; corrections applied at once, so
        // each output below is the prediction alone.
        let cfg = ControllerConfig { handover_blend_ms: 0.0, ..ControllerConfig::default() };
        let cv = InSequence::new(ConstantVelocity::new(5), DEFAULT_LATE_WINDOW_PACKETS);
        let mut c = RecoveryController::new(
            cfg,
            1,
            Box::new(MedianStdTimer),
            Box::new(cv),
            Box::new(DecelerateToStop::new(100.0)),
        );
        c.start(0);
        run(&mut c, 0, 100, |_| true); // 0..=49 at 1e-5
                                       // 50 and 51 are predicted; 52, 53 arrive; then 51 and 50, late, carry 4e-5 each.
        c.step(104 * MS, &mut [pkt(52, 104 * MS, 1e-5)]);
        c.step(106 * MS, &mut [pkt(53, 106 * MS, 1e-5)]);
        c.step(107 * MS, &mut [pkt(51, 107 * MS, 4e-5), pkt(50, 107 * MS, 4e-5)]);
        assert_eq!(c.counters().reconciled, 2);
        assert_eq!(c.counters().late_outside_predictor_window, 0);
        // Silence: the first predicted command is the mean of 49..=53 (in sequence order),
        // (3·1e-5 + 2·4e-5) / 5, not of 47, 48, 49, 52, 53 (all 1e-5).
        let mut first = None;
        for t in 108..200u64 {
            let out = c.step(t * MS, &mut []);
            if out.origin == CommandOrigin::Predicted && first.is_none() {
                first = Some(out.delta.arms[0].delta_position_m.x);
            }
        }
        let first = first.expect("the timer expired and predicted");
        assert!((first - 2.2e-5).abs() < 1e-12, "first prediction {first}");
    }

    #[test]
    fn one_forged_sequence_number_does_not_hijack_the_stream() {
        let mut c = controller();
        c.start(0);
        run(&mut c, 0, 200, |_| true); // 0..=99
                                       // A single packet numbered 10^12, as a forged or corrupt one might be.
        c.step(200 * MS, &mut [pkt(1_000_000_000_000, 200 * MS, 1e-5)]);
        assert_eq!(c.counters().implausible_sequence_jump, 1);
        assert_eq!(c.counters().out_of_order_fills, 0, "no fill for it");
        // The real stream goes on and is executed, not discarded as stale.
        let stale_before = c.counters().duplicate_or_stale;
        run(&mut c, 202, 400, |_| true);
        assert_eq!(c.counters().duplicate_or_stale, stale_before);
        assert_eq!(c.head_seq(), Some(199));
        assert_eq!(c.mode(), Mode::Teleoperation);
        // A real gap is believed: 3 s of silence, then a packet 1500 numbers on.
        c.step(3400 * MS, &mut [pkt(1700, 3400 * MS, 1e-5)]);
        assert_eq!(c.counters().implausible_sequence_jump, 1);
    }

    #[test]
    fn a_trigger_whose_packet_then_arrives_is_counted_false() {
        let mut c = controller();
        c.start(0);
        run(&mut c, 0, 100, |_| true); // 0..=49, every 2 ms
                                       // Packet 50 is 10 ms late: the timer fires, then it arrives (a false trigger).
        for t in 100..110u64 {
            let mut pk = if t == 109 { vec![pkt(50, t * MS, 1e-5)] } else { vec![] };
            c.step(t * MS, &mut pk);
        }
        assert_eq!(c.counters().false_triggers, 1, "{:?}", c.counters());
        // Packets 51.. resume; then 60 and 61 are lost for good: a true trigger.
        run(&mut c, 110, 200, |s| s != 60 && s != 61 && s > 50);
        assert_eq!(c.counters().false_triggers, 1, "{:?}", c.counters());
    }

    #[test]
    fn a_restarted_console_is_a_new_stream_not_a_replay() {
        let in_stream = |stream_id: u64, seq: u64, t_ms: u64| {
            let mut p = pkt(seq, t_ms * MS, 1e-5);
            p.command.stream_id = stream_id;
            p
        };
        let mut c = controller();
        c.start(0);
        for t in (0..200u64).step_by(2) {
            c.step(t * MS, &mut [in_stream(7, t / 2, t)]);
        }
        assert_eq!(c.head_seq(), Some(99));
        // The console restarts 100 ms later and numbers from 1 again, as a new stream.
        let executed_before = c.counters().executed_in_order;
        for (k, t) in (300..400u64).step_by(2).enumerate() {
            let out = c.step(t * MS, &mut [in_stream(8, k as u64 + 1, t)]);
            if k == 0 {
                assert_eq!(out.new_stream, Some(8), "the patient says the stream changed");
            }
        }
        assert_eq!(c.counters().new_streams, 1);
        assert_eq!(c.counters().duplicate_or_stale, 0, "{:?}", c.counters());
        assert_eq!(c.counters().executed_in_order - executed_before, 50);
        assert_eq!(c.mode(), Mode::Teleoperation);
        // A late packet of the old stream is stale, not a third stream.
        c.step(400 * MS, &mut [in_stream(7, 100, 400)]);
        assert_eq!(c.counters().stale_stream, 1);
        assert_eq!(c.counters().new_streams, 1);
    }

    #[test]
    fn full_outage_walks_every_mode_and_only_reset_leaves_estop() {
        let mut c = controller();
        c.start(0);
        let tr = run(&mut c, 0, 4000, |s| s < 500); // link cut at 1 s
        let modes: Vec<Mode> = tr.iter().map(|t| t.to).collect();
        assert_eq!(modes, vec![Mode::ShortTermRecovery, Mode::LongTermRecovery, Mode::EStop]);
        assert_eq!(tr[0].reason, TransitionReason::SwitchTimerExpired);
        assert!(tr[0].time_ns >= 1000 * MS && tr[0].time_ns <= 1004 * MS, "{}", tr[0].time_ns);
        assert_eq!(tr[1].reason, TransitionReason::CommunicationLost);
        assert!((tr[1].time_ns as i64 - (998 + 2000) as i64 * MS as i64).abs() <= 3 * MS as i64);
        assert_eq!(tr[2].reason, TransitionReason::SafeStateReached);
        // Packets return: E-Stop is latched.
        let tr = run(&mut c, 4000, 5000, |_| true);
        assert!(tr.is_empty(), "left E-Stop without reset: {tr:?}");
        assert!(c.counters().ignored_in_estop > 0);
        // Reset: back to Teleoperation, reference re-anchored, no replay of the E-Stop gap.
        c.request_reset();
        let out = c.step(5000 * MS, &mut []);
        assert_eq!(out.mode, Mode::Teleoperation);
        assert!(out.reanchor);
        assert_eq!(out.transitions[0].reason, TransitionReason::SurgeonReset);
        let out = c.step(5002 * MS, &mut [pkt(2501, 5002 * MS, 1e-5)]);
        assert_eq!(out.anchor_base_seq, Some(2500));
        assert!((out.delta.arms[0].delta_position_m.x - 1e-5).abs() < 1e-12, "gap replayed");
    }

    #[test]
    fn after_a_reset_the_stream_resumes_from_the_newest_real_packet_not_the_predictions() {
        let mut c = controller();
        c.start(0);
        run(&mut c, 0, 4000, |s| s < 500); // link cut at 1 s: 2 s of predictions, then E-Stop
        assert_eq!(c.mode(), Mode::EStop);
        let predicted_head = c.head_seq().unwrap();
        assert!(predicted_head > 1000, "predictions went on past the real stream: {predicted_head}");
        c.request_reset();
        c.step(4000 * MS, &mut []);
        // The link comes back with the packets it held: the next real one after 499 moves
        // the arm at once, though the predictions had numbered far beyond it.
        let out = c.step(4002 * MS, &mut [pkt(500, 4002 * MS, 1e-5)]);
        assert_eq!(c.counters().duplicate_or_stale, 0);
        assert_eq!(out.origin, CommandOrigin::Surgeon);
        assert!((out.delta.arms[0].delta_position_m.x - 1e-5).abs() < 1e-12);
        assert_eq!(c.head_seq(), Some(500));
    }

    #[test]
    fn an_abort_stops_long_term_recovery_at_once_and_is_ignored_elsewhere() {
        let mut c = controller();
        c.start(0);
        c.request_abort();
        c.step(0, &mut []);
        assert_eq!((c.mode(), c.counters().aborts_ignored), (Mode::Teleoperation, 1));
        let mut t = 0;
        let mut seq = 0;
        while t < 200 * MS {
            t += MS;
            if t % (2 * MS) == 0 {
                seq += 1;
                c.step(t, &mut [pkt(seq, t, 1e-5)]);
            } else {
                c.step(t, &mut []);
            }
        }
        while c.mode() != Mode::LongTermRecovery && t < 10_000 * MS {
            t += MS;
            c.step(t, &mut []);
        }
        assert_eq!(c.mode(), Mode::LongTermRecovery);
        c.request_abort();
        let out = c.step(t + MS, &mut []);
        assert_eq!(c.mode(), Mode::EStop, "at the very next iteration");
        assert_eq!(out.transitions.last().map(|x| x.reason), Some(TransitionReason::SurgeonAbort));
        assert_eq!(out.delta, BimanualDelta::zero(), "nothing moves in E-Stop");
        assert_eq!(c.counters().aborts_honoured, 1);
        c.request_reset();
        c.step(t + 2 * MS, &mut []);
        assert_eq!(c.mode(), Mode::Teleoperation, "the reset still leaves E-Stop");
    }

    #[test]
    fn packets_do_not_leave_long_term_recovery() {
        let mut c = controller();
        c.start(0);
        run(&mut c, 0, 3050, |s| s < 500);
        assert_eq!(c.mode(), Mode::LongTermRecovery, "planner still stopping at 3.05 s");
        let tr = run(&mut c, 3050, 3060, |_| true);
        assert!(tr.iter().all(|t| t.to != Mode::Teleoperation));
        assert!(c.counters().ignored_in_long_term > 0);
    }

    #[test]
    fn a_controller_started_latched_holds_until_the_reset() {
        let cfg = ControllerConfig { start_in_estop: true, ..ControllerConfig::default() };
        let mut c = RecoveryController::new(
            cfg,
            1,
            Box::new(MedianStdTimer),
            Box::new(InSequence::new(ConstantVelocity::new(5), DEFAULT_LATE_WINDOW_PACKETS)),
            Box::new(DecelerateToStop::new(100.0)),
        );
        c.start(0);
        let tr = run(&mut c, 0, 400, |_| true);
        assert_eq!(tr.len(), 1, "{tr:?}");
        assert_eq!((tr[0].to, tr[0].reason), (Mode::EStop, TransitionReason::StartedLatched));
        assert_eq!(c.mode(), Mode::EStop);
        let held = c.step(400 * MS, &mut [pkt(200, 400 * MS, 1e-3)]);
        assert_eq!(held.delta.arms[0].delta_position_m.x, 0.0, "commands do not move a latched arm");
        c.request_reset();
        let out = c.step(402 * MS, &mut [pkt(201, 402 * MS, 1e-5)]);
        assert_eq!(out.transitions.len(), 1);
        assert_eq!(
            (out.transitions[0].to, out.transitions[0].reason),
            (Mode::Teleoperation, TransitionReason::SurgeonReset)
        );
    }

    #[test]
    fn reset_outside_estop_is_ignored() {
        let mut c = controller();
        c.start(0);
        run(&mut c, 0, 10, |_| true);
        c.request_reset();
        let out = c.step(10 * MS, &mut []);
        assert!(!out.reanchor);
        assert_eq!(c.counters().resets_ignored, 1);
    }

    #[test]
    fn short_loss_burst_recovers_to_teleoperation() {
        let mut c = controller();
        c.start(0);
        let tr = run(&mut c, 0, 1000, |s| !(200..220).contains(&s));
        let modes: Vec<Mode> = tr.iter().map(|t| t.to).collect();
        assert_eq!(modes, vec![Mode::ShortTermRecovery, Mode::Teleoperation]);
        assert!(c.counters().predicted >= 18, "{}", c.counters().predicted);
    }

    #[test]
    fn no_timer_before_the_first_packet() {
        let mut c = controller();
        c.start(0);
        let tr = run(&mut c, 0, 5000, |_| false);
        assert!(tr.is_empty());
    }

    #[test]
    fn bad_packets_are_counted_not_executed() {
        let mut c = controller();
        c.start(0);
        let mut huge = pkt(0, 0, 1.0);
        let mut foreign = pkt(0, 0, 1e-5);
        foreign.command.session_id = 99;
        let out = c.step(0, &mut [huge.clone(), foreign]);
        assert_eq!(out.delta, BimanualDelta::zero());
        assert_eq!(c.counters().rejected_out_of_limits, 1);
        assert_eq!(c.counters().foreign_session, 1);
        huge.command.delta.arms[1].delta_gripper_rad = f64::NAN;
        c.step(1, &mut [huge]);
        assert_eq!(c.counters().rejected_out_of_limits, 2);
    }

    #[test]
    fn clutch_pressed_moves_nothing_but_keeps_the_stream() {
        let mut c = controller();
        c.start(0);
        let mut p = pkt(0, 0, 1e-4);
        p.command.flags = flags::PEDAL_ENGAGED | flags::CLUTCH_PRESSED;
        let out = c.step(0, &mut [p]);
        assert_eq!(out.delta, BimanualDelta::zero());
        assert_eq!(c.head_seq(), Some(0));
    }

    #[test]
    fn hold_predictor_means_no_motion_in_recovery() {
        let mut c = RecoveryController::new(
            ControllerConfig::default(),
            1,
            Box::new(MedianStdTimer),
            Box::new(Hold),
            Box::new(DecelerateToStop::new(100.0)),
        );
        c.start(0);
        run(&mut c, 0, 100, |_| true);
        let mut moved = 0.0;
        for t in 100..500u64 {
            moved += c.step(t * MS, &mut []).delta.arms[0].delta_position_m.norm();
        }
        assert_eq!(c.mode(), Mode::ShortTermRecovery);
        assert!(moved < 1e-12);
    }

    /// A predictor that returns NaN, a 1 m jump, or an error, in turn.
    struct Rogue(u32);

    impl ShortTermPredictor for Rogue {
        fn name(&self) -> &'static str {
            "rogue"
        }
        fn observe(&mut self, _: u64, _: &BimanualDelta) -> Observation {
            Observation::Placed
        }
        fn predict(&mut self, _: u64) -> Result<BimanualDelta, PredictorError> {
            self.0 += 1;
            let mut d = BimanualDelta::zero();
            match self.0 % 3 {
                0 => d.arms[0].delta_position_m.x = f64::NAN,
                1 => d.arms[1].delta_position_m.z = 1.0,
                _ => return Err(PredictorError::Failed("rogue".into())),
            }
            Ok(d)
        }
        fn reset(&mut self) {}
    }

    #[test]
    fn a_faulty_predictor_falls_back_to_holding_and_is_counted() {
        let mut c = RecoveryController::new(
            ControllerConfig::default(),
            1,
            Box::new(MedianStdTimer),
            Box::new(Rogue(0)),
            Box::new(DecelerateToStop::new(100.0)),
        );
        c.start(0);
        run(&mut c, 0, 100, |_| true);
        let limit = ControllerConfig::default().limits.max_delta_position_m;
        let mut faults = 0;
        for t in 100..600u64 {
            // Gaps (fills) and silence (short-term predictions) both ask the predictor.
            let mut pk = if t % 50 == 0 { vec![pkt(t / 2, t * MS, 1e-5)] } else { vec![] };
            let out = c.step(t * MS, &mut pk);
            assert!(out.delta.is_finite(), "{:?}", out.delta);
            for a in &out.delta.arms {
                assert!(a.delta_position_m.norm() <= limit + 1e-5, "{a:?}");
            }
            faults += out.fault.is_some() as u32;
        }
        assert!(faults > 0 && c.counters().predictor_faults >= faults as u64);
        assert_eq!(c.counters().predicted, 0, "no rogue prediction was executed");
    }
}
