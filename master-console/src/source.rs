//! Command sources: where the surgeon's motion comes from.
//!
//! A source gives the absolute tool poses of both arms at any time `t` (seconds from the
//! start); the console samples it at its send rate and sends the frame-to-frame deltas. One
//! mechanism therefore serves every rate: a 30 Hz trial streamed at 500 Hz is interpolated
//! (linear for position and gripper, slerp for orientation).
//!
//! Sources (the `--source` syntax):
//! - `scripted`: a bimanual reach–grasp–lift–hand-over–place cycle (12 s, repeating), a
//!   stand-in until the synthetic demonstration generator lands;
//! - `compass:PATH`: a COMPASS/DESK kinematics file, or the first trial of a directory.

use std::path::PathBuf;

use nalgebra::{UnitQuaternion, Vector3};
use teleop_shared::compass::{load_kinematics, resolve_trial, DataError, KinematicsTrial};
use teleop_shared::pose::{align_quaternion_sign, ArmPose};
use teleop_shared::protocol::ARM_COUNT;
use teleop_shared::task::MotionPrimitive;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum SourceError {
    #[error("unknown source `{0}`: expected `scripted` or `compass:PATH`")]
    Unknown(String),
    #[error(transparent)]
    Data(#[from] DataError),
}

/// The surgeon's state at one instant.
#[derive(Clone, Copy, Debug)]
pub struct SourceSample {
    pub poses: [ArmPose; ARM_COUNT],
    pub pedal_engaged: bool,
    /// Current motion primitive of each arm, where the source knows it.
    pub motion_primitive: [Option<MotionPrimitive>; ARM_COUNT],
}

/// A surgeon-motion source.
pub trait CommandSource: Send {
    /// The state at `t_s`; `None` once the source has ended.
    fn sample(&mut self, t_s: f64) -> Option<SourceSample>;
    /// Length, if finite.
    fn duration_s(&self) -> Option<f64>;
    fn describe(&self) -> String;
}

/// Parses a `--source` spec.
pub fn open_source(spec: &str, looped: bool) -> Result<Box<dyn CommandSource>, SourceError> {
    if spec == "scripted" {
        return Ok(Box::new(ScriptedPegTransfer::new()));
    }
    if let Some(path) = spec.strip_prefix("compass:") {
        let file = resolve_trial(&PathBuf::from(path))?;
        let trial = load_kinematics(&file)?;
        return Ok(Box::new(TrialSource::new(trial, looped)));
    }
    Err(SourceError::Unknown(spec.to_string()))
}

/// One keyframe of the scripted motion: where an arm is at `t_s`, relative to its start.
#[derive(Clone, Copy, Debug)]
struct Keyframe {
    t_s: f64,
    offset_m: [f64; 3],
    /// Roll, pitch, yaw offset, radians.
    rpy_rad: [f64; 3],
    gripper_rad: f64,
    mp: MotionPrimitive,
}

const fn kf(t_s: f64, offset_m: [f64; 3], rpy_rad: [f64; 3], gripper_rad: f64, mp: MotionPrimitive) -> Keyframe {
    Keyframe { t_s, offset_m, rpy_rad, gripper_rad, mp }
}

use MotionPrimitive as Mp;

/// Left grasper (PSM2, as in COMPASS; see `teleop_shared::labels`): picks the peg, lifts it,
/// hands it over, retreats. Each keyframe's `mp`
/// is the primitive executed *until* that keyframe.
const LEFT: &[Keyframe] = &[
    kf(0.0, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], 0.3, Mp::Idle),
    kf(2.0, [0.02, 0.01, -0.03], [0.0, 0.0, 0.25], 0.8, Mp::TouchGrasperPeg),
    kf(2.8, [0.02, 0.01, -0.03], [0.0, 0.0, 0.25], 0.1, Mp::GraspGrasperPeg),
    kf(4.0, [0.02, 0.01, 0.0], [0.0, 0.0, 0.25], 0.1, Mp::UntouchPegPole),
    kf(6.0, [0.035, 0.0, 0.01], [0.15, 0.0, 0.0], 0.1, Mp::Idle),
    kf(6.8, [0.035, 0.0, 0.01], [0.15, 0.0, 0.0], 0.1, Mp::Idle),
    kf(7.4, [0.035, 0.0, 0.01], [0.15, 0.0, 0.0], 0.8, Mp::ReleaseGrasperPeg),
    kf(8.4, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], 0.3, Mp::UntouchGrasperPeg),
    kf(12.0, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], 0.3, Mp::Idle),
];

