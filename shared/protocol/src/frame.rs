//! The task frame and its registration to each PSM's base.
//!
//! **The task frame** is the pegboard's: x to the right, y away from the camera, z up, metres,
//! origin at the board's centre (the synthetic generator's board frame,
//! `teleop_data::synthetic`). Data sets whose manifest says `"frame": "task"` hold their poses
//! in it; the learned models read poses in it; the movement-primitive library's targets will
//! be in it.
//!
//! **The registration** of arm `a` says where the board sits for that arm: `base_from_task`,
//! a rigid transform into the PSM's base frame (its remote centre of motion), and
//! `tool_correction`, the fixed rotation between a data set's tool convention and our forward
//! kinematics' tool frame (applied on the right, in the tool frame). A pose in the task frame
//! maps to the base frame as
//!
//! ```text
//! p_base = R·p_task + t        q_base = R·q_task·C        g_base = g_task
//! ```
//!
//! with `base_from_task = (R, t)` and `C = tool_correction`. The console's commands are
//! deltas in the task frame's axes (`ArmPose::delta_to` of task-frame poses); the patient
//! turns each into the base frame's axes with [`TaskFrame::delta_to_base`] before it reaches
//! the arm's reference, so a rotated registration moves the arm along the board's axes.
//!
//! The default registration (`configs/patient.toml`, `[task_frame]`) puts the synthetic
//! board's rest pose of each grasper exactly on the simulated PSM's home pose, with the
//! board's axes parallel to each base's: the arms start where a synthetic trial starts. A
//! real set-up measures its registration (hand-eye calibration) and writes it there.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::pose::{ArmDelta, ArmPose};
use crate::wire::ARM_COUNT;

/// A manifest's `frame` value for poses in the task frame.
pub const TASK_FRAME: &str = "task";

/// One arm's registration as configured: translation in metres, rotations as roll, pitch,
/// yaw in radians (nalgebra's `from_euler_angles`: `R = Rz(yaw)·Ry(pitch)·Rx(roll)`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RegistrationConfig {
    /// `t` of `base_from_task`: the task frame's origin in the arm's base frame, metres.
    pub base_from_task_translation_m: [f64; 3],
    /// `R` of `base_from_task`, roll-pitch-yaw, radians.
    pub base_from_task_rpy_rad: [f64; 3],
    /// `C`: the data set's tool frame expressed in our forward kinematics' tool frame,
    /// roll-pitch-yaw, radians.
    pub tool_correction_rpy_rad: [f64; 3],
}

impl RegistrationConfig {
    /// Every value finite (the configuration's validation).
    pub fn is_finite(&self) -> bool {
        self.base_from_task_translation_m
            .iter()
            .chain(&self.base_from_task_rpy_rad)
            .chain(&self.tool_correction_rpy_rad)
            .all(|v| v.is_finite())
    }
}

fn rotation(rpy: &[f64; 3]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_euler_angles(rpy[0], rpy[1], rpy[2])
}

/// One arm's registration, ready to map poses.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Registration {
    pub base_from_task: Isometry3<f64>,
    pub tool_correction: UnitQuaternion<f64>,
}

impl Registration {
    pub fn from_config(c: &RegistrationConfig) -> Self {
        Self {
            base_from_task: Isometry3::from_parts(
                Translation3::from(Vector3::from(c.base_from_task_translation_m)),
                rotation(&c.base_from_task_rpy_rad),
            ),
            tool_correction: rotation(&c.tool_correction_rpy_rad),
        }
    }

    /// A task-frame pose in the arm's base frame.
    pub fn to_base(&self, p: &ArmPose) -> ArmPose {
        let r = self.base_from_task.rotation;
        ArmPose {
            position_m: r * p.position_m + self.base_from_task.translation.vector,
            orientation: r * p.orientation * self.tool_correction,
            gripper_rad: p.gripper_rad,
        }
    }

    /// A base-frame pose (forward kinematics) in the task frame: the inverse of
    /// [`Registration::to_base`].
    pub fn to_task(&self, p: &ArmPose) -> ArmPose {
        let r_inv = self.base_from_task.rotation.inverse();
        ArmPose {
            position_m: r_inv * (p.position_m - self.base_from_task.translation.vector),
            orientation: r_inv * p.orientation * self.tool_correction.inverse(),
            gripper_rad: p.gripper_rad,
        }
    }

