//! A data set of peg-transfer trials in the COMPASS layout:
//!
//! ```text
//! ROOT/kinematics/Peg_Transfer_S01_T01.csv        (tab-separated, 30 Hz)
//! ROOT/motion_primitives/Peg_Transfer_S01_T01.txt (optional labels)
//! ROOT/manifest.json                              (optional: synthetic?, skills, seed)
//! ```
//!
//! Subjects and trial numbers come from the `_Sxx_Tyy` part of the names. The data set gives
//! leave-one-super-trial-out folds (fold k holds out the k-th trial of every subject), per-MP
//! segments of each arm, resampling of a segment to a given length (slerp for orientation),
//! the per-axis command maxima of a command stream (the adaptive timer's normalisation), the
//! poses a console streams at its rate, and the
//! paper's K11 features (p, q, g, v per arm).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::compass::{load_kinematics, DataError, KinematicsTrial, COMPASS_RATE_HZ};
use crate::console_csv::{load_console_csv, ConsoleCsvScale, ConsoleSession};
use crate::interpolation::{interpolate_frames, Interpolation};
use crate::labels::{load_labels, load_outcomes, FrameLabels, GrasperArms, Outcome};
use crate::netfi_log::load_netfi_log;
use crate::sampler::CommandSampler;
use teleop_protocol::pose::{ArmPose, BimanualDelta, COMMAND_AXES};
use teleop_protocol::task::MotionPrimitive;
use teleop_protocol::wire::ARM_COUNT;

/// Skill level of a subject (DESK: 2 novices, 4 intermediates, 2 experts).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Skill {
    Novice,
    Intermediate,
    Expert,
}

/// `manifest.json`, written by the synthetic generator (and optional for real data).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Manifest {
    pub synthetic: bool,
    pub generator: Option<String>,
    pub seed: Option<u64>,
    /// Subject (e.g. "S01") → skill.
    pub skills: BTreeMap<String, Skill>,
    /// The frame the poses are in: `"task"` (`teleop_protocol::frame::TASK_FRAME`) for the
    /// pegboard frame the patient's `[task_frame]` registers; absent when unknown (the
    /// harness then starts each trial at the arm's home pose, by offset).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub frame: Option<String>,
}

impl Manifest {
    /// Whether the poses are in the task frame.
    pub fn in_task_frame(&self) -> bool {
        self.frame.as_deref() == Some(teleop_protocol::frame::TASK_FRAME)
    }
}

impl Dataset {
    /// Whether this data set is the one a model's record names: a generator's manifest equal
    /// in generator, seed, skills and `synthetic` (`frame` is not compared; older records
    /// lack it) and the same number of trials. A data set without a generator never matches.
    pub fn generated_as(&self, manifest: &Manifest, trials: usize) -> bool {
        let (a, b) = (manifest, &self.manifest);
        b.generator.is_some()
            && a.synthetic == b.synthetic
            && a.generator == b.generator
            && a.seed == b.seed
            && a.skills == b.skills
            && trials == self.trials.len()
    }
}

/// One trial.
#[derive(Clone, Debug)]
pub struct Trial {
    pub subject: String,
    pub trial: u32,
    pub kinematics: KinematicsTrial,
    /// Per-frame labels, when the label file exists.
    pub labels: Option<Vec<FrameLabels>>,
    /// Each labelled MP's success, when `outcomes/<trial>.csv` exists (the synthetic set).
    pub outcomes: Option<Vec<Outcome>>,
    pub skill: Option<Skill>,
    /// The console's own send time of each frame, seconds from the first, for a recorded
    /// console session: it is then streamed frame by frame at these times (its own rate and
    /// timing) instead of being resampled at a command rate. `None` for kinematics at a fixed
    /// frame rate.
    pub send_times_s: Option<Vec<f64>>,
}

impl Trial {
    /// Cuts the trial to its first `seconds` (at least two frames): kinematics, labels and send
    /// times alike.
    pub fn truncate_to_seconds(&mut self, seconds: f64) {
        let n = ((seconds * self.kinematics.rate_hz).ceil().max(0.0) as usize).max(2);
        self.kinematics.frames.truncate(n);
        if let Some(l) = self.labels.as_mut() {
            l.truncate(n);
        }
        if let Some(times) = self.send_times_s.as_mut() {
            times.truncate(n);
        }
    }
}

