//! One control iteration of the patient side, the same for the live node (its 1 kHz thread)
//! and the virtual-time harness (its counter): the recovery controller's step, re-anchoring
//! after a reset, the Cartesian reference with its envelope, and the setpoint the PD loop
//! tracks until the next iteration. The console's deltas are in the task frame's axes; the
//! loop turns them into each arm's base frame (`[task_frame]`) before the reference.
//!
//! The caller owns time and the arms: it passes the tick's inputs
//! ([`patient_core::tick_inputs::TickInputs`]: `now`, the packets and surgeon requests that
//! arrived since the last tick, the recognizer's and the predictor's newest outputs) and a way
//! to read the arms' measured poses (asked for only when a reset re-anchors the reference or
//! Long-Term Recovery ends, so the harness does not pay forward kinematics every tick). The
//! tick applies the inputs in one order (requests, context, horizons, a plan made off the
//! control thread), lets a surgeon request id act once, and writes the
//! measured poses it read back into the inputs: the inputs are then the `/patient/tick`
//! record. `crate::runtime` drives it for the live node, resim and the harness.

use patient_core::controller::{RecoveryController, StepOutput};
use patient_core::predictor::LongTermPlanner;
use patient_core::tick_inputs::{PlanRequest, RequestKind, SurgeonRequest, TickInputs};
use patient_primitives::safe_state::{SafeStateJudge, SafeStateReport};
use patient_robot::arm::CartesianReference;
use serde::Serialize;
use teleop_protocol::frame::TaskFrame;
use teleop_protocol::pose::ArmPose;
use teleop_protocol::wire::Mode;
use teleop_protocol::wire::ARM_COUNT;

use crate::config::PatientConfig;

/// What one tick produced.
#[derive(Debug)]
pub struct TickOutput {
    /// The controller's output (mode, executed command, transitions, anchors, faults).
    pub step: StepOutput,
    /// Each arm's setpoint for the PD loop until the next tick, arm base frame.
    pub setpoints: [ArmPose; ARM_COUNT],
    /// The measured poses the reference was re-anchored at, when a reset was honoured.
    pub reanchored_at: Option<[ArmPose; ARM_COUNT]>,
    /// The measured poses the tick read (to re-anchor, or to check the safe state when
    /// Long-Term Recovery ended): what a recording keeps so that resim reads the same.
    pub measured: Option<[ArmPose; ARM_COUNT]>,
    /// The safe state checked from the measured poses, when Long-Term Recovery ended.
    pub safe_state: Option<SafeStateReport>,
    /// The surgeon requests of the inputs that acted (first time their id was seen); the
    /// others were repeats, dropped and counted ([`RequestCounters::repeated`]).
    pub requests_taken: Vec<SurgeonRequest>,
}

/// The surgeon requests the loop was handed.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct RequestCounters {
    /// Reset requests received, repeats included.
    pub resets_received: u64,
    /// Abort requests received, repeats included.
    pub aborts_received: u64,
    /// Requests whose id had acted before (a console's retries), ignored.
    pub repeated: u64,
}

/// The request ids (reset or abort) that reached the loop lately. A console re-sends a
/// request with the same id until the patient acknowledges it
/// (`master_console::requests`), so an id acts at most once: a retry that comes late
/// cannot release a later E-Stop. The console's ids start at a random base per run.
#[derive(Clone, Debug, Default)]
struct RecentRequestIds {
    ring: [Option<SurgeonRequest>; Self::KEPT],
    next: usize,
}

impl RecentRequestIds {
    /// Ids remembered, per kind together: far more than the retries in flight at once.
    const KEPT: usize = 32;

    /// Whether `r` (its id and kind) is new; remembers it.
    fn first_time(&mut self, r: SurgeonRequest) -> bool {
        if self.ring.contains(&Some(r)) {
            return false;
        }
        self.ring[self.next] = Some(r);
        self.next = (self.next + 1) % Self::KEPT;
        true
    }
}

