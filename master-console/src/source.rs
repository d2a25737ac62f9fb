//! Command sources: where the surgeon's motion comes from.
//!
//! A source gives the absolute tool poses of both arms at any time `t` (seconds from the
//! start); the console samples it at its send rate and sends the frame-to-frame deltas. One
//! mechanism therefore serves every rate: a 30 Hz trial streamed at 500 Hz is interpolated by
//! `teleop_data::interpolation` (cubic by default, `--interpolation linear` for lerp and
//! slerp), the same code the evaluation harness streams trials with.
//!
//! Sources (the `--source KIND[:PATH]` syntax):
//! - `scripted`: a bimanual reach–grasp–lift–hand-over–place cycle (12 s, repeating), a
//!   hand-written keyframe loop for smoke tests and the launcher (synthetic motion);
//! - `compass:PATH`: a COMPASS/DESK kinematics file, or the first trial of a directory; the
//!   trial's motion-primitive labels are read too when `../motion_primitives/<name>.txt`
//!   (or `<name>.txt` beside it) exists;
//! - `console-csv:FILE`: a recorded surgeon-console session (increments integrated, device
//!   units scaled by `configs/console.toml`);
//! - `netfi-log:FILE`: the same session as the study's network emulator logged it (LZ4
//!   packet log, `teleop_data::netfi_log`), with its receive times;
//! - `mcap:FILE`: the commands of a recording (`/console/command_sent`, else
//!   `/patient/command_received`);
//! - `synthetic[:SEED]`: one synthetic peg-transfer trial generated in memory
//!   (`teleop_data::synthetic`);
//! - `keyboard`, `gamepad`: a person drives the arms live (`crate::live_input`; the shells are
//!   in the binary, since they own a terminal or a device).
//!
//! Every recorded kind becomes a [`RecordedSource`]: time-stamped poses of both arms.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::{UnitQuaternion, Vector3};
use serde::Serialize;
use teleop_data::compass::{load_kinematics, resolve_trial, DataError, KinematicsTrial};
use teleop_data::console_csv::ConsoleCsvScale;
use teleop_data::dataset::ConsoleFormat;
use teleop_data::interpolation::{interpolate_frames, Interpolation};
use teleop_data::labels::{load_labels, GrasperArms};
use teleop_protocol::pose::{min_jerk, ArmPose, BimanualDelta};
use teleop_protocol::task::MotionPrimitive;
use teleop_protocol::wire::{flags, ARM_COUNT};
use teleop_record::{read_recording, records, RecordError};
use thiserror::Error;

use crate::sender::Planned;