/// A contiguous run of one MP on one arm.
#[derive(Clone, Debug)]
pub struct Segment {
    pub trial: usize,
    pub arm: usize,
    pub mp: MotionPrimitive,
    /// Inclusive frame range.
    pub start: usize,
    pub stop: usize,
}

/// One leave-one-super-trial-out fold: indices into [`Dataset::trials`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Fold {
    pub held_out_trial: u32,
    pub train: TrainingTrials,
    pub test: Vec<usize>,
}

/// The trials a fold may learn from: indices into [`Dataset::trials`]. Only
/// [`Dataset::loso_folds`] (a fold's training side) and [`Dataset::every_trial_for_training`]
/// (a model shipped for data it was not tested on) make one, so a function that tunes or fits
/// on a `&TrainingTrials` cannot be handed a fold's test trials by mistake. It reads as a
/// slice of indices.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct TrainingTrials(Vec<usize>);

impl TrainingTrials {
    /// The indices, in data-set order.
    pub fn indices(&self) -> &[usize] {
        &self.0
    }

    /// The indices, owned.
    pub fn into_indices(self) -> Vec<usize> {
        self.0
    }
}

impl std::ops::Deref for TrainingTrials {
    type Target = [usize];

    fn deref(&self) -> &[usize] {
        &self.0
    }
}

#[derive(Clone, Debug)]
pub struct Dataset {
    pub root: PathBuf,
    pub trials: Vec<Trial>,
    pub manifest: Manifest,
    /// What the loader counted or skipped, one line per file that had any (for the log and
    /// the summary).
    pub load_notes: Vec<String>,
}

/// The file format of recorded console sessions, and its `--data` / `--source` prefix.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum ConsoleFormat {
    /// `console-csv:`: the dVTrainer CSV form ([`crate::console_csv`]), `*.csv` in a directory.
    Csv,
    /// `netfi-log:`: the study's network-emulator packet log ([`crate::netfi_log`]), `*.bin`
    /// or `*.lz4` in a directory.
    NetfiLog,
}

impl ConsoleFormat {
    pub const ALL: [ConsoleFormat; 2] = [ConsoleFormat::Csv, ConsoleFormat::NetfiLog];

    /// The prefix that names the format in `--data` and `--source`.
    pub fn prefix(self) -> &'static str {
        match self {
            ConsoleFormat::Csv => "console-csv:",
            ConsoleFormat::NetfiLog => "netfi-log:",
        }
    }

    /// `(format, path)` of a spec such as `netfi-log:FILE`, if it names one.
    pub fn split_spec(spec: &str) -> Option<(ConsoleFormat, &str)> {
        Self::ALL.into_iter().find_map(|f| spec.strip_prefix(f.prefix()).map(|path| (f, path)))
    }

    /// Whether a file in a directory of sessions is of this format (by its extension).
    fn holds(self, path: &Path) -> bool {
        let ext = path.extension().and_then(|x| x.to_str()).unwrap_or_default();
        match self {
            ConsoleFormat::Csv => ext == "csv",
            ConsoleFormat::NetfiLog => ext == "bin" || ext == "lz4",
        }
    }

    /// Loads one session, with a note of what the loader counted (none for the CSV form).
    pub fn load(self, path: &Path, scale: &ConsoleCsvScale) -> Result<(ConsoleSession, Option<String>), DataError> {
        match self {
            ConsoleFormat::Csv => Ok((load_console_csv(path, scale)?, None)),
            ConsoleFormat::NetfiLog => {
                let log = load_netfi_log(path, scale)?;
                let c = log.counts;
                let anything =
                    c.marked_dropped + c.checksum_mismatches + c.skipped_other + c.seq_missing + c.seq_not_rising;
                let note = (anything > 0).then(|| {
                    format!(
                        "{}: {} records; kept {} packets marked dropped and {} with a checksum that does not add up; skipped {} records of another kind; {} sequence numbers missing, {} not rising",
                        path.display(),
                        c.records,
                        c.marked_dropped,
                        c.checksum_mismatches,
                        c.skipped_other,
                        c.seq_missing,
                        c.seq_not_rising
                    )
                });
                Ok((log.session, note))
            }
        }
    }
}

/// One console session as an unlabelled trial (see [`Dataset::load_console_sessions`]).
fn console_trial(session: &ConsoleSession, trial: u32) -> Trial {
    let frames = session.integrated_poses(true);
    let times: Vec<f64> = session.packets.iter().map(|p| p.time_s).collect();
    let span_s = times.last().copied().unwrap_or(0.0);
    let rate_hz = if span_s > 0.0 { (times.len() - 1) as f64 / span_s } else { COMPASS_RATE_HZ };
    let name = session.path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    Trial {
        subject: "console".into(),
        trial,
        kinematics: KinematicsTrial { name, rate_hz, frames },
        labels: None,
        outcomes: None,
        skill: None,
        send_times_s: Some(times),
    }
}