/// The controller and the Cartesian references of both arms, advanced one control period
/// per [`PatientLoop::tick`].
pub struct PatientLoop {
    controller: RecoveryController,
    references: [CartesianReference; ARM_COUNT],
    /// Turns the console's task-frame deltas into each base frame's axes.
    task_frame: TaskFrame,
    period_ns: u64,
    /// `None` until the first tick, which advances the reference by one period.
    last_tick_ns: Option<u64>,
    /// The safe-state checker, fed the executed poses (`patient_primitives::safe_state`).
    judge: SafeStateJudge,
    last_safe_state: Option<SafeStateReport>,
    /// A safe-state episode to begin after the tick at this time, for a method that never
    /// enters Long-Term Recovery ([`PatientLoop::begin_safe_state_episode_at`]).
    episode_due_ns: Option<u64>,
    recent_requests: RecentRequestIds,
    request_counters: RequestCounters,
}

impl PatientLoop {
    /// The loop a configuration describes, with both references at the arms' `home` poses.
    pub fn new(cfg: &PatientConfig, session_id: u32, home: [ArmPose; ARM_COUNT]) -> Self {
        let site = crate::long_term::Site::new(cfg, home);
        Self::with_controller(cfg, crate::build_controller_at(cfg, session_id, &site), home)
    }

    /// [`PatientLoop::new`] with a long-term planner of the caller's.
    pub fn with_planner(
        cfg: &PatientConfig,
        session_id: u32,
        home: [ArmPose; ARM_COUNT],
        long_term: Box<dyn LongTermPlanner>,
    ) -> Self {
        Self::with_controller(cfg, crate::build_controller_with(cfg, session_id, long_term), home)
    }

    fn with_controller(cfg: &PatientConfig, controller: RecoveryController, home: [ArmPose; ARM_COUNT]) -> Self {
        let task_frame = cfg.task_frame.task_frame();
        Self {
            controller,
            references: std::array::from_fn(|a| CartesianReference::new(cfg.robot.envelope.clone(), home[a])),
            judge: crate::long_term::judge(cfg, task_frame.to_task(&home)),
            task_frame,
            period_ns: cfg.control_period_us * 1000,
            last_tick_ns: None,
            last_safe_state: None,
            episode_due_ns: None,
            recent_requests: RecentRequestIds::default(),
            request_counters: RequestCounters::default(),
        }
    }

    /// Starts the controller at `now_ns`; the first tick then advances the reference by one
    /// control period.
    pub fn start(&mut self, now_ns: u64) {
        self.controller.start(now_ns);
        self.last_tick_ns = None;
    }

    /// One control iteration with `inputs` (module docs). Reads the arms' measured poses
    /// through `measured` only when it needs them and `inputs.measured` holds none; the poses
    /// it used are left in `inputs.measured`, so that `inputs` is the iteration's record.
    pub fn tick(&mut self, inputs: &mut TickInputs, measured: impl FnOnce() -> [ArmPose; ARM_COUNT]) -> TickOutput {
        let requests_taken = self.take_requests(&inputs.requests);
        if let Some(ctx) = inputs.motion_context {
            self.controller.set_motion_context(ctx);
        }
        for h in &inputs.horizons {
            self.controller.offer_horizon(h.clone());
        }
        if let Some(plan) = inputs.plan.as_mut() {
            self.controller.deliver_plan(plan);
        }
        let now_ns = inputs.now_ns;
        let step = self.controller.step(now_ns, &mut inputs.packets);
        let entered = |m: Mode| step.transitions.iter().any(|t| t.to == m);
        let left_long_term = step.transitions.iter().any(|t| t.from == Mode::LongTermRecovery);
        if entered(Mode::LongTermRecovery) {
            // The plan starts where the arms are: what short-term recovery commanded beyond the
            // speed limits (the target ahead of the setpoint) is dropped.
            for r in &mut self.references {
                r.hold_at_setpoint();
            }
            let mps = self.controller.motion_context().latest().map(|c| c.arms.map(|a| a.mp));
            self.judge.begin(mps, self.clamps());
        }
        let given = inputs.measured.take();
        let measured_now = (step.reanchor || left_long_term).then(|| given.unwrap_or_else(measured));
        inputs.measured = measured_now;
        let reanchored_at = step.reanchor.then_some(measured_now).flatten();
        if let Some(m) = &reanchored_at {
            for (r, p) in self.references.iter_mut().zip(m) {
                r.reanchor(p);
            }
        }
        let safe_state = match (left_long_term, measured_now) {
            (true, Some(m)) => Some(self.judge.check(&self.task_frame.to_task(&m), self.clamps())),
            _ => None,
        };
        if safe_state.is_some() {
            self.last_safe_state = safe_state;
        }
        let setpoints = self.advance_references(now_ns, &step);
        if self.episode_due_ns.is_some_and(|t| now_ns >= t) {
            self.episode_due_ns = None;
            self.begin_safe_state_episode();
        }
        TickOutput { step, setpoints, reanchored_at, measured: measured_now, safe_state, requests_taken }
    }

