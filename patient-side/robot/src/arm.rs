//! The simulated arm: joint-space PD control at 1 kHz on simple joint dynamics, fed through
//! the PSM's inverse kinematics, and the safety envelope every Cartesian command passes.
//!
//! Joint model: each joint is a unit-inertia double integrator with viscous damping; the PD
//! law `τ = K_p (q_des − q) + K_d (q̇_des − q̇)` (gains from a bandwidth and critical
//! damping) is clamped to the effort limit, velocities to the velocity limits and positions
//! to the position limits. This is deliberately simple: it gives the executed path the lag
//! and limits of a real arm without claiming the PSM's real dynamics.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use teleop_protocol::pose::{ArmDelta, ArmPose};

use crate::psm::{forward_pose, inverse, IkOptions, JointLimits, ARM_JOINTS, DH_JOINTS};

/// Robot settings (`[robot]` in the patient config).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RobotConfig {
    /// PD loop period, microseconds (1000 = 1 kHz).
    pub pd_period_us: u64,
    /// Closed-loop bandwidth of the joint PD controller, Hz.
    pub pd_bandwidth_hz: f64,
    /// Viscous damping of the joint model, 1/s.
    pub joint_damping_per_s: f64,
    /// Initial joints of both arms (6 DH joints + jaw).
    pub home_joints: [f64; ARM_JOINTS],
    pub limits: JointLimits,
    pub envelope: EnvelopeConfig,
}

impl Default for RobotConfig {
    fn default() -> Self {
        Self {
            pd_period_us: 1000,
            pd_bandwidth_hz: 20.0,
            joint_damping_per_s: 1.0,
            home_joints: [0.0, 0.0, 0.12, 0.0, 0.0, 0.0, 0.4],
            limits: JointLimits::default(),
            envelope: EnvelopeConfig::default(),
        }
    }
}

/// Safety envelope on the Cartesian reference (`[robot.envelope]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnvelopeConfig {
    /// Half extent of the workspace box around the home tool position, metres.
    pub workspace_half_extent_m: [f64; 3],
    /// Largest setpoint speed, m/s.
    pub max_speed_m_s: f64,
    /// Largest setpoint angular speed, rad/s.
    pub max_angular_speed_rad_s: f64,
    /// Gripper range, radians.
    pub gripper_min_rad: f64,
    pub gripper_max_rad: f64,
    /// Largest gripper speed, rad/s.
    pub max_gripper_speed_rad_s: f64,
}

impl EnvelopeConfig {
    /// Whether `pose` is finite, inside the box around `centre_m` and in the gripper range.
    pub fn contains(&self, centre_m: &Vector3<f64>, pose: &ArmPose) -> bool {
        let inside = (0..3).all(|i| (pose.position_m[i] - centre_m[i]).abs() <= self.workspace_half_extent_m[i]);
        pose.is_finite() && inside && (self.gripper_min_rad..=self.gripper_max_rad).contains(&pose.gripper_rad)
    }
}

impl Default for EnvelopeConfig {
    fn default() -> Self {
        Self {
            workspace_half_extent_m: [0.08, 0.08, 0.06],
            max_speed_m_s: 0.3,
            max_angular_speed_rad_s: 4.0,
            gripper_min_rad: 0.0,
            gripper_max_rad: 1.5,
            max_gripper_speed_rad_s: 8.0,
        }
    }
}

/// A workspace clamp is counted ([`CartesianReference::workspace_clamps`]) when it moves the
/// command by more than this, metres or radians: the clamp always applies, but a pose on the
/// box's face whose step rounds to 10⁻¹⁵ m past it (the task-to-base rotation of a zero
/// velocity) is rounding, not the envelope changing what was commanded. A picometre is far
/// below anything physical and far above the rounding of poses of a few decimetres.
pub const CLAMP_COUNT_TOLERANCE: f64 = 1e-12;

/// Integrates commanded deltas into a reference pose and moves a setpoint towards it within
/// the envelope. The setpoint is what the robot receives: always finite, inside the
/// workspace box and gripper range, and never faster than the speed limits.
#[derive(Clone, Debug)]
pub struct CartesianReference {
    cfg: EnvelopeConfig,
    centre_m: Vector3<f64>,
    target: ArmPose,
    setpoint: ArmPose,
    /// Deltas that were not finite and were ignored.
    pub rejected_non_finite: u64,
    /// Targets the workspace box or the gripper range clamped.
    pub workspace_clamps: u64,
    /// Setpoint steps the speed limits cut short, per limit: linear, angular, gripper.
    pub speed_clamps: [u64; 3],
}

