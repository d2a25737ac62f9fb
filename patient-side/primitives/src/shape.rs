//! What the library's path models share (ProMP, TLFSD and the CNMP of `patient-learned`; the
//! DMP has its own equations): an MP's demonstrations as *channels* on a normalised time, and
//! one interface, [`PathModel`], that turns a start and a goal into a path.
//!
//! **Channels.** A pose of a movement from `start` to `goal` is seven numbers: the position
//! relative to the start and the rotation vector `log(q ∗ q_start⁻¹)`, both in the movement's
//! frame (the DMP's, [`crate::dmp`]'s module docs: turned so that the displacement lies along
//! the MP's reference displacement and divided by its length over the reference's), and the
//! jaw angle as it is. In these channels every demonstration of an MP starts at zero and ends
//! near the reference, whichever pole it reached from whichever side, so a model of them
//! learns the MP's *shape*, and the same movement frame maps a generated shape back onto any
//! start and goal. Giving all four models the DMP's invariance makes Table III compare their
//! representations, not whether each was told that a reach to the left is a reach.
//!
//! **Time.** Each demonstration is resampled to the MP's median frame count (the paper's
//! step); a model's phase runs from 0 at the first frame to 1 at the last.

use std::sync::Arc;

use nalgebra::{UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use teleop_protocol::pose::ArmPose;

use crate::dmp::{
    movement_frame, reference, resample, rotation_between, Demonstration, MovementFrames, MIN_DISPLACEMENT_M,
    MIN_ROTATION_RAD,
};
use crate::{PrimitiveError, Result};

/// Channels of a pose (module docs): position x y z, rotation vector x y z, jaw.
pub const CHANNELS: usize = 7;

/// One pose as channels.
pub type Channels = [f64; CHANNELS];

/// The model families of the library, in report order.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModelKind {
    /// Cartesian DMP ([`crate::dmp`]).
    Dmp,
    /// Probabilistic movement primitive ([`crate::promp`]).
    Promp,
    /// Conditional neural movement primitive (`patient_learned::cnmp`).
    Cnmp,
    /// Learning from successful and failed demonstrations ([`crate::tlfsd`]).
    Tlfsd,
}

impl ModelKind {
    pub const ALL: [ModelKind; 4] = [ModelKind::Dmp, ModelKind::Promp, ModelKind::Cnmp, ModelKind::Tlfsd];

    /// The name in files, tables and reports.
    pub fn name(self) -> &'static str {
        match self {
            ModelKind::Dmp => "dmp",
            ModelKind::Promp => "promp",
            ModelKind::Cnmp => "cnmp",
            ModelKind::Tlfsd => "tlfsd",
        }
    }

    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.name() == name)
    }
}

/// A model that generates an MP's whole path from a start pose to a goal pose.
pub trait PathModel: Send + Sync {
    fn kind(&self) -> ModelKind;
    /// The path from `start` to `goal` as `frames` poses evenly spaced over the MP's learned
    /// duration, the first at the start.
    fn path(&self, start: &ArmPose, goal: &ArmPose, frames: usize) -> Vec<ArmPose>;
}

/// A shared model, as a library holds the ones it does not own (the CNMP).
pub type SharedModel = Arc<dyn PathModel>;

/// The movement frame of one movement (module docs): channels from poses and back.
#[derive(Clone, Copy, Debug)]
pub struct ShapeFrame {
    start: ArmPose,
    frames: MovementFrames,
}

/// An MP's reference displacements (the movement frames' targets), learned with its shape.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct References {
    pub position_m: [f64; 3],
    pub rotation: [f64; 3],
}

impl References {
    /// The references of a set of demonstrations (as [`crate::dmp::CartesianDmp`] learns
    /// its own).
    pub fn of(demos: &[Vec<ArmPose>]) -> Self {
        let ends = demos.iter().filter(|d| !d.is_empty()).map(|d| (d[0], d[d.len() - 1]));
        let position = reference(ends.clone().map(|(a, b)| b.position_m - a.position_m));
        let rotation = reference(ends.map(|(a, b)| rotation_between(&a.orientation, &b.orientation)));
        Self { position_m: position.into(), rotation: rotation.into() }
    }

    pub fn is_finite(&self) -> bool {
        self.position_m.iter().chain(&self.rotation).all(|v| v.is_finite())
    }
}

impl ShapeFrame {
    /// The frame of the movement from `start` to `goal` against `refs`.
    pub fn new(start: &ArmPose, goal: &ArmPose, refs: &References) -> Self {
        let frames = MovementFrames {
            position: movement_frame(
                &(goal.position_m - start.position_m),
                &Vector3::from(refs.position_m),
                MIN_DISPLACEMENT_M,
            ),
            rotation: movement_frame(
                &rotation_between(&start.orientation, &goal.orientation),
                &Vector3::from(refs.rotation),
                MIN_ROTATION_RAD,
            ),
        };
        Self { start: *start, frames }
    }