/// Right grasper (PSM1): meets the peg, grasps it, carries it to the target pole, releases.
const RIGHT: &[Keyframe] = &[
    kf(0.0, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], 0.3, Mp::Idle),
    kf(4.0, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], 0.3, Mp::Idle),
    kf(6.0, [-0.035, 0.0, 0.01], [-0.15, 0.0, 0.0], 0.8, Mp::TouchGrasperPeg),
    kf(6.8, [-0.035, 0.0, 0.01], [-0.15, 0.0, 0.0], 0.1, Mp::GraspGrasperPeg),
    kf(8.4, [-0.035, 0.0, 0.01], [-0.15, 0.0, 0.0], 0.1, Mp::Idle),
    kf(10.4, [-0.03, -0.01, -0.025], [0.0, 0.0, -0.3], 0.1, Mp::TouchPegPole),
    kf(10.8, [-0.03, -0.01, -0.025], [0.0, 0.0, -0.3], 0.8, Mp::ReleaseGrasperPeg),
    kf(12.0, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], 0.3, Mp::UntouchGrasperPeg),
];

/// Minimum-jerk blend `10s³ − 15s⁴ + 6s⁵`.
fn min_jerk(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)
}

fn rpy(r: [f64; 3]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_euler_angles(r[0], r[1], r[2])
}

/// The scripted bimanual peg-transfer cycle (synthetic motion).
pub struct ScriptedPegTransfer {
    cycle_s: f64,
}

impl ScriptedPegTransfer {
    pub fn new() -> Self {
        Self { cycle_s: LEFT[LEFT.len() - 1].t_s }
    }

    fn arm_at(frames: &[Keyframe], t_s: f64) -> (ArmPose, MotionPrimitive) {
        let i = frames.iter().position(|k| k.t_s > t_s).unwrap_or(frames.len() - 1).max(1);
        let (a, b) = (&frames[i - 1], &frames[i]);
        let s = if b.t_s > a.t_s { min_jerk((t_s - a.t_s) / (b.t_s - a.t_s)) } else { 1.0 };
        let pa = Vector3::from(a.offset_m);
        let pb = Vector3::from(b.offset_m);
        // A gentle lateral bow makes the approach paths curved rather than straight.
        let bow = Vector3::new(0.0, 0.004, 0.0) * (std::f64::consts::PI * s).sin() * (pb - pa).norm().min(0.04) / 0.04;
        let pose = ArmPose {
            position_m: pa + (pb - pa) * s + bow,
            orientation: rpy(a.rpy_rad).slerp(&rpy(b.rpy_rad), s),
            gripper_rad: a.gripper_rad + (b.gripper_rad - a.gripper_rad) * s,
        };
        (pose, b.mp)
    }
}

impl Default for ScriptedPegTransfer {
    fn default() -> Self {
        Self::new()
    }
}

impl CommandSource for ScriptedPegTransfer {
    fn sample(&mut self, t_s: f64) -> Option<SourceSample> {
        let tc = t_s.rem_euclid(self.cycle_s);
        let (l, lmp) = Self::arm_at(LEFT, tc);
        let (r, rmp) = Self::arm_at(RIGHT, tc);
        // Arm order as in COMPASS: PSM1 = right grasper, PSM2 = left grasper.
        Some(SourceSample { poses: [r, l], pedal_engaged: true, motion_primitive: [Some(rmp), Some(lmp)] })
    }
    fn duration_s(&self) -> Option<f64> {
        None
    }
    fn describe(&self) -> String {
        format!("scripted bimanual peg transfer (synthetic), {} s cycle", self.cycle_s)
    }
}

/// A recorded trial, interpolated between its frames.
pub struct TrialSource {
    trial: KinematicsTrial,
    looped: bool,
}

impl TrialSource {
    pub fn new(trial: KinematicsTrial, looped: bool) -> Self {
        Self { trial, looped }
    }
}

