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
use patient_robot::arm::CartesianReference;
use teleop_protocol::frame::TaskFrame;
use teleop_protocol::pose::ArmPose;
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
}

impl PatientLoop {
    /// The loop a configuration describes, with both references at the arms' `home` poses.
    pub fn new(cfg: &PatientConfig, session_id: u32, home: [ArmPose; ARM_COUNT]) -> Self {
        Self {
            controller: crate::build_controller(cfg, session_id),
            references: std::array::from_fn(|a| CartesianReference::new(cfg.robot.envelope.clone(), home[a])),
            task_frame: cfg.task_frame.task_frame(),
            period_ns: cfg.control_period_us * 1000,
            last_tick_ns: None,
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
        let reanchored_at = step.reanchor.then(|| {
            let m = measured();
            for (r, p) in self.references.iter_mut().zip(&m) {
                r.reanchor(p);
            }
            m
        });
        let dt_ns = self.last_tick_ns.map_or(self.period_ns, |last| now_ns.saturating_sub(last));
        let dt_s = dt_ns as f64 / 1e9;
        self.last_tick_ns = Some(now_ns);
        let setpoints = std::array::from_fn(|a| {
            self.references[a].apply(&self.task_frame.arms[a].delta_to_base(&step.delta.arms[a]));
            self.references[a].advance(dt_s)
        });
        TickOutput { step, setpoints, reanchored_at }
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