/// `(subject, trial)` from a name such as `Peg_Transfer_S01_T02`.
pub fn parse_trial_name(name: &str) -> Option<(String, u32)> {
    let parts: Vec<&str> = name.split('_').collect();
    let t =
        parts.iter().rposition(|p| p.len() > 1 && p.starts_with('T') && p[1..].chars().all(|c| c.is_ascii_digit()))?;
    let s = t.checked_sub(1)?;
    let subj = parts[s];
    if !(subj.len() > 1 && subj.starts_with('S') && subj[1..].chars().all(|c| c.is_ascii_digit())) {
        return None;
    }
    Some((subj.to_string(), parts[t][1..].parse().ok()?))
}

impl Dataset {
    /// Loads every trial under `root` (see the module docs for the layout).
    pub fn load(root: &Path) -> Result<Dataset, DataError> {
        let kin_dir = root.join("kinematics");
        let rd = std::fs::read_dir(&kin_dir).map_err(|source| DataError::Io { path: kin_dir.clone(), source })?;
        let mut files: Vec<PathBuf> =
            rd.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.extension().is_some_and(|x| x == "csv")).collect();
        files.sort();
        if files.is_empty() {
            return Err(DataError::NoTrial { path: kin_dir });
        }
        let manifest = read_manifest(&root.join("manifest.json"))?.unwrap_or_default();
        let mut trials = Vec::with_capacity(files.len());
        for f in files {
            let stem = f.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
            let (subject, trial) = parse_trial_name(&stem).ok_or_else(|| DataError::Parse {
                path: f.clone(),
                line: 0,
                message: "file name must contain _Sxx_Tyy (subject and trial)".into(),
            })?;
            let kinematics = load_kinematics(&f)?;
            let label_path = root.join("motion_primitives").join(format!("{stem}.txt"));
            let labels = if label_path.is_file() {
                Some(load_labels(&label_path)?.per_frame(kinematics.frames.len(), GrasperArms::default())?)
            } else {
                None
            };
            let outcome_path = root.join("outcomes").join(format!("{stem}.csv"));
            let outcomes = if outcome_path.is_file() { Some(load_outcomes(&outcome_path)?) } else { None };
            let skill = manifest.skills.get(&subject).copied();
            trials.push(Trial { subject, trial, kinematics, labels, outcomes, skill, send_times_s: None });
        }
        Ok(Dataset { root: root.into(), trials, manifest, load_notes: Vec::new() })
    }

    /// Recorded console sessions as a data set without labels: `path` is one session file of
    /// `format` or a directory of them. Each session is one trial of subject `console`,
    /// numbered in file-name order (so each is its own LOSO fold). A session may have a
    /// manifest beside it ([`console_manifest_path`]; the synthetic generator writes one), and
    /// the set is synthetic if any of its sessions is. The intended path is what the robot
    /// should do: the increments integrated from the identity pose while the pedal is
    /// engaged (with the clutch released the robot must not follow), the graspers absolute;
    /// the send times are the recorded ones.
    pub fn load_console_sessions(
        path: &Path,
        format: ConsoleFormat,
        scale: &ConsoleCsvScale,
    ) -> Result<Dataset, DataError> {
        let files: Vec<PathBuf> = if path.is_dir() {
            let rd = std::fs::read_dir(path).map_err(|source| DataError::Io { path: path.into(), source })?;
            let mut f: Vec<PathBuf> = rd.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| format.holds(p)).collect();
            f.sort();
            f
        } else {
            vec![path.to_path_buf()]
        };
        if files.is_empty() {
            return Err(DataError::NoTrial { path: path.into() });
        }
        let mut trials = Vec::with_capacity(files.len());
        let mut manifest = Manifest::default();
        let mut load_notes = Vec::new();
        for (i, f) in files.iter().enumerate() {
            let (session, note) = format.load(f, scale)?;
            trials.push(console_trial(&session, i as u32 + 1));
            load_notes.extend(note);
            if let Some(m) = read_manifest(&console_manifest_path(f))? {
                // One synthetic session makes the set synthetic: its results must say so.
                manifest.synthetic |= m.synthetic;
                manifest.generator = manifest.generator.or(m.generator);
                manifest.seed = manifest.seed.or(m.seed);
            }
        }
        Ok(Dataset { root: path.into(), trials, manifest, load_notes })
    }

    /// A JIGSAWS set ([`crate::jigsaws`]) as a data set of unlabelled trials: subjects are
    /// COMPASS's `Sxx` (one per surgeon; tasks apart, `Suturing_S02`), trial numbers the
    /// super-trials, so [`Dataset::loso_folds`] leaves one super-trial out as JIGSAWS's
    /// LOSO does. The MP labels of its own vocabulary are not carried yet (the recognizer and
    /// the per-MP tables take the peg transfer's); the load notes say so.
    pub fn from_jigsaws(set: crate::jigsaws::JigsawsSet) -> Dataset {
        let mut manifest = Manifest::default();
        let trials = set
            .trials
            .into_iter()
            .map(|t| {
                let subject = format!("{}_{}", t.task, t.subject);
                if let Some(skill) = t.skill {
                    manifest.skills.insert(subject.clone(), skill);
                }
                Trial {
                    subject,
                    trial: t.trial,
                    kinematics: t.kinematics,
                    labels: None,
                    outcomes: None,
                    skill: t.skill,
                    send_times_s: None,
                }
            })
            .collect();
        let c = set.counts;
        let load_notes = vec![
            format!(
                "{}: skipped {} label files without kinematics and {} kinematics files without labels; {} same-hand MP pairs kept their first, {} object MPs no hand held were dropped",
                set.root.display(),
                c.skipped_no_kinematics,
                c.skipped_no_labels,
                c.same_hand_conflicts,
                c.unheld_object_mps
            ),
            format!(
                "the data set's {} MP labels are not used yet: pooled deviation only (issue 33: the MP vocabulary from the data)",
                set.vocabulary.len()
            ),
        ];
        Dataset { root: set.root, trials, manifest, load_notes }
    }

    pub fn subjects(&self) -> Vec<String> {
        self.trials.iter().map(|t| t.subject.clone()).collect::<BTreeSet<_>>().into_iter().collect()
    }

    /// Leave-one-super-trial-out: one fold per trial number, holding out that trial of
    /// every subject that has it.
    pub fn loso_folds(&self) -> Vec<Fold> {
        let numbers: BTreeSet<u32> = self.trials.iter().map(|t| t.trial).collect();
        numbers
            .into_iter()
            .map(|k| {
                let (test, train): (Vec<usize>, Vec<usize>) =
                    (0..self.trials.len()).partition(|&i| self.trials[i].trial == k);
                Fold { held_out_trial: k, train: TrainingTrials(train), test }
            })
            .collect()
    }

    /// Every trial, as the training side of a model or constant that no trial of this data set
    /// will test (`train … --fold all`).
    pub fn every_trial_for_training(&self) -> TrainingTrials {
        TrainingTrials((0..self.trials.len()).collect())
    }

    /// Every contiguous run of `mp` on any arm, over the trials that have labels.
    pub fn segments(&self, mp: MotionPrimitive) -> Vec<Segment> {
        let mut out = Vec::new();
        for (ti, t) in self.trials.iter().enumerate() {
            let Some(labels) = &t.labels else { continue };
            for arm in 0..ARM_COUNT {
                for (start, stop) in label_runs(labels, arm, mp) {
                    out.push(Segment { trial: ti, arm, mp, start, stop });
                }
            }
        }
        out
    }

    /// Cuts every trial to its first `seconds` (at least two frames): kinematics, labels and
    /// send times alike. For quick runs (`--max-seconds`) and tests.
    pub fn truncate_to_seconds(&mut self, seconds: f64) {
        for t in &mut self.trials {
            t.truncate_to_seconds(seconds);
        }
    }

    /// The poses of a segment.
    pub fn segment_poses(&self, s: &Segment) -> Vec<ArmPose> {
        self.trials[s.trial].kinematics.frames[s.start..=s.stop].iter().map(|f| f[s.arm]).collect()
    }
}