impl CommandSource for TrialSource {
    fn sample(&mut self, t_s: f64) -> Option<SourceSample> {
        let n = self.trial.frames.len();
        let dur = self.trial.duration_s();
        let t = if self.looped && dur > 0.0 { t_s.rem_euclid(dur) } else { t_s };
        if t > dur + 1e-12 || n == 0 {
            return None;
        }
        let x = t * self.trial.rate_hz;
        let i = (x.floor() as usize).min(n - 1);
        let j = (i + 1).min(n - 1);
        let s = x - i as f64;
        let mut poses = self.trial.frames[i];
        for a in 0..ARM_COUNT {
            let (pa, pb) = (&self.trial.frames[i][a], &self.trial.frames[j][a]);
            let qb = align_quaternion_sign(pb.orientation, &pa.orientation);
            poses[a] = ArmPose {
                position_m: pa.position_m + (pb.position_m - pa.position_m) * s,
                orientation: pa.orientation.slerp(&qb, s),
                gripper_rad: pa.gripper_rad + (pb.gripper_rad - pa.gripper_rad) * s,
            };
        }
        Some(SourceSample { poses, pedal_engaged: true, motion_primitive: [None; ARM_COUNT] })
    }
    fn duration_s(&self) -> Option<f64> {
        if self.looped {
            None
        } else {
            Some(self.trial.duration_s())
        }
    }
    fn describe(&self) -> String {
        format!(
            "COMPASS trial {} ({} frames at {} Hz, {:.1} s)",
            self.trial.name,
            self.trial.frames.len(),
            self.trial.rate_hz,
            self.trial.duration_s()
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scripted_cycle_is_continuous_and_returns_home() {
        let mut s = ScriptedPegTransfer::new();
        let rate = 500.0;
        let mut prev = s.sample(0.0).unwrap();
        let mut max_step: f64 = 0.0;
        for k in 1..(24.0 * rate) as usize {
            let cur = s.sample(k as f64 / rate).unwrap();
            for a in 0..ARM_COUNT {
                max_step = max_step.max((cur.poses[a].position_m - prev.poses[a].position_m).norm());
            }
            prev = cur;
        }
        // < 0.2 mm per 2 ms step = < 0.1 m/s peak speed: a plausible surgeon hand.
        assert!(max_step < 2e-4, "max step {max_step}");
        let end = s.sample(12.0 - 1e-9).unwrap();
        let start = s.sample(0.0).unwrap();
        for a in 0..ARM_COUNT {
            assert!((end.poses[a].position_m - start.poses[a].position_m).norm() < 1e-6);
        }
        // The left grasper (PSM2) starts the task with Touch(Grasper, Peg).
        assert_eq!(s.sample(1.0).unwrap().motion_primitive[1], Some(MotionPrimitive::TouchGrasperPeg));
        assert_eq!(s.sample(1.0).unwrap().motion_primitive[0], Some(MotionPrimitive::Idle));
        // Every MP of the grammar appears.
        let mut seen = std::collections::HashSet::new();
        for k in 0..1200 {
            let smp = s.sample(k as f64 * 0.01).unwrap();
            for mp in smp.motion_primitive.into_iter().flatten() {
                seen.insert(mp);
            }
        }
        assert_eq!(seen.len(), MotionPrimitive::ALL.len(), "{seen:?}");
    }

    #[test]
    fn trial_source_interpolates_between_frames_and_ends() {
        let mk = |x: f64, q: UnitQuaternion<f64>| ArmPose {
            position_m: Vector3::new(x, 0.0, 0.0),
            orientation: q,
            gripper_rad: x,
        };
        let q0 = UnitQuaternion::identity();
        let q1 = UnitQuaternion::from_euler_angles(0.0, 0.0, 0.3);
        // Second frame stored with the opposite sign: interpolation must take the short way.
        let q1neg = UnitQuaternion::new_unchecked(-q1.into_inner());
        let trial = KinematicsTrial {
            name: "t".into(),
            rate_hz: 30.0,
            frames: vec![[mk(0.0, q0), mk(0.0, q0)], [mk(0.03, q1neg), mk(0.03, q1neg)]],
        };
        let mut src = TrialSource::new(trial, false);
        let mid = src.sample(0.5 / 30.0).unwrap();
        assert!((mid.poses[0].position_m.x - 0.015).abs() < 1e-12);
        assert!((mid.poses[0].orientation.angle_to(&q0) - 0.15).abs() < 1e-9, "slerp the short way");
        assert!(src.sample(2.0 / 30.0).is_none());
    }

    #[test]
    fn unknown_source_is_a_clear_error() {
        let e = open_source("bogus", false).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains("scripted") && e.contains("compass:PATH"), "{e}");
        let e = open_source("compass:/no/such/dir", false).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains("/no/such/dir"), "{e}");
    }
}