    /// A delta in the task frame's axes turned into the base frame's: `Δp_base = R·Δp`,
    /// `Δq_base = R·Δq·R⁻¹` (so that `to_base(p.apply(d)) = to_base(p).apply(delta_to_base(d))`).
    /// With `R` the identity the delta is returned as it is, bit for bit.
    pub fn delta_to_base(&self, d: &ArmDelta) -> ArmDelta {
        let r = self.base_from_task.rotation;
        if r == UnitQuaternion::identity() {
            return *d;
        }
        ArmDelta {
            delta_position_m: r * d.delta_position_m,
            delta_orientation: r * d.delta_orientation * r.inverse(),
            delta_gripper_rad: d.delta_gripper_rad,
        }
    }
}

/// Both arms' registrations.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TaskFrame {
    pub arms: [Registration; ARM_COUNT],
}

impl TaskFrame {
    pub fn from_config(arms: &[RegistrationConfig; ARM_COUNT]) -> Self {
        Self { arms: arms.each_ref().map(Registration::from_config) }
    }

    /// Both arms' task-frame poses in their base frames.
    pub fn to_base(&self, poses: &[ArmPose; ARM_COUNT]) -> [ArmPose; ARM_COUNT] {
        std::array::from_fn(|a| self.arms[a].to_base(&poses[a]))
    }

    /// Both arms' base-frame poses in the task frame.
    pub fn to_task(&self, poses: &[ArmPose; ARM_COUNT]) -> [ArmPose; ARM_COUNT] {
        std::array::from_fn(|a| self.arms[a].to_task(&poses[a]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose(x: f64, y: f64, z: f64, yaw: f64, g: f64) -> ArmPose {
        ArmPose {
            position_m: Vector3::new(x, y, z),
            orientation: UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.1, yaw),
            gripper_rad: g,
        }
    }

    fn rotated() -> Registration {
        Registration::from_config(&RegistrationConfig {
            base_from_task_translation_m: [0.01, -0.02, -0.17],
            base_from_task_rpy_rad: [0.2, -0.1, 0.7],
            tool_correction_rpy_rad: [0.0, 0.3, -1.5],
        })
    }

    #[test]
    fn to_task_inverts_to_base() {
        let r = rotated();
        let p = pose(0.03, -0.01, 0.05, 0.4, 0.7);
        let back = r.to_task(&r.to_base(&p));
        assert!((back.position_m - p.position_m).norm() < 1e-12);
        assert!(back.orientation.angle_to(&p.orientation) < 1e-12);
        assert_eq!(back.gripper_rad, p.gripper_rad);
        // And it is not the identity: the base-frame pose really moved.
        assert!((r.to_base(&p).position_m - p.position_m).norm() > 0.1);
    }

    #[test]
    fn a_delta_in_the_task_frame_moves_the_base_pose_the_same_way() {
        let r = rotated();
        let (a, b) = (pose(0.03, -0.01, 0.05, 0.4, 0.7), pose(0.031, -0.008, 0.052, 0.45, 0.6));
        let d_task = a.delta_to(&b);
        let via_delta = r.to_base(&a).apply(&r.delta_to_base(&d_task));
        let direct = r.to_base(&b);
        assert!((via_delta.position_m - direct.position_m).norm() < 1e-12);
        assert!(via_delta.orientation.angle_to(&direct.orientation) < 1e-12);
        assert!((via_delta.gripper_rad - direct.gripper_rad).abs() < 1e-15);
    }

    #[test]
    fn an_unrotated_registration_passes_deltas_bit_for_bit() {
        let r = Registration::from_config(&RegistrationConfig {
            base_from_task_translation_m: [0.1, 0.0, -0.2],
            base_from_task_rpy_rad: [0.0; 3],
            tool_correction_rpy_rad: [0.0, 0.0, 1.0],
        });
        let d = pose(0.0, 0.0, 0.0, 0.0, 0.0).delta_to(&pose(1e-5, -2e-5, 3e-6, 1e-3, 0.01));
        assert_eq!(r.delta_to_base(&d), d);
    }

    #[test]
    fn non_finite_values_are_reported() {
        let mut c = RegistrationConfig {
            base_from_task_translation_m: [0.0; 3],
            base_from_task_rpy_rad: [0.0; 3],
            tool_correction_rpy_rad: [0.0; 3],
        };
        assert!(c.is_finite());
        c.tool_correction_rpy_rad[1] = f64::NAN;
        assert!(!c.is_finite());
    }
}