/// Per arm, per axis ([`ArmDelta::axes`]), the largest |command| of a command stream: the
/// normalisation `|ũ^i|_max` of the adaptive timer's `d_{k−1}` (paper eq. 1).
pub fn command_axis_maxima<'a>(
    commands: impl IntoIterator<Item = &'a BimanualDelta>,
) -> [[f64; COMMAND_AXES]; ARM_COUNT] {
    let mut m = [[0.0f64; COMMAND_AXES]; ARM_COUNT];
    for c in commands {
        for a in 0..ARM_COUNT {
            for (k, v) in c.arms[a].axes().iter().enumerate() {
                m[a][k] = m[a][k].max(v.abs());
            }
        }
    }
    m
}

/// The contiguous runs `(start, stop)` (inclusive frames) of `mp` on `arm` in per-frame labels.
pub fn label_runs(labels: &[FrameLabels], arm: usize, mp: MotionPrimitive) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut start = None;
    for (f, l) in labels.iter().enumerate() {
        match (l.arm[arm] == mp, start) {
            (true, None) => start = Some(f),
            (false, Some(s)) => {
                out.push((s, f - 1));
                start = None;
            }
            _ => {}
        }
    }
    if let Some(s) = start {
        out.push((s, labels.len() - 1));
    }
    out
}