#[derive(Debug, Error)]
pub enum SourceError {
    #[error("unknown source `{0}`: expected scripted, synthetic[:SEED], compass:PATH, console-csv:FILE, netfi-log:FILE, mcap:FILE, keyboard or gamepad")]
    Unknown(String),
    #[error("source `synthetic:SEED`: `{0}` is not a non-negative integer seed")]
    BadSeed(String),
    #[error(transparent)]
    Data(#[from] DataError),
    #[error(transparent)]
    Recording(#[from] RecordError),
    #[error("{path}: no surgeon commands on /console/command_sent or /patient/command_received")]
    NoCommands { path: String },
    #[error("{path}: record {sequence} on {topic} has schema `{schema}`, expected `teleop.SurgeonCommand`")]
    UnknownSchema { path: String, topic: String, sequence: u32, schema: String },
}

/// What a source holds (`master-console inspect`).
#[derive(Clone, Debug, Serialize)]
pub struct SourceInfo {
    pub kind: String,
    pub name: String,
    /// Frames or packets; `None` for a generated, endless source.
    pub samples: Option<usize>,
    pub duration_s: Option<f64>,
    pub rate_hz: Option<f64>,
    pub arms: usize,
    /// Per arm: number of labelled segments of each motion primitive.
    pub motion_primitive_counts: Vec<BTreeMap<String, usize>>,
    pub synthetic: bool,
    /// Where the source read from, when it did (a label file, a recording's topic, …).
    pub notes: Vec<String>,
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
    fn info(&self) -> SourceInfo;
    /// The recorded samples at their own times, for a source that has them (`stream
    /// --timing recorded`); `None` for a generated or live source.
    fn recorded_samples(&self) -> Option<&[TimedSample]> {
        None
    }
}

/// One packet per recorded sample after `start_s`, at its own time (from `start_s`, divided
/// by `speed`), carrying the delta from the sample before: the recording's cadence, jitter
/// and bunching as they were (`replay`, `stream --timing recorded`).
pub fn packets_at_recorded_times(samples: &[TimedSample], start_s: f64, speed: f64) -> Vec<Planned> {
    samples
        .windows(2)
        .filter(|w| w[1].t_s >= start_s)
        .map(|w| Planned {
            t_s: (w[1].t_s - start_s) / speed,
            delta: BimanualDelta { arms: std::array::from_fn(|arm| w[0].poses[arm].delta_to(&w[1].poses[arm])) },
            pedal_engaged: w[1].pedal_engaged,
            motion_primitive: w[1].motion_primitive,
        })
        .collect()
}

/// Options the recorded sources need.
#[derive(Clone, Debug, Default)]
pub struct SourceOptions {
    pub looped: bool,
    pub console_csv: ConsoleCsvScale,
    /// How a recorded source interpolates between its samples.
    pub interpolation: Interpolation,
}

/// Parses a `--source` spec.
pub fn open_source(spec: &str, opts: &SourceOptions) -> Result<Box<dyn CommandSource>, SourceError> {
    if spec == "scripted" {
        return Ok(Box::new(ScriptedPegTransfer::new()));
    }
    if spec == "synthetic" || spec.starts_with("synthetic:") {
        let seed = match spec.strip_prefix("synthetic:") {
            Some(s) => s.parse::<u64>().map_err(|_| SourceError::BadSeed(s.to_string()))?,
            None => 1,
        };
        return Ok(Box::new(RecordedSource::synthetic(seed, opts.looped)?.with_interpolation(opts.interpolation)));
    }
    if let Some(path) = spec.strip_prefix("compass:") {
        let file = resolve_trial(&PathBuf::from(path))?;
        let trial = load_kinematics(&file)?;
        return Ok(Box::new(
            RecordedSource::from_trial(trial, &file, opts.looped)?.with_interpolation(opts.interpolation),
        ));
    }
    if let Some((format, path)) = ConsoleFormat::split_spec(spec) {
        let source = RecordedSource::from_console_session(Path::new(path), format, &opts.console_csv, opts.looped)?;
        return Ok(Box::new(source.with_interpolation(opts.interpolation)));
    }
    if let Some(path) = spec.strip_prefix("mcap:") {
        return Ok(Box::new(
            RecordedSource::from_mcap(Path::new(path), opts.looped)?.with_interpolation(opts.interpolation),
        ));
    }
    Err(SourceError::Unknown(spec.to_string()))
}

/// The labels beside a COMPASS kinematics file, if any.
fn find_labels(kinematics: &Path) -> Option<PathBuf> {
    let stem = kinematics.file_stem()?;
    let dir = kinematics.parent()?;
    let name = format!("{}.txt", stem.to_string_lossy());
    [dir.parent().map(|p| p.join("motion_primitives").join(&name)), Some(dir.join(&name))]
        .into_iter()
        .flatten()
        .find(|p| p.is_file())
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

/// Left grasper (PSM2, as in COMPASS; see `teleop_data::labels`): picks the peg, lifts it,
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
    fn info(&self) -> SourceInfo {
        let per_cycle = |frames: &[Keyframe]| {
            let mut m = BTreeMap::new();
            for k in frames.iter().skip(1).filter(|k| k.mp != MotionPrimitive::Idle) {
                *m.entry(k.mp.label().to_string()).or_insert(0) += 1;
            }
            m
        };
        SourceInfo {
            kind: "scripted".into(),
            name: "scripted peg transfer".into(),
            samples: None,
            duration_s: None,
            rate_hz: None,
            arms: ARM_COUNT,
            motion_primitive_counts: vec![per_cycle(RIGHT), per_cycle(LEFT)],
            synthetic: true,
            notes: vec![format!("endless; MP counts are per {} s cycle", self.cycle_s)],
        }
    }
}

/// One time-stamped sample of a recorded source.
#[derive(Clone, Copy, Debug)]
pub struct TimedSample {
    pub t_s: f64,
    pub poses: [ArmPose; ARM_COUNT],
    pub pedal_engaged: bool,
    pub motion_primitive: [Option<MotionPrimitive>; ARM_COUNT],
}

/// A trial's frames at its frame rate, with per-arm labels where given.
fn trial_samples(trial: &KinematicsTrial, labels: Option<&[teleop_data::labels::FrameLabels]>) -> Vec<TimedSample> {
    trial
        .frames
        .iter()
        .enumerate()
        .map(|(k, f)| TimedSample {
            t_s: k as f64 / trial.rate_hz,
            poses: *f,
            pedal_engaged: true,
            motion_primitive: labels.and_then(|l| l.get(k)).map_or([None; ARM_COUNT], |l| l.arm.map(Some)),
        })
        .collect()
}

/// A recorded source: time-stamped poses, interpolated between samples by its
/// [`Interpolation`] (cubic unless set).
pub struct RecordedSource {
    kind: &'static str,
    interpolation: Interpolation,
    name: String,
    samples: Vec<TimedSample>,
    looped: bool,
    notes: Vec<String>,
    synthetic: bool,
}

impl RecordedSource {
    pub fn new(kind: &'static str, name: String, samples: Vec<TimedSample>, looped: bool) -> Self {
        Self {
            kind,
            interpolation: Interpolation::default(),
            name,
            samples,
            looped,
            notes: Vec::new(),
            synthetic: false,
        }
    }

    /// The same source, interpolated by `interpolation`.
    pub fn with_interpolation(mut self, interpolation: Interpolation) -> Self {
        self.interpolation = interpolation;
        self
    }

    /// A COMPASS trial at its frame rate, with its labels where they can be found.
    pub fn from_trial(trial: KinematicsTrial, file: &Path, looped: bool) -> Result<Self, SourceError> {
        let n = trial.frames.len();
        let mut notes = Vec::new();
        let labels = match find_labels(file) {
            Some(p) => {
                notes.push(format!("labels: {}", p.display()));
                Some(load_labels(&p)?.per_frame(n, GrasperArms::default())?)
            }
            None => None,
        };
        let samples = trial_samples(&trial, labels.as_deref());
        let mut s = Self::new("compass", trial.name, samples, looped);
        // A data set's manifest says whether it is synthetic; say so wherever it is shown.
        let manifest = file.parent().and_then(|k| k.parent()).map(|root| root.join("manifest.json"));
        if let Some(m) = manifest.and_then(|p| std::fs::read_to_string(p).ok()) {
            if let Ok(m) = serde_json::from_str::<teleop_data::dataset::Manifest>(&m) {
                s.synthetic = m.synthetic;
                if m.synthetic {
                    notes.push(format!("SYNTHETIC data set ({}, seed {:?})", m.generator.unwrap_or_default(), m.seed));
                }
            }
        }
        s.notes = notes;
        Ok(s)
    }

    /// One synthetic trial (subject S01, intermediate skill) generated in memory from `seed`.
    pub fn synthetic(seed: u64, looped: bool) -> Result<Self, SourceError> {
        let g = teleop_data::synthetic::generate_trial("S01", 1, teleop_data::dataset::Skill::Intermediate, seed);
        let name = PathBuf::from(format!("synthetic:{seed}/{}.csv", g.name));
        let trial = teleop_data::compass::parse_kinematics(&g.kinematics_tsv, &name)?;
        let labels = teleop_data::labels::parse_labels(&g.labels_txt, &name)?
            .per_frame(trial.frames.len(), GrasperArms::default())?;
        let samples = trial_samples(&trial, Some(&labels));
        let mut s = Self::new("synthetic", g.name, samples, looped);
        s.synthetic = true;
        s.notes.push(format!("synthetic demonstration, seed {seed} ({})", teleop_data::synthetic::GENERATOR));
        Ok(s)
    }

    /// A console session of `format`: increments integrated from the identity pose.
    pub fn from_console_session(
        path: &Path,
        format: ConsoleFormat,
        scale: &ConsoleCsvScale,
        looped: bool,
    ) -> Result<Self, SourceError> {
        let (session, load_note) = format.load(path, scale)?;
        // The device's path, every increment; the pedal flag tells the patient when to follow.
        let samples = session
            .packets
            .iter()
            .zip(session.integrated_poses(false))
            .map(|(p, poses)| TimedSample {
                t_s: p.time_s,
                poses,
                pedal_engaged: p.pedal_engaged,
                motion_primitive: [None; ARM_COUNT],
            })
            .collect();
        let name = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        let kind = format.prefix().trim_end_matches(':');
        let mut s = Self::new(kind, name, samples, looped);
        s.notes.extend(load_note);
        s.notes.push(format!(
            "units: {} m per position count (axis signs {:?}), {} rad per rotation unit (axes from {:?}), {} rad per grasper count",
            scale.position_m_per_unit,
            scale.position_axis_sign,
            scale.rotation_rad_per_unit,
            scale.rotation_axis_from,
            scale.gripper_rad_per_unit
        ));
        Ok(s)
    }

    /// The commands of a recording, integrated from the identity pose at their log times.
    pub fn from_mcap(path: &Path, looped: bool) -> Result<Self, SourceError> {
        let rec = read_recording(path)?;
        let mut notes = Vec::new();
        let topic = if rec.on_topic(records::COMMAND_SENT.name).next().is_some() {
            records::COMMAND_SENT
        } else {
            records::COMMAND_RECEIVED
        };
        let want = topic.schema.name;
        if let Some(m) = rec.on_topic(topic.name).find(|m| m.schema != want) {
            return Err(SourceError::UnknownSchema {
                path: path.display().to_string(),
                topic: topic.name.into(),
                sequence: m.sequence,
                schema: m.schema.clone(),
            });
        }
        let mut cmds: Vec<(u64, u64, u8, teleop_protocol::pose::BimanualDelta)> = Vec::new();
        let mut invalid = 0u64;
        for r in rec.records(&topic) {
            match r.ok().and_then(|(t, c)| Some((t, c.seq, c.flags, c.delta_renormalised()?))) {
                Some(c) => cmds.push(c),
                None => invalid += 1,
            }
        }
        if cmds.is_empty() {
            return Err(SourceError::NoCommands { path: path.display().to_string() });
        }
        if invalid > 0 {
            notes.push(format!("{invalid} records on {} were not valid commands and were skipped", topic.name));
        }
        if let Some(cut) = &rec.truncated {
            notes.push(format!("recording cut short ({cut}); read what was flushed"));
        }
        notes.push(format!("topic: {}", topic.name));
        cmds.sort_by_key(|c| c.1);
        cmds.dedup_by_key(|c| c.1);
        let t0 = cmds.iter().map(|c| c.0).min().unwrap_or(0);
        let mut pose = [ArmPose::identity(); ARM_COUNT];
        let samples = cmds
            .iter()
            .map(|(t, _, f, d)| {
                let drives = flags::drives_robot(*f);
                for a in 0..ARM_COUNT {
                    pose[a] = pose[a].apply(&d.arms[a]);
                }
                TimedSample {
                    t_s: t.saturating_sub(t0) as f64 / 1e9,
                    poses: pose,
                    pedal_engaged: drives,
                    motion_primitive: [None; ARM_COUNT],
                }
            })
            .collect();
        let name = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        let mut s = Self::new("mcap", name, samples, looped);
        s.notes = notes;
        Ok(s)
    }

    pub fn samples(&self) -> &[TimedSample] {
        &self.samples
    }

    fn span_s(&self) -> f64 {
        self.samples.last().map_or(0.0, |s| s.t_s) - self.samples.first().map_or(0.0, |s| s.t_s)
    }
}

impl CommandSource for RecordedSource {
    fn sample(&mut self, t_s: f64) -> Option<SourceSample> {
        let first = self.samples.first()?;
        let span = self.span_s();
        let t = first.t_s + if self.looped && span > 0.0 { t_s.rem_euclid(span) } else { t_s };
        let last = self.samples.last()?;
        if t > last.t_s + 1e-9 {
            return None;
        }
        // The last sample at or before t.
        let i = self.samples.partition_point(|s| s.t_s <= t).saturating_sub(1);
        let j = (i + 1).min(self.samples.len() - 1);
        let (a, b) = (&self.samples[i], &self.samples[j]);
        let s = if b.t_s > a.t_s { ((t - a.t_s) / (b.t_s - a.t_s)).clamp(0.0, 1.0) } else { 0.0 };
        let samples = &self.samples;
        let poses = interpolate_frames(self.interpolation, samples.len(), |k| (samples[k].t_s, samples[k].poses), i, s);
        Some(SourceSample { poses, pedal_engaged: a.pedal_engaged, motion_primitive: a.motion_primitive })
    }

    fn duration_s(&self) -> Option<f64> {
        if self.looped {
            None
        } else {
            Some(self.span_s())
        }
    }

    fn recorded_samples(&self) -> Option<&[TimedSample]> {
        Some(&self.samples)
    }

    fn describe(&self) -> String {
        format!("{} {} ({} samples, {:.1} s)", self.kind, self.name, self.samples.len(), self.span_s())
    }

    fn info(&self) -> SourceInfo {
        let mut counts = vec![BTreeMap::new(); ARM_COUNT];
        for a in 0..ARM_COUNT {
            let mut prev = None;
            for s in &self.samples {
                let mp = s.motion_primitive[a];
                if mp != prev {
                    if let Some(mp) = mp.filter(|m| *m != MotionPrimitive::Idle) {
                        *counts[a].entry(mp.label().to_string()).or_insert(0) += 1;
                    }
                    prev = mp;
                }
            }
        }
        let span = self.span_s();
        SourceInfo {
            kind: self.kind.into(),
            name: self.name.clone(),
            samples: Some(self.samples.len()),
            duration_s: Some(span),
            rate_hz: (span > 0.0).then(|| (self.samples.len() - 1) as f64 / span),
            arms: ARM_COUNT,
            motion_primitive_counts: counts,
            synthetic: self.synthetic,
            notes: self.notes.clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recorded_times_keep_their_bunching_and_the_deltas_add_up() {
        // Pairs 0.05 ms apart every 4 ms, the arm moving 0.1 mm per sample (synthetic).
        let samples: Vec<TimedSample> = (0..9)
            .map(|k| {
                let mut pose = ArmPose::identity();
                pose.position_m.y = k as f64 * 1e-4;
                TimedSample {
                    t_s: 10.0 + (k / 2) as f64 * 4e-3 + (k % 2) as f64 * 5e-5,
                    poses: [pose; ARM_COUNT],
                    pedal_engaged: k != 3,
                    motion_primitive: [None; ARM_COUNT],
                }
            })
            .collect();
        let packets = packets_at_recorded_times(&samples, 10.0, 1.0);
        let times: Vec<f64> = packets.iter().map(|p| (p.t_s * 1e6).round() / 1e3).collect();
        assert_eq!(times, [0.05, 4.0, 4.05, 8.0, 8.05, 12.0, 12.05, 16.0]);
        let moved: f64 = packets.iter().map(|p| p.delta.arms[1].delta_position_m.y).sum();
        assert!((moved - 8e-4).abs() < 1e-15, "{moved}");
        assert!(!packets[2].pedal_engaged && packets[1].pedal_engaged);
        // From a later start, twice as fast.
        let later = packets_at_recorded_times(&samples, 10.0119, 2.0);
        assert_eq!(later.len(), 3);
        assert!((later[0].t_s - 5e-5).abs() < 1e-9, "{}", later[0].t_s);
    }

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
        let mut src = RecordedSource::from_trial(trial, Path::new("/nonexistent/t.csv"), false).unwrap();
        let mid = src.sample(0.5 / 30.0).unwrap();
        assert!((mid.poses[0].position_m.x - 0.015).abs() < 1e-12);
        assert!((mid.poses[0].orientation.angle_to(&q0) - 0.15).abs() < 1e-9, "slerp the short way");
        assert!(src.sample(2.0 / 30.0).is_none());
    }

    #[test]
    fn unknown_source_is_a_clear_error() {
        let o = SourceOptions::default();
        let e = open_source("bogus", &o).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains("scripted") && e.contains("compass:PATH") && e.contains("mcap:FILE"), "{e}");
        let e = open_source("compass:/no/such/dir", &o).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains("/no/such/dir"), "{e}");
        let e = open_source("synthetic:x", &o).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains("seed"), "{e}");
        let s = open_source("synthetic:3", &o).unwrap();
        assert!(s.info().synthetic);
        assert!(s.duration_s().unwrap() > 30.0, "three transfers take tens of seconds");
    }
}
