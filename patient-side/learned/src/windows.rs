//! A data set's trials as what the learned models read: per frame, both arms' K11 features
//! (`teleop_data::dataset::k11_features`: position, unit quaternion, gripper, velocity), and
//! per frame and arm the labelled motion primitive as a class index.
//!
//! A window of `w` frames ending at frame `t` (`t ≥ w − 1`) is the model's input; its target is
//! the MP of frame `t` on each arm. Features are standardised with the training set's mean and
//! standard deviation ([`Normalizer`]); a value that is not finite, or lies more than
//! [`Normalizer::CLAMP`] deviations out, is replaced or clamped and counted, so it never
//! reaches the model as it is.

use nalgebra::UnitQuaternion;
use teleop_data::compass::KinematicsTrial;
use teleop_data::dataset::{k11_features, Trial, K11};
use teleop_protocol::pose::ArmPose;
use teleop_protocol::task::MotionPrimitive;
use teleop_protocol::wire::ARM_COUNT;

/// Features per arm (K11).
pub const FEATURES_PER_ARM: usize = 11;
/// Features per frame: both arms.
pub const FEATURES: usize = FEATURES_PER_ARM * ARM_COUNT;
/// MP classes: [`MotionPrimitive::ALL`], in its order.
pub const CLASSES: usize = MotionPrimitive::ALL.len();

/// The class index of an MP.
pub fn class_of(mp: MotionPrimitive) -> u32 {
    MotionPrimitive::ALL.iter().position(|m| *m == mp).unwrap_or(0) as u32
}

/// The MP of a class index (Idle for one out of range).
pub fn mp_of(class: u32) -> MotionPrimitive {
    MotionPrimitive::ALL.get(class as usize).copied().unwrap_or(MotionPrimitive::Idle)
}

/// The vocabulary as saved with a model: the MPs' labels in class order.
pub fn vocabulary() -> Vec<String> {
    MotionPrimitive::ALL.iter().map(|m| m.label().to_string()).collect()
}

/// One trial's features and labels.
#[derive(Clone, Debug)]
pub struct TrialFeatures {
    pub name: String,
    pub subject: String,
    pub trial: u32,
    pub frames: Vec<[f32; FEATURES]>,
    /// Per frame, the class of each arm's MP; `None` for an unlabelled trial.
    pub labels: Option<Vec<[u32; ARM_COUNT]>>,
}

/// The features and labels of `trial`.
pub fn trial_features(trial: &Trial) -> TrialFeatures {
    let frames = k11_features(&trial.kinematics).iter().map(frame_of).collect();
    let labels = trial.labels.as_ref().map(|l| l.iter().map(|f| f.arm.map(class_of)).collect());
    TrialFeatures {
        name: format!("{}_T{:02}", trial.subject, trial.trial),
        subject: trial.subject.clone(),
        trial: trial.trial,
        frames,
        labels,
    }
}

/// Per-feature standardisation fitted on training trials.
#[derive(Clone, Debug, PartialEq)]
pub struct Normalizer {
    pub mean: [f32; FEATURES],
    pub std: [f32; FEATURES],
}

impl Normalizer {
    /// Standardised values beyond ± this are clamped.
    pub const CLAMP: f32 = 8.0;

    /// Mean and standard deviation of every feature over `trials` (a constant feature gets a
    /// deviation of 1).
    pub fn fit(trials: &[&TrialFeatures]) -> Self {
        let mut sum = [0f64; FEATURES];
        let mut sq = [0f64; FEATURES];
        let mut n = 0f64;
        for f in trials.iter().flat_map(|t| &t.frames) {
            for i in 0..FEATURES {
                if f[i].is_finite() {
                    sum[i] += f[i] as f64;
                    sq[i] += (f[i] as f64).powi(2);
                }
            }
            n += 1.0;
        }
        let n = n.max(1.0);
        let mean: [f32; FEATURES] = std::array::from_fn(|i| (sum[i] / n) as f32);
        let std = std::array::from_fn(|i| {
            let var = sq[i] / n - (sum[i] / n).powi(2);
            if var > 1e-18 {
                var.sqrt() as f32
            } else {
                1.0
            }
        });
        Self { mean, std }
    }