/// Both arms' poses at `t_s` seconds into a trial, interpolated between frames
/// ([`interpolate_frames`]); held at the ends.
pub fn pose_at(trial: &KinematicsTrial, t_s: f64, interpolation: Interpolation) -> [ArmPose; ARM_COUNT] {
    let f = &trial.frames;
    if f.is_empty() {
        return [ArmPose::identity(); ARM_COUNT];
    }
    let x = (t_s * trial.rate_hz).clamp(0.0, (f.len() - 1) as f64);
    let i = (x.floor() as usize).min(f.len() - 1);
    let rate = trial.rate_hz;
    interpolate_frames(interpolation, f.len(), |k| (k as f64 / rate, f[k]), i, x - i as f64)
}

/// The poses and commands, by sequence number, of `trial` streamed at `command_rate_hz`
/// ([`CommandSampler`]; index 0 is the start and its command zero; packet `k` is sent at
/// `k / command_rate_hz` up to the trial's end and carries the delta from pose `k − 1` to
/// pose `k`), interpolated between frames by `interpolation`. Empty for an empty trial or a
/// rate that is not positive.
pub fn command_stream(
    trial: &KinematicsTrial,
    command_rate_hz: f64,
    interpolation: Interpolation,
) -> (Vec<[ArmPose; ARM_COUNT]>, Vec<BimanualDelta>) {
    let positive = |v: f64| v > 0.0 && v.is_finite();
    if trial.frames.is_empty() || !positive(command_rate_hz) || !positive(trial.rate_hz) {
        return (Vec::new(), Vec::new());
    }
    let span_s = (trial.frames.len() - 1) as f64 / trial.rate_hz;
    let start = pose_at(trial, 0.0, interpolation);
    let mut sampler = CommandSampler::new(command_rate_hz, start);
    let (mut poses, mut commands) = (vec![start], vec![BimanualDelta::zero()]);
    while let Some(c) = sampler.next_command(|t| (t <= span_s).then(|| pose_at(trial, t, interpolation))) {
        poses.push(c.poses);
        commands.push(c.delta);
    }
    (poses, commands)
}

/// The paper's K11 features of one arm in one frame: position p (3, m), unit quaternion q
/// (4, x y z w, sign-continuous along the trial), gripper g (1, rad), velocity v (3, m/s).
pub type K11 = [f64; 11];

/// K11 features per frame and arm; v by central differences (one-sided at the ends) at the
/// trial's frame rate.
pub fn k11_features(trial: &KinematicsTrial) -> Vec<[K11; ARM_COUNT]> {
    let f = &trial.frames;
    let n = f.len();
    (0..n)
        .map(|k| {
            let (a, b) = (k.saturating_sub(1), (k + 1).min(n.saturating_sub(1)));
            let dt = (b - a) as f64 / trial.rate_hz;
            std::array::from_fn(|arm| {
                let p = f[k][arm].position_m;
                let q = f[k][arm].orientation.quaternion();
                let v = if dt > 0.0 { (f[b][arm].position_m - f[a][arm].position_m) / dt } else { Vector3::zeros() };
                [p.x, p.y, p.z, q.i, q.j, q.k, q.w, f[k][arm].gripper_rad, v.x, v.y, v.z]
            })
        })
        .collect()
}