impl CartesianReference {
    pub fn new(cfg: EnvelopeConfig, home: ArmPose) -> Self {
        Self {
            centre_m: home.position_m,
            target: home,
            setpoint: home,
            cfg,
            rejected_non_finite: 0,
            workspace_clamps: 0,
            speed_clamps: [0; 3],
        }
    }

    fn clamp(&self, mut p: ArmPose) -> ArmPose {
        for i in 0..3 {
            let h = self.cfg.workspace_half_extent_m[i];
            p.position_m[i] = p.position_m[i].clamp(self.centre_m[i] - h, self.centre_m[i] + h);
        }
        p.gripper_rad = p.gripper_rad.clamp(self.cfg.gripper_min_rad, self.cfg.gripper_max_rad);
        p
    }

    /// Adds a commanded delta to the reference (clamped to the workspace and gripper range).
    pub fn apply(&mut self, d: &ArmDelta) {
        if !d.is_finite() {
            self.rejected_non_finite += 1;
            return;
        }
        let wanted = self.target.apply(d);
        self.target = self.clamp(wanted);
        let moved_m = (self.target.position_m - wanted.position_m).amax();
        let moved_rad = (self.target.gripper_rad - wanted.gripper_rad).abs();
        if moved_m > CLAMP_COUNT_TOLERANCE || moved_rad > CLAMP_COUNT_TOLERANCE {
            self.workspace_clamps += 1;
        }
    }

    /// Every time the envelope changed what was commanded (workspace and speed clamps).
    pub fn clamps(&self) -> u64 {
        self.workspace_clamps + self.speed_clamps.iter().sum::<u64>()
    }

    /// Whether `pose` (arm base frame) is inside the workspace box and the gripper range.
    pub fn contains(&self, pose: &ArmPose) -> bool {
        self.cfg.contains(&self.centre_m, pose)
    }

    /// Drops what the target is ahead of the setpoint (commands faster than the speed limits
    /// let through): the target becomes the setpoint, where the arm is going now.
    pub fn hold_at_setpoint(&mut self) {
        self.target = self.setpoint;
    }

    /// Sets reference and setpoint to `measured` (reset: the arm must not jump).
    pub fn reanchor(&mut self, measured: &ArmPose) {
        if measured.is_finite() {
            self.target = self.clamp(*measured);
            self.setpoint = self.target;
        }
    }

    /// Moves the setpoint towards the reference for `dt_s` and returns it.
    pub fn advance(&mut self, dt_s: f64) -> ArmPose {
        let dp = self.target.position_m - self.setpoint.position_m;
        let max_dp = self.cfg.max_speed_m_s * dt_s;
        let n = dp.norm();
        self.setpoint.position_m += if n > max_dp && n > 0.0 { dp * (max_dp / n) } else { dp };
        let angle = self.setpoint.orientation.angle_to(&self.target.orientation);
        let max_angle = self.cfg.max_angular_speed_rad_s * dt_s;
        let max_dg = self.cfg.max_gripper_speed_rad_s * dt_s;
        let dg = self.target.gripper_rad - self.setpoint.gripper_rad;
        for (limit, over) in [n > max_dp, angle > max_angle, dg.abs() > max_dg].into_iter().enumerate() {
            self.speed_clamps[limit] += u64::from(over);
        }
        self.setpoint.orientation = if angle > max_angle && angle > 0.0 {
            self.setpoint.orientation.slerp(&self.target.orientation, max_angle / angle)
        } else {
            self.target.orientation
        };
        self.setpoint.gripper_rad += dg.clamp(-max_dg, max_dg);
        self.setpoint
    }

    pub fn target(&self) -> &ArmPose {
        &self.target
    }

    pub fn setpoint(&self) -> &ArmPose {
        &self.setpoint
    }
}