    /// The surgeon's requests: each id acts once per kind (a console's retries are counted
    /// and dropped); a reset or an abort that acts is handed to the controller.
    fn take_requests(&mut self, requests: &[SurgeonRequest]) -> Vec<SurgeonRequest> {
        let mut taken = Vec::new();
        for r in requests {
            match r.kind {
                RequestKind::Reset => self.request_counters.resets_received += 1,
                RequestKind::Abort => self.request_counters.aborts_received += 1,
            }
            if !self.recent_requests.first_time(*r) {
                self.request_counters.repeated += 1;
                continue;
            }
            match r.kind {
                RequestKind::Reset => self.controller.request_reset(),
                RequestKind::Abort => self.controller.request_abort(),
            }
            taken.push(*r);
        }
        taken
    }

    /// Applies the step's command to the references (task frame into each base frame) and
    /// advances their setpoints by the time since the last tick; tells the planner and the
    /// judge what was executed.
    fn advance_references(&mut self, now_ns: u64, step: &StepOutput) -> [ArmPose; ARM_COUNT] {
        let dt_ns = self.last_tick_ns.map_or(self.period_ns, |last| now_ns.saturating_sub(last));
        let dt_s = dt_ns as f64 / 1e9;
        self.last_tick_ns = Some(now_ns);
        let setpoints = std::array::from_fn(|a| {
            self.references[a].apply(&self.task_frame.arms[a].delta_to_base(&step.delta.arms[a]));
            self.references[a].advance(dt_s)
        });
        let executed = self.task_frame.to_task(&setpoints);
        self.controller.observe_executed(now_ns, &executed);
        self.judge.observe(&executed);
        setpoints
    }

    /// The long-term plan the controller asked for at `T_max`, to be made off the control
    /// thread and handed back as the `plan` of a later tick's inputs.
    pub fn take_plan_job(&mut self) -> Option<PlanRequest> {
        self.controller.take_plan_job()
    }

    /// The surgeon requests handed to the loop so far.
    pub fn request_counters(&self) -> RequestCounters {
        self.request_counters
    }

    /// The envelope's clamps of both arms so far.
    pub fn clamps(&self) -> u64 {
        self.references.iter().map(|r| r.clamps()).sum()
    }

    /// The safe state checked when Long-Term Recovery last ended.
    pub fn last_safe_state(&self) -> Option<SafeStateReport> {
        self.last_safe_state
    }

    /// Begins a safe-state episode at the end of the first tick at or after `at_ns`, as
    /// entering Long-Term Recovery does, with the MPs recognized then: for a method that never
    /// enters it (the harness's Kalman-only runs), so that its end state is judged as the
    /// planners' are.
    pub fn begin_safe_state_episode_at(&mut self, at_ns: u64) {
        self.episode_due_ns = Some(at_ns);
    }

    /// Whether the safe-state judge's episode has begun and not been checked yet.
    pub fn safe_state_episode_open(&self) -> bool {
        self.judge.episode_open()
    }

    /// Begins a safe-state episode now, as entering Long-Term Recovery does, with the
    /// recognized MPs now.
    fn begin_safe_state_episode(&mut self) {
        let mps = self.controller.motion_context().latest().map(|c| c.arms.map(|a| a.mp));
        let clamps = self.clamps();
        self.judge.begin(mps, clamps);
    }

    /// Checks the safe state now at the `measured` poses (base frames) and ends the episode.
    pub fn check_safe_state(&mut self, measured: &[ArmPose; ARM_COUNT]) -> SafeStateReport {
        let clamps = self.clamps();
        self.judge.check(&self.task_frame.to_task(measured), clamps)
    }

    /// The task frame the console's deltas are in (`[task_frame]`).
    pub fn task_frame(&self) -> &TaskFrame {
        &self.task_frame
    }