/// Resamples a pose sequence to `n` poses evenly spaced in time: linear for position and
/// gripper, slerp (the short way round) for orientation.
pub fn resample(poses: &[ArmPose], n: usize) -> Vec<ArmPose> {
    if poses.is_empty() || n == 0 {
        return Vec::new();
    }
    if poses.len() == 1 || n == 1 {
        return vec![poses[0]; n];
    }
    (0..n)
        .map(|k| {
            let x = k as f64 * (poses.len() - 1) as f64 / (n - 1) as f64;
            let i = (x.floor() as usize).min(poses.len() - 2);
            let s = x - i as f64;
            poses[i].interpolate(&poses[i + 1], s)
        })
        .collect()
}

/// The manifest beside a console-CSV session: `NAME.csv` → `NAME.manifest.json`.
pub fn console_manifest_path(csv: &Path) -> PathBuf {
    csv.with_extension("manifest.json")
}

/// A manifest file, if there is one; a malformed one is an error that names it.
fn read_manifest(path: &Path) -> Result<Option<Manifest>, DataError> {
    let Ok(text) = std::fs::read_to_string(path) else { return Ok(None) };
    serde_json::from_str(&text).map(Some).map_err(|e| DataError::Parse {
        path: path.into(),
        line: e.line(),
        message: e.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;

    #[test]
    fn a_jigsaws_set_leaves_one_super_trial_out_per_fold() {
        use crate::jigsaws::{JigsawsCounts, JigsawsSet, JigsawsTrial};
        let trial = |task: &str, surgeon: char, n: u32| JigsawsTrial {
            task: task.into(),
            name: format!("{task}_{surgeon}{n:03}"),
            surgeon,
            subject: format!("S{:02}", surgeon as u8 - b'A' + 1),
            trial: n,
            skill: Some(Skill::Expert),
            global_rating: None,
            kinematics: KinematicsTrial {
                name: String::new(),
                rate_hz: 30.0,
                frames: vec![[ArmPose::identity(); 2]; 4],
            },
            mp: vec![[None; 2]; 4],
            gestures: vec![None; 4],
        };
        let set = JigsawsSet {
            root: "real".into(),
            trials: vec![
                trial("Suturing", 'B', 1),
                trial("Suturing", 'B', 2),
                trial("Knot_Tying", 'B', 1),
                trial("Suturing", 'C', 2),
            ],
            vocabulary: vec!["Grasp(Grasper, Needle)".into()],
            counts: JigsawsCounts { skipped_no_labels: 3, ..JigsawsCounts::default() },
        };
        let ds = Dataset::from_jigsaws(set);
        assert_eq!(ds.subjects(), ["Knot_Tying_S02", "Suturing_S02", "Suturing_S03"]);
        let folds = ds.loso_folds();
        assert_eq!(
            folds.iter().map(|f| (f.held_out_trial, f.test.clone())).collect::<Vec<_>>(),
            [(1, vec![0, 2]), (2, vec![1, 3])]
        );
        assert!(!ds.manifest.synthetic && ds.manifest.skills["Suturing_S03"] == Skill::Expert);
        assert!(
            ds.load_notes[0].contains("3 kinematics files without labels") && ds.load_notes[1].contains("1 MP labels")
        );
    }

    #[test]
    fn trial_names() {
        assert_eq!(parse_trial_name("Peg_Transfer_S01_T02"), Some(("S01".into(), 2)));
        assert_eq!(parse_trial_name("Synthetic_S00_T01"), Some(("S00".into(), 1)));
        assert_eq!(parse_trial_name("Peg_Transfer"), None);
        assert_eq!(parse_trial_name("S01_Tx"), None);
    }

    #[test]
    fn resampling_uses_slerp_not_componentwise_interpolation() {
        let q0 = UnitQuaternion::identity();
        let q1 = UnitQuaternion::from_euler_angles(0.0, 0.0, 2.0);
        let neg = UnitQuaternion::new_unchecked(-q1.into_inner());
        let p = |x: f64, q| ArmPose { position_m: Vector3::new(x, 0.0, 0.0), orientation: q, gripper_rad: x };
        let out = resample(&[p(0.0, q0), p(1.0, neg)], 5);
        assert_eq!(out.len(), 5);
        for (k, o) in out.iter().enumerate() {
            let f = k as f64 / 4.0;
            assert!((o.position_m.x - f).abs() < 1e-12);
            // Constant angular speed along the geodesic: angle = 2·f rad.
            assert!((o.orientation.angle_to(&q0) - 2.0 * f).abs() < 1e-9, "k={k}");
        }
        assert_eq!(resample(&[p(0.3, q0)], 3).len(), 3);
        assert!(resample(&[], 3).is_empty());
    }
}
