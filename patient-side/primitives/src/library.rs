//! A library of DMPs, one per MP, learned from the labelled segments of demonstrations.
//!
//! A segment is a maximal run of frames in which one arm does one MP (Idle is not an MP to
//! learn). Both arms' segments of an MP train its one DMP, as the paper learns one model per
//! MP: the task frame is shared, and an MP's shape (approach, lift, release) does not depend
//! on the hand.

use std::collections::BTreeMap;

use teleop_protocol::pose::ArmPose;
use teleop_protocol::task::MotionPrimitive;
use teleop_protocol::wire::ARM_COUNT;

use serde::{Deserialize, Serialize};

use crate::dmp::{CartesianDmp, Demonstration, DmpConfig, DmpFile};
use crate::{PrimitiveError, Result};

/// One arm doing one MP, frames `start..start + poses.len()` of its trial.
#[derive(Clone, Debug, PartialEq)]
pub struct Segment {
    pub mp: MotionPrimitive,
    pub arm: usize,
    pub start: usize,
    pub poses: Vec<ArmPose>,
    pub rate_hz: f64,
}

/// The segments of a trial: its frames (both arms, task frame) and each frame's MP per arm.
/// Runs shorter than `min_frames` are left out (a DMP needs a few frames to differentiate).
pub fn segments(
    frames: &[[ArmPose; ARM_COUNT]],
    labels: &[[MotionPrimitive; ARM_COUNT]],
    rate_hz: f64,
    min_frames: usize,
) -> Vec<Segment> {
    let n = frames.len().min(labels.len());
    let mut out = Vec::new();
    for arm in 0..ARM_COUNT {
        let mut start = 0;
        for k in 1..=n {
            if k < n && labels[k][arm] == labels[start][arm] {
                continue;
            }
            let mp = labels[start][arm];
            if mp != MotionPrimitive::Idle && k - start >= min_frames {
                let poses = frames[start..k].iter().map(|f| f[arm]).collect();
                out.push(Segment { mp, arm, start, poses, rate_hz });
            }
            start = k;
        }
    }
    out
}

/// One learned DMP per MP.
#[derive(Clone, Debug, Default)]
pub struct DmpLibrary {
    pub by_mp: BTreeMap<MotionPrimitive, CartesianDmp>,
    /// Segments each DMP learned from.
    pub demonstrations: BTreeMap<MotionPrimitive, usize>,
}

impl DmpLibrary {
    /// Learns a DMP for every MP that has segments.
    pub fn learn(cfg: &DmpConfig, segments: &[Segment]) -> Result<Self> {
        let mut by: BTreeMap<MotionPrimitive, Vec<Demonstration>> = BTreeMap::new();
        for s in segments {
            by.entry(s.mp).or_default().push(Demonstration { poses: &s.poses, rate_hz: s.rate_hz });
        }
        let mut lib = Self::default();
        for (mp, demos) in by {
            lib.demonstrations.insert(mp, demos.len());
            lib.by_mp.insert(mp, CartesianDmp::learn(cfg.clone(), &demos)?);
        }
        Ok(lib)
    }
}

/// A library as a file holds it: what it was learned from, then one DMP per MP.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LibraryFile {
    /// [`LIBRARY_FORMAT`].
    pub format: String,
    /// Where it came from: the data set's manifest, the fold, the git revision, the command.
    pub made_from: BTreeMap<String, String>,
    pub by_mp: Vec<LibraryEntry>,
}

/// One MP's DMP in a [`LibraryFile`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LibraryEntry {
    /// The MP's label ([`MotionPrimitive::label`]).
    pub mp: String,
    pub demonstrations: usize,
    pub dmp: DmpFile,
}

/// The format a [`LibraryFile`] names.
pub const LIBRARY_FORMAT: &str = "teleop-dmp-library/1";

impl DmpLibrary {
    /// The library as a file holds it.
    pub fn to_file(&self, made_from: BTreeMap<String, String>) -> LibraryFile {
        let by_mp = self
            .by_mp
            .iter()
            .map(|(mp, d)| LibraryEntry {
                mp: mp.label().to_string(),
                demonstrations: self.demonstrations.get(mp).copied().unwrap_or(0),
                dmp: d.into(),
            })
            .collect();
        LibraryFile { format: LIBRARY_FORMAT.into(), made_from, by_mp }
    }

    /// The library a file holds; refuses another format, an unknown MP or a bad DMP.
    pub fn from_file(f: LibraryFile) -> Result<Self> {
        if f.format != LIBRARY_FORMAT {
            return Err(PrimitiveError::Config(format!("format `{}`, expected `{LIBRARY_FORMAT}`", f.format)));
        }
        let mut lib = Self::default();
        for e in f.by_mp {
            let mp = MotionPrimitive::from_label(&e.mp)
                .ok_or_else(|| PrimitiveError::Config(format!("unknown MP `{}`", e.mp)))?;
            lib.demonstrations.insert(mp, e.demonstrations);
            lib.by_mp.insert(mp, CartesianDmp::try_from(e.dmp)?);
        }
        Ok(lib)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn segments_are_the_runs_of_one_mp_per_arm_without_idle_or_short_runs() {
        use MotionPrimitive::{GraspGrasperPeg as G, Idle as I, TouchGrasperPeg as T};
        let labels = [[T, I], [T, I], [T, T], [G, T], [G, T], [G, I], [I, I]];
        let frames: Vec<[ArmPose; ARM_COUNT]> = (0..labels.len())
            .map(|k| {
                let mut p = ArmPose::identity();
                p.position_m = Vector3::new(k as f64, 0.0, 0.0);
                [p, p]
            })
            .collect();
        let s = segments(&frames, &labels, 30.0, 3);
        let found: Vec<(MotionPrimitive, usize, usize, usize)> =
            s.iter().map(|s| (s.mp, s.arm, s.start, s.poses.len())).collect();
        assert_eq!(found, vec![(T, 0, 0, 3), (G, 0, 3, 3), (T, 1, 2, 3)]);
        assert_eq!(s[1].poses[0].position_m.x, 3.0);
        assert_eq!(segments(&frames, &labels, 30.0, 4).len(), 0);
    }

    #[test]
    fn a_library_file_round_trips_bit_for_bit_and_bad_files_are_refused() {
        let poses: Vec<ArmPose> = (0..20)
            .map(|k| {
                let mut p = ArmPose::identity();
                p.position_m = Vector3::new(k as f64 * 1e-3, 0.0, 0.0);
                p.orientation = nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.0, k as f64 * 0.01);
                p
            })
            .collect();
        let s = vec![Segment { mp: MotionPrimitive::TouchGrasperPeg, arm: 0, start: 0, poses, rate_hz: 30.0 }];
        let lib = DmpLibrary::learn(&DmpConfig::default(), &s).unwrap();
        let file = lib.to_file(BTreeMap::from([("fold".into(), "all".into())]));
        let back = DmpLibrary::from_file(file.clone()).unwrap();
        assert_eq!(back.by_mp, lib.by_mp);
        assert_eq!(back.demonstrations, lib.demonstrations);
        let mut wrong = file.clone();
        wrong.format = "other".into();
        assert!(DmpLibrary::from_file(wrong).is_err());
        let mut short = file.clone();
        short.by_mp[0].dmp.centers.pop();
        assert!(DmpLibrary::from_file(short).is_err());
        let mut nan = file;
        nan.by_mp[0].dmp.linear_weights[2][5] = f64::NAN;
        assert!(DmpLibrary::from_file(nan).is_err());
    }
}
