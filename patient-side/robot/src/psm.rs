//! Kinematics of a dVRK Patient Side Manipulator (PSM) with a large needle driver.
//!
//! Forward kinematics from the dVRK's modified (Craig) DH parameters; each link is
//! `RotX(α_{i−1}) · TransX(a_{i−1}) · RotZ(θ_i) · TransZ(d_i)`:
//!
//! | joint | type      | α      | a      | θ          | d              |
//! |-------|-----------|--------|--------|------------|----------------|
//! | 1 yaw | revolute  | +π/2   | 0      | q1 + π/2   | 0              |
//! | 2 pitch | revolute | −π/2  | 0      | q2 − π/2   | 0              |
//! | 3 insertion | prismatic | +π/2 | 0  | 0          | q3 − l_RCC     |
//! | 4 roll | revolute | 0       | 0      | q4         | l_tool         |
//! | 5 wrist pitch | revolute | −π/2 | 0 | q5 − π/2   | 0              |
//! | 6 wrist yaw | revolute | −π/2 | l_p2y | q6 − π/2  | 0              |
//!
//! with `l_RCC = 0.4318 m`, `l_tool = 0.4162 m`, `l_p2y = 0.0091 m`, followed by the
//! tool-tip offset (rotation to the ISI convention and 0.0102 m to the jaw centre). The base
//! frame is the remote centre of motion (RCM); `base_from_tool` poses are in it. The jaw angle
//! is a seventh, decoupled joint.
//!
//! Inverse kinematics: damped least squares on the 6-D pose error with the geometric Jacobian,
//! warm-started from the previous solution and clamped to the joint limits every iteration,
//! so an unreachable target yields the closest reachable pose rather than an error.

use std::f64::consts::FRAC_PI_2;

use nalgebra::{Isometry3, Matrix6, Translation3, UnitQuaternion, Vector3, Vector6};
use serde::{Deserialize, Serialize};
use teleop_protocol::pose::ArmPose;

pub const L_RCC_M: f64 = 0.4318;
pub const L_TOOL_M: f64 = 0.4162;
pub const L_PITCH_TO_YAW_M: f64 = 0.0091;
pub const L_YAW_TO_TIP_M: f64 = 0.0102;

/// Number of DH joints (the jaw is separate).
pub const DH_JOINTS: usize = 6;
/// Joints of one PSM as the PD loop and the limits see them: the six DH joints, then the jaw.
pub const ARM_JOINTS: usize = DH_JOINTS + 1;

/// Joint limits of one PSM (`[robot.limits]`), close to the dVRK classic PSM's.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct JointLimits {
    /// Lower position limits, rad (prismatic joint 3 in m), joints 1–6 then the jaw.
    pub position_min: [f64; ARM_JOINTS],
    pub position_max: [f64; ARM_JOINTS],
    /// Velocity limits, rad/s (joint 3 in m/s).
    pub velocity_max: [f64; ARM_JOINTS],
    /// Effort limits of the unit-inertia joint model (rad/s², joint 3 m/s²).
    pub effort_max: [f64; ARM_JOINTS],
}

impl Default for JointLimits {
    fn default() -> Self {
        Self {
            position_min: [-1.57, -0.785, 0.0, -3.0, -1.5, -1.5, 0.0],
            position_max: [1.57, 0.785, 0.24, 3.0, 1.5, 1.5, 1.5],
            velocity_max: [1.0, 1.0, 0.2, 8.0, 8.0, 8.0, 8.0],
            effort_max: [200.0, 200.0, 40.0, 800.0, 800.0, 800.0, 800.0],
        }
    }
}

impl JointLimits {
    pub fn clamp(&self, q: &mut [f64; ARM_JOINTS]) {
        for i in 0..ARM_JOINTS {
            q[i] = q[i].clamp(self.position_min[i], self.position_max[i]);
        }
    }
}

/// The constant parts of the chain: `RotX(α_{i−1}) · TransX(a_{i−1})` of each link, and the
/// tool-tip offset. Computed once (the tip rotation needs a matrix-to-quaternion conversion).
struct FixedFrames {
    link: [Isometry3<f64>; DH_JOINTS],
    tip: Isometry3<f64>,
}

fn fixed_frames() -> &'static FixedFrames {
    static FRAMES: std::sync::OnceLock<FixedFrames> = std::sync::OnceLock::new();
    FRAMES.get_or_init(|| {
        let rx = |alpha: f64, a: f64| {
            Isometry3::from_parts(
                Translation3::new(a, 0.0, 0.0),
                UnitQuaternion::from_axis_angle(&Vector3::x_axis(), alpha),
            )
        };
        // [[0,-1,0,0],[0,0,1,l_y2t],[-1,0,0,0]]: columns are the tip axes in the yaw frame.
        let m = nalgebra::Matrix3::new(0.0, -1.0, 0.0, 0.0, 0.0, 1.0, -1.0, 0.0, 0.0);
        let r = UnitQuaternion::from_rotation_matrix(&nalgebra::Rotation3::from_matrix_unchecked(m));
        FixedFrames {
            link: [
                rx(FRAC_PI_2, 0.0),
                rx(-FRAC_PI_2, 0.0),
                rx(FRAC_PI_2, 0.0),
                rx(0.0, 0.0),
                rx(-FRAC_PI_2, 0.0),
                rx(-FRAC_PI_2, L_PITCH_TO_YAW_M),
            ],
            tip: Isometry3::from_parts(Translation3::new(0.0, L_YAW_TO_TIP_M, 0.0), r),
        }
    })
}

