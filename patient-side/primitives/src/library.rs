//! The primitive library: per MP a Cartesian DMP, a ProMP and a TLFSD model learned from the
//! labelled segments of demonstrations, any model the library does not own (the CNMP of
//! `patient-learned`, attached by its loader), and the model chosen for each MP.
//!
//! A segment is a maximal run of frames in which one arm does one MP (Idle is not an MP to
//! learn). Both arms' segments of an MP train its models, as the paper learns one model per
//! MP: the task frame is shared, and an MP's shape (approach, lift, release) does not depend
//! on the hand. A segment also says whether the MP succeeded (the data set's outcome labels;
//! without them, every segment did), which only TLFSD reads.
//!
//! **The choice.** [`DmpLibrary::selected`] names the model per MP that the planner runs
//! (absent: the DMP). It is made on validation trials inside the training folds
//! (`patient_eval::library_fit`) and written to the file with the validation scores it was
//! made on ([`LibraryEntry::validation`]).

use std::collections::BTreeMap;
use std::sync::Arc;

use teleop_protocol::pose::ArmPose;
use teleop_protocol::task::MotionPrimitive;
use teleop_protocol::wire::ARM_COUNT;

use serde::{Deserialize, Serialize};

use crate::dmp::{CartesianDmp, Demonstration, DmpConfig, DmpFile};
use crate::promp::{ProMp, ProMpConfig};
use crate::shape::{ModelKind, PathModel, ShapeData, SharedModel};
use crate::tlfsd::{Tlfsd, TlfsdConfig};
use crate::{PrimitiveError, Result};

/// One arm doing one MP, frames `start..start + poses.len()` of its trial.
#[derive(Clone, Debug, PartialEq)]
pub struct Segment {
    pub mp: MotionPrimitive,
    pub arm: usize,
    pub start: usize,
    pub poses: Vec<ArmPose>,
    pub rate_hz: f64,
    /// Whether the MP succeeded (outcome labels; `true` without them).
    pub succeeded: bool,
}

/// The segments of a trial: its frames (both arms, task frame) and each frame's MP per arm.
/// Runs shorter than `min_frames` are left out (a DMP needs a few frames to differentiate).
/// Every segment is marked succeeded; the caller applies outcome labels.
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
                out.push(Segment { mp, arm, start, poses, rate_hz, succeeded: true });
            }
            start = k;
        }
    }
    out
}

/// The constants of every model family the library learns itself.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LibraryConfig {
    pub dmp: DmpConfig,
    pub promp: ProMpConfig,
    pub tlfsd: TlfsdConfig,
}

/// The library (module docs).
#[derive(Clone, Default)]
pub struct DmpLibrary {
    pub by_mp: BTreeMap<MotionPrimitive, Arc<CartesianDmp>>,
    /// Segments each MP's models learned from.
    pub demonstrations: BTreeMap<MotionPrimitive, usize>,
    pub promp: BTreeMap<MotionPrimitive, ProMp>,
    pub tlfsd: BTreeMap<MotionPrimitive, Tlfsd>,
    /// Models the library does not own, attached by their loaders (the CNMP).
    pub attached: BTreeMap<(MotionPrimitive, ModelKind), SharedModel>,
    /// The model the planner runs per MP (absent: the DMP).
    pub selected: BTreeMap<MotionPrimitive, ModelKind>,
    /// The validation scores the choice was made on: per MP and model, position RMSE mm and
    /// orientation RMSE rad.
    pub validation: BTreeMap<MotionPrimitive, BTreeMap<ModelKind, [f64; 2]>>,
}

impl std::fmt::Debug for DmpLibrary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DmpLibrary")
            .field("mps", &self.by_mp.keys().collect::<Vec<_>>())
            .field("attached", &self.attached.keys().collect::<Vec<_>>())
            .field("selected", &self.selected)
            .finish()
    }
}

impl DmpLibrary {
    /// Learns a DMP for every MP that has segments (the other families: [`Self::learn_all`]).
    pub fn learn(cfg: &DmpConfig, segments: &[Segment]) -> Result<Self> {
        let mut lib = Self::default();
        for (mp, demos) in by_mp(segments) {
            lib.demonstrations.insert(mp, demos.len());
            let d: Vec<Demonstration> = demos.iter().map(|(d, _)| *d).collect();
            lib.by_mp.insert(mp, Arc::new(CartesianDmp::learn(cfg.clone(), &d)?));
        }
        Ok(lib)
    }