    /// One frame standardised; returns how many values had to be replaced or clamped.
    pub fn apply(&self, frame: &[f32; FEATURES], out: &mut [f32]) -> usize {
        let mut fixed = 0;
        for i in 0..FEATURES {
            let z = (frame[i] - self.mean[i]) / self.std[i];
            out[i] = if !z.is_finite() {
                fixed += 1;
                0.0
            } else if z.abs() > Self::CLAMP {
                fixed += 1;
                z.clamp(-Self::CLAMP, Self::CLAMP)
            } else {
                z
            };
        }
        fixed
    }
}

/// `pose` with its quaternion's sign on the side of `norm`'s mean quaternion for arm `a`
/// (`q` and `−q` are one rotation, but not one feature vector: forward kinematics and a data
/// set may pick either).
pub fn in_training_hemisphere(norm: &Normalizer, a: usize, mut pose: ArmPose) -> ArmPose {
    let o = a * FEATURES_PER_ARM + 3;
    let m = &norm.mean[o..o + 4];
    let q = pose.orientation.coords;
    let dot = q.x * m[0] as f64 + q.y * m[1] as f64 + q.z * m[2] as f64 + q.w * m[3] as f64;
    if dot < 0.0 {
        pose.orientation = UnitQuaternion::new_unchecked(-pose.orientation.into_inner());
    }
    pose
}

/// K11 features of a window of consecutive frames at `rate_hz`, from the window alone (central
/// differences inside it, a backward one at its newest frame: nothing after the window enters),
/// each quaternion in `norm`'s hemisphere. What the online models see, and what the predictor
/// trains on (a central difference at the last frame would show it the future).
pub fn window_features(frames: &[[ArmPose; ARM_COUNT]], rate_hz: f64, norm: &Normalizer) -> Vec<[f32; FEATURES]> {
    let trial = KinematicsTrial {
        name: String::new(),
        rate_hz,
        frames: frames.iter().map(|f| std::array::from_fn(|a| in_training_hemisphere(norm, a, f[a]))).collect(),
    };
    k11_features(&trial).iter().map(frame_of).collect()
}

/// Both arms' K11 features as one frame of the models' input.
fn frame_of(arms: &[K11; ARM_COUNT]) -> [f32; FEATURES] {
    let mut f = [0f32; FEATURES];
    for (a, k) in arms.iter().enumerate() {
        for (i, v) in k.iter().enumerate() {
            f[a * FEATURES_PER_ARM + i] = *v as f32;
        }
    }
    f
}

/// The windows of labelled trials a pass trains or evaluates on: `(trial index, end frame)`,
/// every `stride`-th end frame from `window − 1` on.
pub fn window_index(trials: &[TrialFeatures], window: usize, stride: usize) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    for (ti, t) in trials.iter().enumerate() {
        if t.labels.is_none() || t.frames.len() < window {
            continue;
        }
        out.extend((window - 1..t.frames.len()).step_by(stride.max(1)).map(|end| (ti, end)));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn classes_round_trip_and_the_vocabulary_is_in_class_order() {
        for (i, mp) in MotionPrimitive::ALL.iter().enumerate() {
            assert_eq!(class_of(*mp), i as u32);
            assert_eq!(mp_of(i as u32), *mp);
        }
        assert_eq!(vocabulary().len(), CLASSES);
    }

    #[test]
    fn the_normalizer_standardises_and_refuses_nan() {
        let frames: Vec<[f32; FEATURES]> = (0..10).map(|k| [k as f32; FEATURES]).collect();
        let t = TrialFeatures { name: "x".into(), subject: "S01".into(), trial: 1, frames, labels: None };
        let n = Normalizer::fit(&[&t]);
        assert!((n.mean[0] - 4.5).abs() < 1e-6);
        let mut out = [0f32; FEATURES];
        assert_eq!(n.apply(&[4.5; FEATURES], &mut out), 0);
        assert!(out.iter().all(|v| v.abs() < 1e-6));
        let mut bad = [4.5; FEATURES];
        bad[3] = f32::NAN;
        bad[4] = 1e9;
        assert_eq!(n.apply(&bad, &mut out), 2);
        assert_eq!(out[3], 0.0);
        assert_eq!(out[4], Normalizer::CLAMP);
    }
}