    pub fn controller(&self) -> &RecoveryController {
        &self.controller
    }

    /// The Cartesian references (targets and setpoints) of both arms.
    pub fn references(&self) -> &[CartesianReference; ARM_COUNT] {
        &self.references
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use patient_core::controller::ReceivedCommand;
    use teleop_protocol::pose::BimanualDelta;
    use teleop_protocol::wire::Mode;

    const MS: u64 = 1_000_000;

    fn pkt(seq: u64, recv_ns: u64, dx: f64) -> ReceivedCommand {
        let mut delta = BimanualDelta::zero();
        delta.arms[0].delta_position_m.x = dx;
        ReceivedCommand::engaged(1, seq, recv_ns, delta)
    }

    fn reset(request_id: u32) -> SurgeonRequest {
        SurgeonRequest { request_id, kind: RequestKind::Reset }
    }

    /// Ticks without packets from `t` until E-Stop; returns the time.
    fn silence_to_estop(p: &mut PatientLoop, mut t: u64, home: [ArmPose; ARM_COUNT]) -> u64 {
        while p.controller().mode() != Mode::EStop && t < 10_000 * MS {
            t += MS;
            p.tick(&mut TickInputs::at(t), || home);
        }
        assert_eq!(p.controller().mode(), Mode::EStop);
        t
    }

    /// The default loop after one packet and the silence that latches E-Stop: the loop, the
    /// arms' poses and the time.
    fn latched_in_estop() -> (PatientLoop, [ArmPose; ARM_COUNT], u64) {
        let home = [ArmPose::identity(); ARM_COUNT];
        let mut p = PatientLoop::new(&PatientConfig::default(), 1, home);
        p.start(0);
        p.tick(&mut TickInputs { packets: vec![pkt(0, 0, 0.0)], ..TickInputs::at(0) }, || home);
        let t = silence_to_estop(&mut p, 0, home);
        (p, home, t)
    }

    #[test]
    fn setpoints_follow_commands_and_a_reset_reanchors_at_the_measured_pose() {
        let cfg = PatientConfig::default();
        let home = [ArmPose::identity(); ARM_COUNT];
        let mut p = PatientLoop::new(&cfg, 1, home);
        p.start(0);
        let mut asked = 0;
        for k in 0..200u64 {
            let mut inputs = TickInputs { packets: vec![pkt(k, k * MS, 1e-5)], ..TickInputs::at(k * MS) };
            let out = p.tick(&mut inputs, || {
                asked += 1;
                home
            });
            assert!(out.reanchored_at.is_none() && inputs.measured.is_none());
        }
        assert_eq!(asked, 0, "measured poses are read only to re-anchor");
        let x = p.references()[0].setpoint().position_m.x;
        assert!((x - 200.0 * 1e-5).abs() < 1e-4, "setpoint x {x} follows 200 × 10 µm");
        // Silence past T_max: Long-Term Recovery, then E-Stop; a reset re-anchors.
        let t = silence_to_estop(&mut p, 200 * MS, home);
        let mut moved = home;
        moved[1].position_m.z = -0.01;
        let mut inputs = TickInputs { requests: vec![reset(4)], ..TickInputs::at(t + MS) };
        let out = p.tick(&mut inputs, || moved);
        assert_eq!(out.reanchored_at, Some(moved));
        assert_eq!(inputs.measured, Some(moved), "the inputs keep the poses read, for the record");
        assert_eq!(p.references()[1].target().position_m.z, -0.01);
    }

    #[test]
    fn a_scheduled_safe_state_episode_begins_at_the_first_tick_at_or_after_its_time() {
        // T_max after an outage that starts between two ticks is itself off the tick grid
        // (a 30 Hz frame): the episode must still begin, at the next tick.
        let home = [ArmPose::identity(); ARM_COUNT];
        let mut p = PatientLoop::new(&PatientConfig::default(), 1, home);
        p.start(0);
        p.begin_safe_state_episode_at(MS + MS / 2);
        p.tick(&mut TickInputs::at(MS), || home);
        assert!(!p.safe_state_episode_open(), "not yet at 1 ms");
        p.tick(&mut TickInputs::at(2 * MS), || home);
        assert!(p.safe_state_episode_open(), "begun at the tick after 1.5 ms");
        p.check_safe_state(&home);
        assert!(!p.safe_state_episode_open(), "checked: closed");
    }

    #[test]
    fn measured_poses_in_the_inputs_are_used_instead_of_reading_the_robot() {
        let (mut p, home, t) = latched_in_estop();
        let mut recorded = home;
        recorded[0].position_m.y = 0.02;
        let mut inputs = TickInputs { requests: vec![reset(1)], measured: Some(recorded), ..TickInputs::at(t + MS) };
        let out = p.tick(&mut inputs, || panic!("the robot is not read when the inputs hold its poses"));
        assert_eq!(out.reanchored_at, Some(recorded));
    }

    #[test]
    fn a_request_id_acts_once_per_kind() {
        let (mut p, home, t) = latched_in_estop();
        // A retry of reset 7 in the same tick is a repeat; abort 7 is another request.
        let abort7 = SurgeonRequest { request_id: 7, kind: RequestKind::Abort };
        let mut inputs = TickInputs { requests: vec![reset(7), reset(7), abort7], ..TickInputs::at(t + MS) };
        let out = p.tick(&mut inputs, || home);
        assert_eq!(out.requests_taken, vec![reset(7), abort7]);
        assert_eq!(p.controller().mode(), Mode::Teleoperation, "reset 7 acted");
        // A late retry of reset 7 cannot release a later E-Stop; reset 8 does.
        p.tick(&mut TickInputs { packets: vec![pkt(1, t + 2 * MS, 0.0)], ..TickInputs::at(t + 2 * MS) }, || home);
        let t = silence_to_estop(&mut p, t + 2 * MS, home);
        let out = p.tick(&mut TickInputs { requests: vec![reset(7)], ..TickInputs::at(t + MS) }, || home);
        assert!(out.requests_taken.is_empty());
        assert_eq!(p.controller().mode(), Mode::EStop, "the late retry left the E-Stop latched");
        p.tick(&mut TickInputs { requests: vec![reset(8)], ..TickInputs::at(t + 2 * MS) }, || home);
        assert_eq!(p.controller().mode(), Mode::Teleoperation);
        let c = p.request_counters();
        assert_eq!((c.resets_received, c.aborts_received, c.repeated), (4, 1, 2));
        // After KEPT other ids, the oldest is forgotten (ids are never reused that soon).
        let mut ids = RecentRequestIds::default();
        assert!(ids.first_time(reset(7)));
        for id in 100..100 + RecentRequestIds::KEPT as u32 {
            assert!(ids.first_time(reset(id)));
        }
        assert!(ids.first_time(reset(7)));
    }

    #[test]
    fn a_plan_that_comes_after_the_surgeon_aborted_is_dropped_and_counted() {
        let cfg = PatientConfig::default();
        let home = [ArmPose::identity(); ARM_COUNT];
        let mut p = PatientLoop::new(&cfg, 1, home);
        p.start(0);
        p.tick(&mut TickInputs { packets: vec![pkt(0, 0, 0.0)], ..TickInputs::at(0) }, || home);
        let mut t = 0;
        while p.controller().mode() != Mode::LongTermRecovery {
            t += MS;
            p.tick(&mut TickInputs::at(t), || home);
        }
        let request = p.take_plan_job().expect("the primitives planner asks for its plan at T_max");
        assert!(p.take_plan_job().is_none(), "one request per episode");
        let abort = SurgeonRequest { request_id: 5, kind: RequestKind::Abort };
        p.tick(&mut TickInputs { requests: vec![abort], ..TickInputs::at(t + MS) }, || home);
        assert_eq!(p.controller().mode(), Mode::EStop);
        let mut inputs = TickInputs { plan: Some(request.make()), ..TickInputs::at(t + 2 * MS) };
        let out = p.tick(&mut inputs, || home);
        assert_eq!(out.step.mode, Mode::EStop, "a late plan does not move the arms");
        let c = p.controller().counters();
        assert_eq!((c.plans_deferred, c.plans_adopted, c.plans_stale), (1, 0, 1));
        assert!(inputs.plan.is_some_and(|d| !d.has_outcome()), "the record keeps the id, the plan was taken");
    }
}
