//! How poses between a source's frames are formed: the one interpolation of the console
//! (`master-console stream`) and the evaluation harness.
//!
//! A 30 Hz demonstration streamed at 500 Hz needs about 16 poses between each pair of frames.
//!
//! - [`Interpolation::Linear`]: lerp for position and gripper, slerp for orientation. The
//!   velocity is then piecewise constant with a step at every frame, which flatters
//!   constant-velocity and Kalman prediction (their model is exactly right between frames)
//!   and reads each frame step as an acceleration spike.
//! - [`Interpolation::Cubic`] (the default): a cubic Hermite spline through the frames whose
//!   tangents are the central differences of the neighbouring frames (Catmull–Rom for evenly
//!   spaced frames, one-sided at the ends). Position, gripper and velocity are continuous.
//!   Orientation is the same spline on the rotation vector of the motion from the frame
//!   before, `q(s) = exp(r(s))·q_i` with `r(1) = log(q_{i+1}·q_i⁻¹)`, in the base frame as
//!   the commands' `Δq` are. Both kinds pass exactly through every frame.

use nalgebra::{UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use teleop_protocol::pose::{align_quaternion_sign, ArmPose};
use teleop_protocol::wire::ARM_COUNT;

/// How a source interpolates between its frames (module docs).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Interpolation {
    /// Lerp and slerp: piecewise-constant velocity.
    Linear,
    /// Cubic Hermite with central-difference tangents: continuous velocity.
    #[default]
    Cubic,
}

impl Interpolation {
    pub const ALL: [Interpolation; 2] = [Interpolation::Linear, Interpolation::Cubic];

    pub fn name(self) -> &'static str {
        match self {
            Interpolation::Linear => "linear",
            Interpolation::Cubic => "cubic",
        }
    }
}

impl std::str::FromStr for Interpolation {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| format!("unknown interpolation `{s}`: expected linear or cubic"))
    }
}

impl std::fmt::Display for Interpolation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The poses a fraction `s` (clamped to [0, 1]) of the way from frame `i` to frame `i + 1`
/// of `n` time-stamped frames (`frame(k)` gives frame `k`'s time in seconds and poses; the
/// cubic's tangents need the times). `i + 1 ≥ n`, or frames `i` and `i + 1` at one time, give
/// frame `i`.
pub fn interpolate_frames(
    kind: Interpolation,
    n: usize,
    frame: impl Fn(usize) -> (f64, [ArmPose; ARM_COUNT]),
    i: usize,
    s: f64,
) -> [ArmPose; ARM_COUNT] {
    let (t0, a) = frame(i);
    if i + 1 >= n {
        return a;
    }
    let (t1, b) = frame(i + 1);
    if t1 - t0 <= 0.0 || (t1 - t0).is_nan() {
        return a;
    }
    let s = s.clamp(0.0, 1.0);
    match kind {
        Interpolation::Linear => std::array::from_fn(|k| a[k].interpolate(&b[k], s)),
        Interpolation::Cubic => {
            let before = (i > 0).then(|| frame(i - 1));
            let after = (i + 2 < n).then(|| frame(i + 2));
            std::array::from_fn(|k| {
                let prev = before.map(|(t, p)| (t, p[k]));
                let next = after.map(|(t, p)| (t, p[k]));
                hermite(prev, (t0, a[k]), (t1, b[k]), next, s)
            })
        }
    }
}

/// The rotation vector of `q` taken the short way round (`|angle| ≤ π`).
fn log_short(q: UnitQuaternion<f64>) -> Vector3<f64> {
    align_quaternion_sign(q, &UnitQuaternion::identity()).scaled_axis()
}