/// One simulated PSM: IK from the Cartesian setpoint, joint PD, joint dynamics.
#[derive(Clone, Debug)]
pub struct SimulatedArm {
    cfg: RobotConfig,
    q: [f64; ARM_JOINTS],
    qd: [f64; ARM_JOINTS],
    q_des: [f64; ARM_JOINTS],
    q_des_prev: Option<[f64; ARM_JOINTS]>,
    ik: IkOptions,
    /// Largest IK residual seen, metres (an unreachable setpoint shows up here).
    pub max_ik_error_m: f64,
}

impl SimulatedArm {
    pub fn new(cfg: RobotConfig) -> Self {
        let mut q = cfg.home_joints;
        cfg.limits.clamp(&mut q);
        Self {
            q,
            qd: [0.0; ARM_JOINTS],
            q_des: q,
            q_des_prev: None,
            ik: IkOptions::default(),
            max_ik_error_m: 0.0,
            cfg,
        }
    }

    /// Puts the arm at rest at `pose` (inverse kinematics from the current joints), as if it
    /// had been driven there before the session; returns the IK residual, metres (an
    /// unreachable or non-finite pose leaves the arm where it is and returns infinity).
    pub fn place_at(&mut self, pose: &ArmPose) -> f64 {
        if !pose.is_finite() {
            return f64::INFINITY;
        }
        let (q, error_m) = self.joints_for(pose, &self.q);
        if !error_m.is_finite() {
            return f64::INFINITY;
        }
        self.q = q;
        self.q_des = q;
        self.qd = [0.0; ARM_JOINTS];
        self.q_des_prev = None;
        error_m
    }

    /// The joints (within limits) that put the tool at `pose`, by IK from `start`, and the IK
    /// residual, metres. `pose` must be finite.
    fn joints_for(&self, pose: &ArmPose, start: &[f64; ARM_JOINTS]) -> ([f64; ARM_JOINTS], f64) {
        let target = Isometry3::from_parts(
            Translation3::from(pose.position_m),
            UnitQuaternion::new_normalize(pose.orientation.into_inner()),
        );
        let mut q0 = [0.0; DH_JOINTS];
        q0.copy_from_slice(&start[..DH_JOINTS]);
        let sol = inverse(&target, &q0, &self.cfg.limits, &self.ik);
        let mut q = *start;
        q[..DH_JOINTS].copy_from_slice(&sol.q);
        q[6] = pose.gripper_rad;
        self.cfg.limits.clamp(&mut q);
        (q, sol.position_error_m)
    }

    /// Measured tool pose (forward kinematics of the joint state).
    pub fn measured(&self) -> ArmPose {
        forward_pose(&self.q)
    }

    pub fn joints(&self) -> &[f64; ARM_JOINTS] {
        &self.q
    }