/// `RotZ(θ) · TransZ(d)`.
fn rz(theta: f64, d: f64) -> Isometry3<f64> {
    let (s, c) = (0.5 * theta).sin_cos();
    Isometry3::from_parts(
        Translation3::new(0.0, 0.0, d),
        UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(c, 0.0, 0.0, s)),
    )
}

/// `RotZ(θ_i) · TransZ(d_i)` of the six DH joints.
fn joint_frames(q: &[f64]) -> [Isometry3<f64>; DH_JOINTS] {
    [
        rz(q[0] + FRAC_PI_2, 0.0),
        rz(q[1] - FRAC_PI_2, 0.0),
        rz(0.0, q[2] - L_RCC_M),
        rz(q[3], L_TOOL_M),
        rz(q[4] - FRAC_PI_2, 0.0),
        rz(q[5] - FRAC_PI_2, 0.0),
    ]
}

/// `base_from_tool` for DH joints `q` (q[0..6]).
pub fn forward(q: &[f64]) -> Isometry3<f64> {
    let f = fixed_frames();
    let z = joint_frames(q);
    let mut t = Isometry3::identity();
    for i in 0..DH_JOINTS {
        t = t * f.link[i] * z[i];
    }
    t * f.tip
}

/// `base_from_tool` and the geometric Jacobian `[v; ω] = J q̇` (base frame, tip point).
///
/// In modified DH, joint `i` moves about (revolute) or along (prismatic, joint 3) the z axis
/// of frame `i`, which passes through that frame's origin: a revolute column is
/// `[z_i × (p_tip − p_i); z_i]`, the prismatic one `[z_i; 0]`.
pub fn forward_with_jacobian(q: &[f64]) -> (Isometry3<f64>, Matrix6<f64>) {
    let f = fixed_frames();
    let z = joint_frames(q);
    let mut t = Isometry3::identity();
    let mut axes = [(Vector3::zeros(), Vector3::zeros()); DH_JOINTS];
    for i in 0..DH_JOINTS {
        t = t * f.link[i] * z[i];
        axes[i] = (t.rotation * Vector3::z(), t.translation.vector);
    }
    let tip = t * f.tip;
    let p = tip.translation.vector;
    let mut j = Matrix6::zeros();
    for (i, (zi, pi)) in axes.iter().enumerate() {
        let (v, w) = if i == 2 { (*zi, Vector3::zeros()) } else { (zi.cross(&(p - pi)), *zi) };
        j.fixed_view_mut::<3, 1>(0, i).copy_from(&v);
        j.fixed_view_mut::<3, 1>(3, i).copy_from(&w);
    }
    (tip, j)
}

/// Tool pose (with the jaw angle) for the 7 joints.
pub fn forward_pose(q: &[f64; ARM_JOINTS]) -> ArmPose {
    let iso = forward(&q[..DH_JOINTS]);
    ArmPose { position_m: iso.translation.vector, orientation: iso.rotation, gripper_rad: q[6] }
}

/// 6-D pose error `target ⊖ current`: position difference and rotation vector, base frame.
fn pose_error(target: &Isometry3<f64>, current: &Isometry3<f64>) -> Vector6<f64> {
    let dp = target.translation.vector - current.translation.vector;
    let dr = (target.rotation * current.rotation.inverse()).scaled_axis();
    Vector6::new(dp.x, dp.y, dp.z, dr.x, dr.y, dr.z)
}

/// IK settings.
#[derive(Clone, Copy, Debug)]
pub struct IkOptions {
    pub max_iterations: usize,
    pub position_tolerance_m: f64,
    pub rotation_tolerance_rad: f64,
    /// Damping λ of the least-squares step.
    pub damping: f64,
    /// Weight of rotation error against position error (metres per radian).
    pub rotation_weight_m: f64,
}

impl Default for IkOptions {
    fn default() -> Self {
        Self {
            max_iterations: 30,
            position_tolerance_m: 1e-7,
            rotation_tolerance_rad: 1e-6,
            damping: 1e-4,
            rotation_weight_m: 0.02,
        }
    }
}

/// Result of an IK solve.
#[derive(Clone, Copy, Debug)]
pub struct IkSolution {
    pub q: [f64; DH_JOINTS],
    pub position_error_m: f64,
    pub rotation_error_rad: f64,
    pub iterations: usize,
}