/// One arm's cubic Hermite between `a` and `b` at fraction `s` (module docs).
fn hermite(
    prev: Option<(f64, ArmPose)>,
    (t0, a): (f64, ArmPose),
    (t1, b): (f64, ArmPose),
    next: Option<(f64, ArmPose)>,
    s: f64,
) -> ArmPose {
    let h = t1 - t0;
    // Tangents per second at a and b: central differences, one-sided at the ends.
    let (ta, pa) = prev.unwrap_or((t0, a));
    let (tb, pb) = next.unwrap_or((t1, b));
    let (da, db) = (t1 - ta, tb - t0);
    let v_a = (b.position_m - pa.position_m) / da;
    let v_b = (pb.position_m - a.position_m) / db;
    let g_a = (b.gripper_rad - pa.gripper_rad) / da;
    let g_b = (pb.gripper_rad - a.gripper_rad) / db;
    let w_a = log_short(b.orientation * pa.orientation.inverse()) / da;
    let w_b = log_short(pb.orientation * a.orientation.inverse()) / db;
    let (s2, s3) = (s * s, s * s * s);
    let (h00, h10, h01, h11) = (2.0 * s3 - 3.0 * s2 + 1.0, s3 - 2.0 * s2 + s, -2.0 * s3 + 3.0 * s2, s3 - s2);
    let r_b = log_short(b.orientation * a.orientation.inverse());
    let r = r_b * h01 + (w_a * h10 + w_b * h11) * h;
    ArmPose {
        position_m: a.position_m * h00 + b.position_m * h01 + (v_a * h10 + v_b * h11) * h,
        orientation: UnitQuaternion::from_scaled_axis(r) * a.orientation,
        gripper_rad: a.gripper_rad * h00 + b.gripper_rad * h01 + (g_a * h10 + g_b * h11) * h,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frames(xs: &[f64]) -> Vec<(f64, [ArmPose; ARM_COUNT])> {
        xs.iter()
            .enumerate()
            .map(|(k, &x)| {
                let mut p = [ArmPose::identity(); ARM_COUNT];
                p[0].position_m.x = x;
                p[0].gripper_rad = 2.0 * x;
                p[1].orientation = UnitQuaternion::from_euler_angles(0.0, 0.0, x);
                (k as f64 / 30.0, p)
            })
            .collect()
    }

    fn at(kind: Interpolation, f: &[(f64, [ArmPose; ARM_COUNT])], t: f64) -> [ArmPose; ARM_COUNT] {
        let i = f.partition_point(|(tk, _)| *tk <= t).saturating_sub(1).min(f.len() - 2);
        interpolate_frames(kind, f.len(), |k| f[k], i, (t - f[i].0) / (f[i + 1].0 - f[i].0))
    }

    #[test]
    fn both_kinds_pass_through_every_frame() {
        let f = frames(&[0.0, 0.01, 0.03, 0.02, 0.05]);
        for kind in Interpolation::ALL {
            for (t, p) in &f {
                let q = at(kind, &f, *t);
                assert!((q[0].position_m - p[0].position_m).norm() < 1e-12, "{kind} t={t}");
                assert!(q[1].orientation.angle_to(&p[1].orientation) < 1e-12, "{kind} t={t}");
            }
        }
    }

    #[test]
    fn cubic_velocity_is_continuous_at_frames_and_linear_is_not() {
        // Frames of a motion that accelerates: linear jumps in velocity at the middle frame.
        let f = frames(&[0.0, 0.001, 0.004, 0.009, 0.016]);
        let t = f[2].0;
        let eps = 1e-6;
        let speed =
            |kind, t0: f64, t1: f64| (at(kind, &f, t1)[0].position_m.x - at(kind, &f, t0)[0].position_m.x) / (t1 - t0);
        let jump = |kind| (speed(kind, t, t + eps) - speed(kind, t - eps, t)).abs();
        assert!(jump(Interpolation::Linear) > 0.05, "linear: {}", jump(Interpolation::Linear));
        assert!(jump(Interpolation::Cubic) < 1e-3, "cubic: {}", jump(Interpolation::Cubic));
        // The cubic's velocity at the frame is the central difference (0.016 − 0.004)·15 per s... of its neighbours.
        let central = (f[3].1[0].position_m.x - f[1].1[0].position_m.x) / (f[3].0 - f[1].0);
        assert!((speed(Interpolation::Cubic, t, t + eps) - central).abs() < 1e-3);
        // Orientation and gripper follow the same spline.
        let yaw = |t: f64| at(Interpolation::Cubic, &f, t)[1].orientation.euler_angles().2;
        let w0 = (yaw(t) - yaw(t - eps)) / eps;
        let w1 = (yaw(t + eps) - yaw(t)) / eps;
        assert!((w0 - w1).abs() < 1e-3 && (w0 - central).abs() < 1e-3, "{w0} {w1} {central}");
    }

    #[test]
    fn names_parse_and_a_degenerate_interval_holds() {
        assert_eq!("cubic".parse::<Interpolation>(), Ok(Interpolation::Cubic));
        assert!("spline".parse::<Interpolation>().unwrap_err().contains("linear or cubic"));
        let f = frames(&[0.0, 0.01]);
        let same = |k: usize| (0.0, f[k].1);
        assert_eq!(interpolate_frames(Interpolation::Cubic, 2, same, 0, 0.5)[0].position_m.x, 0.0);
        assert_eq!(interpolate_frames(Interpolation::Linear, 2, |k| f[k], 0, 7.0)[0].position_m.x, 0.01);
        assert_eq!(interpolate_frames(Interpolation::Cubic, 1, |k| f[k], 0, 0.5)[0].position_m.x, 0.0);
    }
}
