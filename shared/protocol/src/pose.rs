//! Pose and command types shared by every node (nalgebra, f64, SI units).
//!
//! Frames: every pose is `base_from_tool` of one arm: the tool tip's position (metres) and
//! orientation in that arm's base frame. Deltas are expressed in the same base frame.

use nalgebra::{UnitQuaternion, Vector3};

use crate::wire::ARM_COUNT;

/// Measured or commanded state of one arm's tool: `base_from_tool` plus the gripper jaw angle.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ArmPose {
    pub position_m: Vector3<f64>,
    pub orientation: UnitQuaternion<f64>,
    pub gripper_rad: f64,
}

impl ArmPose {
    pub fn identity() -> Self {
        Self { position_m: Vector3::zeros(), orientation: UnitQuaternion::identity(), gripper_rad: 0.0 }
    }

    /// Applies a delta: `p += Δp`, `q = Δq * q` (renormalised), `g += Δg`.
    ///
    /// The product is renormalised because a pose integrated command by command would
    /// otherwise leave the unit sphere: nalgebra's product and inverse assume unit inputs, so
    /// rounding accumulates, and a loop that predicts deltas from the integrated pose itself
    /// (a horizon computed from the executed reference, `patient_core::horizon`) multiplies the
    /// error (norm `n` → `n³` per command: 0.4 % after seconds, enough to refuse every horizon).
    pub fn apply(&self, d: &ArmDelta) -> ArmPose {
        let mut orientation = d.delta_orientation * self.orientation;
        orientation.renormalize();
        ArmPose {
            position_m: self.position_m + d.delta_position_m,
            orientation,
            gripper_rad: self.gripper_rad + d.delta_gripper_rad,
        }
    }

    /// The delta that takes `self` to `next` (inverse of [`ArmPose::apply`]).
    pub fn delta_to(&self, next: &ArmPose) -> ArmDelta {
        ArmDelta {
            delta_position_m: next.position_m - self.position_m,
            delta_orientation: next.orientation * self.orientation.inverse(),
            delta_gripper_rad: next.gripper_rad - self.gripper_rad,
        }
    }

    pub fn is_finite(&self) -> bool {
        self.position_m.iter().all(|v| v.is_finite())
            && self.orientation.coords.iter().all(|v| v.is_finite())
            && self.gripper_rad.is_finite()
    }

    /// The pose a fraction `s` of the way from `self` (s = 0) to `other` (s = 1): linear for
    /// position and gripper, slerp the short way round for orientation.
    pub fn interpolate(&self, other: &ArmPose, s: f64) -> ArmPose {
        let qb = align_quaternion_sign(other.orientation, &self.orientation);
        ArmPose {
            position_m: self.position_m + (other.position_m - self.position_m) * s,
            orientation: self.orientation.slerp(&qb, s),
            gripper_rad: self.gripper_rad + (other.gripper_rad - self.gripper_rad) * s,
        }
    }
}

/// Number of command axes per arm in [`ArmDelta::axes`].
pub const COMMAND_AXES: usize = 7;

/// One arm's incremental command `u = (Δp, Δq, Δg)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ArmDelta {
    pub delta_position_m: Vector3<f64>,
    pub delta_orientation: UnitQuaternion<f64>,
    pub delta_gripper_rad: f64,
}

impl ArmDelta {
    pub fn zero() -> Self {
        Self {
            delta_position_m: Vector3::zeros(),
            delta_orientation: UnitQuaternion::identity(),
            delta_gripper_rad: 0.0,
        }
    }

    /// Composition: first `self`, then `next`.
    pub fn then(&self, next: &ArmDelta) -> ArmDelta {
        ArmDelta {
            delta_position_m: self.delta_position_m + next.delta_position_m,
            delta_orientation: next.delta_orientation * self.delta_orientation,
            delta_gripper_rad: self.delta_gripper_rad + next.delta_gripper_rad,
        }
    }

    /// The delta that undoes `self`.
    pub fn inverse(&self) -> ArmDelta {
        ArmDelta {
            delta_position_m: -self.delta_position_m,
            delta_orientation: self.delta_orientation.inverse(),
            delta_gripper_rad: -self.delta_gripper_rad,
        }
    }

    /// Scales the motion by `s` (position and gripper linearly, rotation along its geodesic).
    pub fn scaled(&self, s: f64) -> ArmDelta {
        ArmDelta {
            delta_position_m: self.delta_position_m * s,
            delta_orientation: UnitQuaternion::identity().slerp(&self.delta_orientation, s),
            delta_gripper_rad: self.delta_gripper_rad * s,
        }
    }

    /// Rotation angle of the orientation delta, radians in [0, π].
    pub fn rotation_angle_rad(&self) -> f64 {
        self.delta_orientation.angle()
    }

    /// The command as [`COMMAND_AXES`] numbers: Δp x, y, z (m), the rotation vector of Δq
    /// x, y, z (rad) and Δg (rad). The rotation vector stands in for the quaternion's four
    /// components: its size is the rotation, whereas a quaternion's `w` is ≈ 1 for every
    /// small command and would dominate any per-axis normalisation.
    pub fn axes(&self) -> [f64; COMMAND_AXES] {
        let p = self.delta_position_m;
        let r = self.delta_orientation.scaled_axis();
        [p.x, p.y, p.z, r.x, r.y, r.z, self.delta_gripper_rad]
    }