    /// The frame of the movement from `start` to `goal` and the channels it begins and ends
    /// with: what a model conditions on.
    pub fn with_endpoints(start: &ArmPose, goal: &ArmPose, refs: &References) -> (Self, Channels, Channels) {
        let frame = Self::new(start, goal, refs);
        let (a, z) = (frame.channels(start), frame.channels(goal));
        (frame, a, z)
    }

    /// `pose` as channels.
    pub fn channels(&self, pose: &ArmPose) -> Channels {
        let p = self.frames.local_position(&(pose.position_m - self.start.position_m));
        let r = self.frames.local_rotation(&rotation_between(&self.start.orientation, &pose.orientation));
        [p.x, p.y, p.z, r.x, r.y, r.z, pose.gripper_rad]
    }

    /// The pose that `c` stands for.
    pub fn pose(&self, c: &Channels) -> ArmPose {
        let p = self.frames.world_position(&Vector3::new(c[0], c[1], c[2]));
        let r = self.frames.world_rotation(&Vector3::new(c[3], c[4], c[5]));
        ArmPose {
            position_m: self.start.position_m + p,
            orientation: UnitQuaternion::from_scaled_axis(r) * self.start.orientation,
            gripper_rad: c[6],
        }
    }
}

/// An MP's demonstrations as channels (module docs), with whether each one succeeded.
#[derive(Clone, Debug)]
pub struct ShapeData {
    /// The median frame count every demonstration was resampled to.
    pub frames: usize,
    /// The median duration, seconds.
    pub duration_s: f64,
    pub refs: References,
    /// Per demonstration, `frames` channel vectors.
    pub demos: Vec<Vec<Channels>>,
    pub succeeded: Vec<bool>,
}

impl ShapeData {
    /// `demos` (each with whether it succeeded) resampled and mapped to channels.
    pub fn new(demos: &[(Demonstration, bool)]) -> Result<Self> {
        if demos.is_empty() {
            return Err(PrimitiveError::NoDemonstrations);
        }
        for (index, (d, _)) in demos.iter().enumerate() {
            if d.poses.len() < 3
                || !d.poses.iter().all(ArmPose::is_finite)
                || !d.rate_hz.is_finite()
                || d.rate_hz <= 0.0
            {
                let reason =
                    format!("{} poses at {} Hz, all finite: a shape needs 3 or more", d.poses.len(), d.rate_hz);
                return Err(PrimitiveError::BadDemonstration { index, reason });
            }
        }
        let mut lengths: Vec<usize> = demos.iter().map(|(d, _)| d.poses.len()).collect();
        lengths.sort_unstable();
        let frames = lengths[lengths.len() / 2];
        let mut rates: Vec<f64> = demos.iter().map(|(d, _)| d.rate_hz).collect();
        rates.sort_by(f64::total_cmp);
        let duration_s = (frames - 1) as f64 / rates[rates.len() / 2];
        let resampled: Vec<Vec<ArmPose>> = demos.iter().map(|(d, _)| resample(d.poses, frames)).collect();
        let refs = References::of(&resampled);
        let channels = resampled
            .iter()
            .map(|poses| {
                let frame = ShapeFrame::new(&poses[0], &poses[frames - 1], &refs);
                poses.iter().map(|p| frame.channels(p)).collect()
            })
            .collect();
        Ok(Self { frames, duration_s, refs, demos: channels, succeeded: demos.iter().map(|(_, ok)| *ok).collect() })
    }

    /// The phase of frame `k` of `frames` (0 at the first, 1 at the last).
    pub fn phase(k: usize, frames: usize) -> f64 {
        k as f64 / (frames.max(2) - 1) as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose(x: f64, y: f64, yaw: f64, jaw: f64) -> ArmPose {
        ArmPose {
            position_m: Vector3::new(x, y, 0.01),
            orientation: UnitQuaternion::from_euler_angles(0.0, 0.0, yaw),
            gripper_rad: jaw,
        }
    }

    #[test]
    fn channels_round_trip_and_mirror_reaches_share_one_shape() {
        let refs = References { position_m: [0.04, 0.0, 0.0], rotation: [0.0, 0.0, 0.3] };
        let (a, b) = (pose(0.0, 0.0, 0.1, 0.2), pose(-0.02, 0.03, 0.5, 0.9));
        let frame = ShapeFrame::new(&a, &b, &refs);
        let back = frame.pose(&frame.channels(&b));
        assert!((back.position_m - b.position_m).norm() < 1e-12);
        assert!(back.orientation.angle_to(&b.orientation) < 1e-9);
        assert_eq!(back.gripper_rad, 0.9);
        // The goal of any long enough movement lies on the reference in its own frame.
        let c = frame.channels(&b);
        assert!((c[0] - 0.04).abs() < 1e-12 && c[1].abs() < 1e-12 && c[2].abs() < 1e-12, "{c:?}");
        assert!((c[5] - 0.3).abs() < 1e-9, "{c:?}");
        let left = ShapeFrame::new(&a, &pose(-0.05, 0.0, 0.1, 0.2), &refs).channels(&pose(-0.05, 0.0, 0.1, 0.2));
        assert!((left[0] - 0.04).abs() < 1e-12, "a reach to the other side maps onto the same reference");
    }
}
