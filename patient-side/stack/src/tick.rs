//! One control iteration of the patient side, the same for the live node (its 1 kHz thread)
//! and the virtual-time harness (its counter): the recovery controller's step, re-anchoring
//! after a reset, the Cartesian reference with its envelope, and the setpoint the PD loop
//! tracks until the next iteration. The console's deltas are in the task frame's axes; the
//! loop turns them into each arm's base frame (`[task_frame]`) before the reference.
//!
//! The caller owns time and the arms: it passes `now`, the packets that arrived since the
//! last tick, and a way to read the arms' measured poses (asked for only when a reset
//! re-anchors the reference, so the harness does not pay forward kinematics every tick).

use patient_core::context::MotionContext;
use patient_core::controller::{ReceivedCommand, RecoveryController, StepOutput};
use patient_core::predictor::LongTermPlanner;
use patient_primitives::safe_state::{SafeStateJudge, SafeStateReport};
use patient_robot::arm::CartesianReference;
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
        }
    }

    /// Starts the controller at `now_ns`; the first tick then advances the reference by one
    /// control period.
    pub fn start(&mut self, now_ns: u64) {
        self.controller.start(now_ns);
        self.last_tick_ns = None;
    }

    /// The surgeon asked for a reset; the next tick honours it if the controller is in E-Stop.
    pub fn request_reset(&mut self) {
        self.controller.request_reset();
    }

    /// One control iteration at `now_ns` with the packets that arrived since the last one.
    pub fn tick(
        &mut self,
        now_ns: u64,
        packets: &mut [ReceivedCommand],
        measured: impl FnOnce() -> [ArmPose; ARM_COUNT],
    ) -> TickOutput {
        let step = self.controller.step(now_ns, packets);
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
        let measured_now = (step.reanchor || left_long_term).then(measured);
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
        TickOutput { step, setpoints, reanchored_at, measured: measured_now, safe_state }
    }

    /// The envelope's clamps of both arms so far.
    pub fn clamps(&self) -> u64 {
        self.references.iter().map(|r| r.clamps()).sum()
    }

    /// The safe state checked when Long-Term Recovery last ended.
    pub fn last_safe_state(&self) -> Option<SafeStateReport> {
        self.last_safe_state
    }

    /// Begins a safe-state episode now, as entering Long-Term Recovery does: for a method that
    /// never enters it (the harness's Kalman-only runs), with the recognized MPs now.
    pub fn begin_safe_state_episode(&mut self) {
        let mps = self.controller.motion_context().latest().map(|c| c.arms.map(|a| a.mp));
        let clamps = self.clamps();
        self.judge.begin(mps, clamps);
    }

    /// Checks the safe state now at the `measured` poses (base frames) and ends the episode.
    pub fn check_safe_state(&mut self, measured: &[ArmPose; ARM_COUNT]) -> SafeStateReport {
        let clamps = self.clamps();
        self.judge.check(&self.task_frame.to_task(measured), clamps)
    }

    /// The surgeon aborted the autonomy; the next tick honours it in Long-Term Recovery.
    pub fn request_abort(&mut self) {
        self.controller.request_abort();
    }

    /// Offers a learned predictor's horizon to the controller's short-term predictor.
    pub fn offer_horizon(&mut self, h: patient_core::horizon::Horizon) -> bool {
        self.controller.offer_horizon(h)
    }

    /// Offers the recognizer's newest output to the controller's `MotionContext` slot.
    pub fn set_motion_context(&mut self, ctx: MotionContext) -> bool {
        self.controller.set_motion_context(ctx)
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

    #[test]
    fn setpoints_follow_commands_and_a_reset_reanchors_at_the_measured_pose() {
        let cfg = PatientConfig::default();
        let home = [ArmPose::identity(); ARM_COUNT];
        let mut p = PatientLoop::new(&cfg, 1, home);
        p.start(0);
        let mut asked = 0;
        for k in 0..200u64 {
            let mut pk = vec![pkt(k, k * MS, 1e-5)];
            let out = p.tick(k * MS, &mut pk, || {
                asked += 1;
                home
            });
            assert!(out.reanchored_at.is_none());
        }
        assert_eq!(asked, 0, "measured poses are read only to re-anchor");
        let x = p.references()[0].setpoint().position_m.x;
        assert!((x - 200.0 * 1e-5).abs() < 1e-4, "setpoint x {x} follows 200 × 10 µm");
        // Silence past T_max: Long-Term Recovery, then E-Stop; a reset re-anchors.
        let mut t = 200 * MS;
        while p.controller().mode() != Mode::EStop && t < 10_000 * MS {
            t += MS;
            p.tick(t, &mut [], || home);
        }
        assert_eq!(p.controller().mode(), Mode::EStop);
        let mut moved = home;
        moved[1].position_m.z = -0.01;
        p.request_reset();
        let out = p.tick(t + MS, &mut [], || moved);
        assert_eq!(out.reanchored_at, Some(moved));
        assert_eq!(p.references()[1].target().position_m.z, -0.01);
    }
}