    /// Learns the DMP, the ProMP and the TLFSD model of every MP that has segments.
    pub fn learn_all(cfg: &LibraryConfig, segments: &[Segment]) -> Result<Self> {
        let mut lib = Self::learn(&cfg.dmp, segments)?;
        for (mp, demos) in by_mp(segments) {
            let data = ShapeData::new(&demos)?;
            lib.promp.insert(mp, ProMp::learn(cfg.promp.clone(), &data)?);
            lib.tlfsd.insert(mp, Tlfsd::learn(cfg.tlfsd.clone(), &data)?);
        }
        Ok(lib)
    }

    /// The model of `kind` for `mp`, if the library has it.
    pub fn model(&self, mp: MotionPrimitive, kind: ModelKind) -> Option<&dyn PathModel> {
        match kind {
            ModelKind::Dmp => self.by_mp.get(&mp).map(|d| d.as_ref() as &dyn PathModel),
            ModelKind::Promp => self.promp.get(&mp).map(|m| m as &dyn PathModel),
            ModelKind::Tlfsd => self.tlfsd.get(&mp).map(|m| m as &dyn PathModel),
            ModelKind::Cnmp => self.attached.get(&(mp, kind)).map(|m| m.as_ref()),
        }
    }

    /// The model the planner runs for `mp`: the chosen one if the library has it, else the
    /// DMP.
    pub fn chosen(&self, mp: MotionPrimitive) -> ModelKind {
        match self.selected.get(&mp) {
            Some(k) if self.model(mp, *k).is_some() => *k,
            _ => ModelKind::Dmp,
        }
    }
}

/// `segments` by MP, as demonstrations with whether each succeeded.
fn by_mp(segments: &[Segment]) -> BTreeMap<MotionPrimitive, Vec<(Demonstration<'_>, bool)>> {
    let mut by: BTreeMap<MotionPrimitive, Vec<(Demonstration, bool)>> = BTreeMap::new();
    for s in segments {
        by.entry(s.mp).or_default().push((Demonstration { poses: &s.poses, rate_hz: s.rate_hz }, s.succeeded));
    }
    by
}

/// A library as a file holds it: what it was learned from, then every model per MP.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LibraryFile {
    /// [`LIBRARY_FORMAT`] (or [`LIBRARY_FORMAT_V1`], DMPs only).
    pub format: String,
    /// Where it came from: the data set's manifest, the fold, the git revision, the command.
    pub made_from: BTreeMap<String, String>,
    /// Files beside this one that hold the models it does not own, by model name (the
    /// CNMP: `{"cnmp": "<stem>"}`, `<stem>.json` and `<stem>.safetensors`).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub attached: BTreeMap<String, String>,
    pub by_mp: Vec<LibraryEntry>,
}

/// One MP's models in a [`LibraryFile`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LibraryEntry {
    /// The MP's label ([`MotionPrimitive::label`]).
    pub mp: String,
    pub demonstrations: usize,
    pub dmp: DmpFile,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub promp: Option<ProMp>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tlfsd: Option<Tlfsd>,
    /// The model the planner runs ([`ModelKind::name`]; absent: `dmp`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub selected: Option<String>,
    /// Validation position RMSE mm and orientation RMSE rad per model name.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub validation: BTreeMap<String, [f64; 2]>,
}

/// The format a [`LibraryFile`] names.
pub const LIBRARY_FORMAT: &str = "teleop-primitive-library/2";
/// The first format: one DMP per MP (still read).
pub const LIBRARY_FORMAT_V1: &str = "teleop-dmp-library/1";