    /// One PD period towards the Cartesian `setpoint`.
    pub fn step(&mut self, setpoint: &ArmPose, dt_s: f64) {
        if setpoint.is_finite() {
            let (q, error_m) = self.joints_for(setpoint, &self.q_des);
            self.max_ik_error_m = self.max_ik_error_m.max(error_m);
            self.q_des = q;
        }
        let qd_des = match self.q_des_prev {
            Some(prev) if dt_s > 0.0 => std::array::from_fn(|i| (self.q_des[i] - prev[i]) / dt_s),
            _ => [0.0; ARM_JOINTS],
        };
        self.q_des_prev = Some(self.q_des);
        let w = 2.0 * std::f64::consts::PI * self.cfg.pd_bandwidth_hz;
        let (kp, kd) = (w * w, 2.0 * w);
        let l = &self.cfg.limits;
        for i in 0..ARM_JOINTS {
            let tau = (kp * (self.q_des[i] - self.q[i]) + kd * (qd_des[i] - self.qd[i]))
                .clamp(-l.effort_max[i], l.effort_max[i]);
            let qdd = tau - self.cfg.joint_damping_per_s * self.qd[i];
            self.qd[i] = (self.qd[i] + qdd * dt_s).clamp(-l.velocity_max[i], l.velocity_max[i]);
            self.q[i] += self.qd[i] * dt_s;
            if self.q[i] < l.position_min[i] || self.q[i] > l.position_max[i] {
                self.q[i] = self.q[i].clamp(l.position_min[i], l.position_max[i]);
                self.qd[i] = 0.0;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn placing_the_arm_puts_its_tool_at_the_pose() {
        let mut arm = SimulatedArm::new(RobotConfig::default());
        let mut target = arm.measured();
        target.position_m += Vector3::new(0.01, -0.005, 0.008);
        target.orientation = UnitQuaternion::from_euler_angles(0.0, 0.0, 0.4) * target.orientation;
        target.gripper_rad = 0.7;
        let residual = arm.place_at(&target);
        let m = arm.measured();
        assert!(residual < 1e-6, "IK residual {residual}");
        assert!((m.position_m - target.position_m).norm() < 1e-6);
        assert!(m.orientation.angle_to(&target.orientation) < 1e-4);
        assert!((m.gripper_rad - 0.7).abs() < 1e-12);
        let mut bad = target;
        bad.position_m.x = f64::NAN;
        assert_eq!(arm.place_at(&bad), f64::INFINITY);
        assert!((arm.measured().position_m - target.position_m).norm() < 1e-6, "a bad pose leaves it");
    }

    #[test]
    fn arm_tracks_a_moving_setpoint_within_a_millimetre() {
        let cfg = RobotConfig::default();
        let mut arm = SimulatedArm::new(cfg.clone());
        let home = arm.measured();
        let mut reference = CartesianReference::new(cfg.envelope.clone(), home);
        let dt = 1e-3;
        let mut worst: f64 = 0.0;
        for k in 0..2000 {
            // 2 cm/s along x for 1 s, then hold.
            if k < 1000 {
                let mut d = ArmDelta::zero();
                d.delta_position_m.x = 0.02 * dt;
                reference.apply(&d);
            }
            let sp = reference.advance(dt);
            arm.step(&sp, dt);
            if k > 50 {
                worst = worst.max((arm.measured().position_m - sp.position_m).norm());
            }
        }
        assert!(worst < 1e-3, "tracking error {worst}");
        let moved = arm.measured().position_m - home.position_m;
        assert!((moved.x - 0.02).abs() < 2e-4, "{moved:?}");
    }

    #[test]
    fn a_step_past_the_box_by_rounding_is_clamped_but_not_counted() {
        let cfg = EnvelopeConfig::default();
        let home = ArmPose::identity();
        let mut r = CartesianReference::new(cfg.clone(), home);
        let mut d = ArmDelta::zero();
        d.delta_position_m.x = cfg.workspace_half_extent_m[0] + 1e-3;
        r.apply(&d);
        assert_eq!((r.workspace_clamps, r.target().position_m.x), (1, cfg.workspace_half_extent_m[0]));
        // On the face now: 3e-15 m further out is clamped back, and is rounding, not a clamp.
        d.delta_position_m.x = 3e-15;
        r.apply(&d);
        assert_eq!((r.workspace_clamps, r.target().position_m.x), (1, cfg.workspace_half_extent_m[0]));
        // A micrometre further out is the envelope changing a command.
        d.delta_position_m.x = 1e-6;
        r.apply(&d);
        assert_eq!(r.workspace_clamps, 2);
    }

    #[test]
    fn envelope_bounds_jumps_workspace_gripper_and_nan() {
        let cfg = EnvelopeConfig::default();
        let home = ArmPose {
            position_m: Vector3::new(0.0, 0.0, -0.1),
            orientation: UnitQuaternion::identity(),
            gripper_rad: 0.5,
        };
        let mut r = CartesianReference::new(cfg.clone(), home);
        let mut d = ArmDelta::zero();
        d.delta_position_m = Vector3::new(1.0, 0.0, 0.0); // 1 m jump
        d.delta_gripper_rad = 10.0;
        r.apply(&d);
        assert!((r.target().position_m.x - 0.08).abs() < 1e-12, "clamped to the box");
        assert_eq!(r.target().gripper_rad, cfg.gripper_max_rad);
        let sp = r.advance(1e-3);
        assert!((sp.position_m - home.position_m).norm() <= cfg.max_speed_m_s * 1e-3 + 1e-12, "speed limited");
        let mut nan = ArmDelta::zero();
        nan.delta_position_m.y = f64::NAN;
        r.apply(&nan);
        assert_eq!(r.rejected_non_finite, 1);
        assert!(r.advance(1e-3).is_finite());
    }
}