/// Solves `forward(q) ≈ target` from `q0` within `limits`.
pub fn inverse(target: &Isometry3<f64>, q0: &[f64; DH_JOINTS], limits: &JointLimits, opt: &IkOptions) -> IkSolution {
    let mut q = *q0;
    let w = opt.rotation_weight_m;
    let weigh = |e: Vector6<f64>| Vector6::new(e[0], e[1], e[2], e[3] * w, e[4] * w, e[5] * w);
    let mut iterations = 0;
    let (mut current, mut jac) = forward_with_jacobian(&q);
    let mut err = pose_error(target, &current);
    for it in 0..opt.max_iterations {
        iterations = it;
        if err.fixed_rows::<3>(0).norm() < opt.position_tolerance_m
            && err.fixed_rows::<3>(3).norm() < opt.rotation_tolerance_rad
        {
            break;
        }
        // Weighted Jacobian: rotation rows scaled like the rotation error.
        let mut j = jac;
        for r in 3..6 {
            for c in 0..DH_JOINTS {
                j[(r, c)] *= w;
            }
        }
        let e = weigh(err);
        let jt = j.transpose();
        let a = j * jt + Matrix6::identity() * opt.damping * opt.damping;
        let Some(step) = a.lu().solve(&e).map(|y| jt * y) else { break };
        for c in 0..DH_JOINTS {
            q[c] = (q[c] + step[c]).clamp(limits.position_min[c], limits.position_max[c]);
        }
        (current, jac) = forward_with_jacobian(&q);
        err = pose_error(target, &current);
    }
    IkSolution {
        q,
        position_error_m: err.fixed_rows::<3>(0).norm(),
        rotation_error_rad: err.fixed_rows::<3>(3).norm(),
        iterations,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn home_pose_is_on_the_shaft_axis_below_the_rcm() {
        // Zero yaw/pitch, 0.12 m insertion, straight wrist: the tip lies on the base z axis,
        // below the RCM by insertion − l_RCC + l_tool + the wrist and tip offsets.
        let q = [0.0, 0.0, 0.12, 0.0, 0.0, 0.0];
        let p = forward(&q).translation.vector;
        assert!(p.x.abs() < 1e-9 && p.y.abs() < 1e-9, "{p:?}");
        let expected = -(0.12 - L_RCC_M + L_TOOL_M + L_PITCH_TO_YAW_M + L_YAW_TO_TIP_M);
        assert!((p.z - expected).abs() < 1e-9, "z = {}, expected {}", p.z, expected);
    }

    #[test]
    fn insertion_moves_the_tip_along_the_shaft() {
        let a = forward(&[0.2, -0.1, 0.10, 0.3, 0.2, -0.1]).translation.vector;
        let b = forward(&[0.2, -0.1, 0.11, 0.3, 0.2, -0.1]).translation.vector;
        assert!(((b - a).norm() - 0.01).abs() < 1e-9);
    }

    #[test]
    fn geometric_jacobian_matches_finite_differences() {
        for q in [[0.2, -0.1, 0.10, 0.3, 0.2, -0.1], [-0.7, 0.4, 0.18, -2.0, 1.1, 0.9], [0.0; 6]] {
            let (base, j) = forward_with_jacobian(&q);
            let h = 1e-7;
            for c in 0..DH_JOINTS {
                let mut qh = q;
                qh[c] += h;
                let numeric = pose_error(&forward(&qh), &base) / h;
                let err = (numeric - j.column(c)).norm();
                assert!(err < 1e-5, "joint {c} at {q:?}: {err}");
            }
        }
    }

    #[test]
    fn ik_recovers_reachable_poses() {
        let limits = JointLimits::default();
        let q_true = [0.3, -0.2, 0.15, 0.5, 0.4, -0.3];
        let target = forward(&q_true);
        let q0 = [0.25, -0.15, 0.14, 0.45, 0.35, -0.25];
        let sol = inverse(&target, &q0, &limits, &IkOptions::default());
        assert!(sol.position_error_m < 1e-6, "{sol:?}");
        assert!(sol.rotation_error_rad < 1e-5, "{sol:?}");
    }

    #[test]
    fn ik_respects_joint_limits_for_unreachable_targets() {
        let limits = JointLimits::default();
        let home = [0.0, 0.0, 0.12, 0.0, 0.0, 0.0];
        let mut target = forward(&home);
        target.translation.vector.z -= 1.0; // far beyond the insertion range
        let sol = inverse(&target, &home, &limits, &IkOptions::default());
        for i in 0..DH_JOINTS {
            assert!(sol.q[i] >= limits.position_min[i] - 1e-12 && sol.q[i] <= limits.position_max[i] + 1e-12);
        }
        assert!(sol.position_error_m > 0.5);
    }
}