impl DmpLibrary {
    /// The library as a file holds it (attached models are named by the caller in
    /// `attached`).
    pub fn to_file(&self, made_from: BTreeMap<String, String>, attached: BTreeMap<String, String>) -> LibraryFile {
        let by_mp = self
            .by_mp
            .iter()
            .map(|(mp, d)| LibraryEntry {
                mp: mp.label().to_string(),
                demonstrations: self.demonstrations.get(mp).copied().unwrap_or(0),
                dmp: d.as_ref().into(),
                promp: self.promp.get(mp).cloned(),
                tlfsd: self.tlfsd.get(mp).cloned(),
                selected: self.selected.get(mp).map(|k| k.name().to_string()),
                validation: self
                    .validation
                    .get(mp)
                    .map(|v| v.iter().map(|(k, s)| (k.name().to_string(), *s)).collect())
                    .unwrap_or_default(),
            })
            .collect();
        LibraryFile { format: LIBRARY_FORMAT.into(), made_from, attached, by_mp }
    }

    /// The library a file holds; refuses another format, an unknown MP or model, or a bad
    /// model. Attached models are the caller's to load ([`LibraryFile::attached`]).
    pub fn from_file(f: LibraryFile) -> Result<Self> {
        if f.format != LIBRARY_FORMAT && f.format != LIBRARY_FORMAT_V1 {
            return Err(PrimitiveError::Config(format!("format `{}`, expected `{LIBRARY_FORMAT}`", f.format)));
        }
        let mut lib = Self::default();
        for e in f.by_mp {
            let mp = MotionPrimitive::from_label(&e.mp)
                .ok_or_else(|| PrimitiveError::Config(format!("unknown MP `{}`", e.mp)))?;
            let kind = |name: &str| {
                ModelKind::from_name(name)
                    .ok_or_else(|| PrimitiveError::Config(format!("{}: unknown model `{name}`", e.mp)))
            };
            lib.demonstrations.insert(mp, e.demonstrations);
            lib.by_mp.insert(mp, Arc::new(CartesianDmp::try_from(e.dmp)?));
            if let Some(m) = e.promp {
                m.validate()?;
                lib.promp.insert(mp, m);
            }
            if let Some(m) = e.tlfsd {
                m.validate()?;
                lib.tlfsd.insert(mp, m);
            }
            if let Some(name) = &e.selected {
                lib.selected.insert(mp, kind(name)?);
            }
            let scores: Result<BTreeMap<ModelKind, [f64; 2]>> =
                e.validation.iter().map(|(k, v)| Ok((kind(k)?, *v))).collect();
            let scores = scores?;
            if !scores.is_empty() {
                lib.validation.insert(mp, scores);
            }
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
        let s: Vec<Segment> = (0..3)
            .map(|i| Segment {
                mp: MotionPrimitive::TouchGrasperPeg,
                arm: 0,
                start: 0,
                poses: poses.iter().map(|p| ArmPose { gripper_rad: 0.1 * i as f64, ..*p }).collect(),
                rate_hz: 30.0,
                succeeded: i != 1,
            })
            .collect();
        let mut lib = DmpLibrary::learn_all(&LibraryConfig::default(), &s).unwrap();
        lib.selected.insert(MotionPrimitive::TouchGrasperPeg, ModelKind::Tlfsd);
        let file = lib.to_file(BTreeMap::from([("fold".into(), "all".into())]), BTreeMap::new());
        let back = DmpLibrary::from_file(file.clone()).unwrap();
        assert_eq!(back.by_mp, lib.by_mp);
        assert_eq!(back.demonstrations, lib.demonstrations);
        assert_eq!((&back.promp, &back.tlfsd), (&lib.promp, &lib.tlfsd));
        assert_eq!(back.chosen(MotionPrimitive::TouchGrasperPeg), ModelKind::Tlfsd);
        assert_eq!(lib.tlfsd[&MotionPrimitive::TouchGrasperPeg].failures, 1);
        let mut unknown = file.clone();
        unknown.by_mp[0].selected = Some("spline".into());
        assert!(DmpLibrary::from_file(unknown).is_err());
        let mut v1 = file.clone();
        (v1.format, v1.by_mp[0].promp, v1.by_mp[0].tlfsd, v1.by_mp[0].selected) =
            (LIBRARY_FORMAT_V1.into(), None, None, None);
        assert_eq!(DmpLibrary::from_file(v1).unwrap().chosen(MotionPrimitive::TouchGrasperPeg), ModelKind::Dmp);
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