    pub fn is_finite(&self) -> bool {
        self.delta_position_m.iter().all(|v| v.is_finite())
            && self.delta_orientation.coords.iter().all(|v| v.is_finite())
            && self.delta_gripper_rad.is_finite()
    }
}

/// Both arms' deltas (PSM1 = index 0, PSM2 = index 1).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BimanualDelta {
    pub arms: [ArmDelta; ARM_COUNT],
}

impl BimanualDelta {
    pub fn zero() -> Self {
        Self { arms: [ArmDelta::zero(); ARM_COUNT] }
    }

    pub fn then(&self, next: &BimanualDelta) -> BimanualDelta {
        BimanualDelta { arms: [self.arms[0].then(&next.arms[0]), self.arms[1].then(&next.arms[1])] }
    }

    pub fn inverse(&self) -> BimanualDelta {
        BimanualDelta { arms: [self.arms[0].inverse(), self.arms[1].inverse()] }
    }

    pub fn scaled(&self, s: f64) -> BimanualDelta {
        BimanualDelta { arms: [self.arms[0].scaled(s), self.arms[1].scaled(s)] }
    }

    pub fn is_finite(&self) -> bool {
        self.arms.iter().all(ArmDelta::is_finite)
    }
}

/// Makes `q` lie in the same hemisphere as `reference` (q ≡ −q), so that consecutive samples of
/// a recorded orientation can be differenced, averaged or interpolated.
/// The minimum-jerk blend `10s³ − 15s⁴ + 6s⁵` of progress `s` (clamped to [0, 1]): 0 → 1
/// with zero velocity and acceleration at both ends.
pub fn min_jerk(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)
}

pub fn align_quaternion_sign(q: UnitQuaternion<f64>, reference: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    if q.coords.dot(&reference.coords) < 0.0 {
        UnitQuaternion::new_unchecked(-q.into_inner())
    } else {
        q
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn apply_and_delta_to_are_inverse() {
        let a = ArmPose {
            position_m: Vector3::new(0.1, 0.2, -0.1),
            orientation: UnitQuaternion::from_euler_angles(0.1, 0.4, -0.3),
            gripper_rad: 0.3,
        };
        let b = ArmPose {
            position_m: Vector3::new(0.12, 0.19, -0.11),
            orientation: UnitQuaternion::from_euler_angles(0.2, 0.3, -0.1),
            gripper_rad: 0.5,
        };
        let d = a.delta_to(&b);
        let b2 = a.apply(&d);
        assert!((b2.position_m - b.position_m).norm() < 1e-12);
        assert!(b2.orientation.angle_to(&b.orientation) < 1e-9);
        assert!((b2.gripper_rad - b.gripper_rad).abs() < 1e-12);
        let back = b.apply(&d.inverse());
        assert!((back.position_m - a.position_m).norm() < 1e-12);
        assert!(back.orientation.angle_to(&a.orientation) < 1e-9);
    }

    #[test]
    fn a_pose_fed_back_into_its_own_deltas_stays_on_the_unit_sphere() {
        // The horizon loop: the next pose is predicted from the integrated one, and the delta
        // between them is integrated again. Without renormalising, rounding grows threefold
        // per step and leaves the sphere within a hundred steps.
        let step = UnitQuaternion::from_euler_angles(1e-3, -2e-3, 3e-3);
        let mut p = ArmPose { orientation: UnitQuaternion::from_euler_angles(3.0, 0.3, -1.2), ..ArmPose::identity() };
        for _ in 0..10_000 {
            let next = ArmPose { orientation: step * p.orientation, ..p };
            p = p.apply(&p.delta_to(&next));
            assert!((p.orientation.norm() - 1.0).abs() < 1e-12, "norm {}", p.orientation.norm());
        }
    }

    #[test]
    fn sign_alignment_flips_only_opposite_hemisphere() {
        let r = UnitQuaternion::from_euler_angles(0.1, 0.2, 0.3);
        let neg = UnitQuaternion::new_unchecked(-r.into_inner());
        let aligned = align_quaternion_sign(neg, &r);
        assert!(aligned.coords.dot(&r.coords) > 0.0);
        assert_eq!(align_quaternion_sign(r, &r), r);
    }

    #[test]
    fn scaled_half_twice_equals_whole() {
        let d = ArmDelta {
            delta_position_m: Vector3::new(0.01, 0.0, -0.02),
            delta_orientation: UnitQuaternion::from_euler_angles(0.2, 0.0, 0.1),
            delta_gripper_rad: 0.2,
        };
        let h = d.scaled(0.5);
        let w = h.then(&h);
        assert!((w.delta_position_m - d.delta_position_m).norm() < 1e-12);
        assert!(w.delta_orientation.angle_to(&d.delta_orientation) < 1e-9);
    }
}
