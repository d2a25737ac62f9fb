//! Loader for JIGSAWS da Vinci kinematics with COMPASS motion-primitive labels: real surgeons
//! doing Suturing, Needle Passing and Knot Tying (`jigsaws:ROOT[:TASK]`).
//!
//! ```text
//! ROOT/jigsaws/TASK/kinematics/AllGestures/TASK_XNNN.txt  76 columns, 30 Hz, no header
//! ROOT/jigsaws/TASK/transcriptions/TASK_XNNN.txt          gestures: `start end Gn`, 1-based
//! ROOT/jigsaws/TASK/meta_file_TASK.txt                    skill (E/I/N), global rating score
//! ROOT/compass/TASK/TASK_Sxx_Tyy.txt                      MPs: `start stop Verb(A, B) [..]`, 0-based
//! ```
//!
//! - **Arms.** The kinematics blocks are crossed: columns 39–57 ("slave left") move with the
//!   right master and 58–76 ("slave right") with the left (`../shared/data/real/README.md`:
//!   master-left increments correlate 0.9997 with 58–76). COMPASS names a block by its master,
//!   `R` for 39–57 and `L` for 58–76, and so do we: arm 0 (PSM1) is `R`, arm 1 (PSM2) is `L`,
//!   as [`GrasperArms::default`] maps the peg transfer's graspers.
//! - **Poses.** Per arm: the tool tip's position (m), its rotation matrix (row-major) as a unit
//!   quaternion, the gripper angle (rad). A matrix further than [`ORTHONORMAL_TOLERANCE`] from
//!   a rotation is an error naming the file and line, as is a row without 76 numbers.
//! - **Names.** COMPASS `Sxx` is the JIGSAWS surgeon letter (`S02` = `B`), `Tyy` trial `00y`.
//! - **Motion primitives** keep the data set's own vocabulary ([`CompassMp`]). A line's MPs
//!   happen at once; an MP whose agent is a hand (`Grasp(R, Needle)`) is that hand's, one
//!   whose agent is an object (`Touch(Needle, Fabric/Tissue)`) belongs to the hand holding the
//!   object (its latest `Grasp(X, Needle)` not yet released; before any, the line's other
//!   hand). Frames no label covers are Idle (`None`). Two MPs of one line on the same hand keep
//!   the first, and an object MP no hand holds is dropped; both are counted
//!   ([`JigsawsCounts`]). A label past the end of its trial is an error naming file and line.
//! - **Gestures** (JIGSAWS `G1`–`G15`) are a second label track, per frame.
//! - A trial with no kinematics (a missing or empty file) or no COMPASS labels is skipped and
//!   counted, never an error.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use serde::Serialize;

use crate::compass::{DataError, KinematicsTrial, COMPASS_RATE_HZ};
use crate::dataset::Skill;
use teleop_protocol::pose::ArmPose;
use teleop_protocol::task::{Grasper, GrasperArms};
use teleop_protocol::wire::ARM_COUNT;

/// Columns of a JIGSAWS kinematics row.
pub const JIGSAWS_COLUMNS: usize = 76;
/// First (0-based) column of each arm's 19: arm 0 (PSM1, COMPASS `R`) at 38, arm 1 (PSM2,
/// COMPASS `L`) at 57 (module docs: the blocks are crossed).
pub const ARM_FIRST_COLUMN: [usize; ARM_COUNT] = [38, 57];
/// Largest ‖RᵀR − I‖ (Frobenius) and |det R − 1| a rotation matrix may have; the pose takes
/// the nearest rotation. In the real files every matrix but one of 299 604 is within 6e-6
/// (printed to six digits); that one (`Needle_Passing_C005`, line 1113, arm 0) is 6.8e-3 off
/// and lies between its neighbours, so it is a rotation read imprecisely. A matrix with one
/// wrong element is off by 0.1 or more and is refused.
pub const ORTHONORMAL_TOLERANCE: f64 = 1e-2;
/// The JIGSAWS tasks, in `jigsaws:ROOT` order when no task is named.
pub const TASKS: [&str; 3] = ["Suturing", "Needle_Passing", "Knot_Tying"];

/// A COMPASS motion primitive as written, `Verb(Agent, Object)`.
#[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
pub struct CompassMp {
    pub verb: String,
    pub agent: String,
    pub object: String,
}

impl CompassMp {
    /// Parses `Verb(Agent, Object)`.
    pub fn parse(text: &str) -> Result<Self, String> {
        let text = text.trim();
        let bad = || format!("`{text}` is not of the form Verb(Agent, Object)");
        let (verb, rest) = text.split_once('(').ok_or_else(bad)?;
        let args = rest.strip_suffix(')').ok_or_else(bad)?;
        let (agent, object) = args.split_once(',').ok_or_else(bad)?;
        let (verb, agent, object) = (verb.trim(), agent.trim(), object.trim());
        if verb.is_empty() || agent.is_empty() || object.is_empty() || object.contains(',') {
            return Err(bad());
        }
        Ok(Self { verb: verb.into(), agent: agent.into(), object: object.into() })
    }

    /// The hand that is the agent, if a hand is.
    pub fn hand(&self) -> Option<Grasper> {
        match self.agent.as_str() {
            "L" => Some(Grasper::Left),
            "R" => Some(Grasper::Right),
            _ => None,
        }
    }

    /// The label without the hand: `Grasp(Grasper, Needle)`, `Touch(Needle, Fabric/Tissue)`;
    /// one entry of the vocabulary, the same for either hand.
    pub fn label(&self) -> String {
        let agent = if self.hand().is_some() { "Grasper" } else { &self.agent };
        format!("{}({agent}, {})", self.verb, self.object)
    }
}

/// What the loader skipped or resolved by rule, counted.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct JigsawsCounts {
    /// COMPASS label files whose trial has no kinematics here (or an empty file).
    pub skipped_no_kinematics: u64,
    /// Kinematics files without a COMPASS label file.
    pub skipped_no_labels: u64,
    /// Lines with two MPs on the same hand: the first is kept.
    pub same_hand_conflicts: u64,
    /// Object MPs no hand held (dropped: those frames stay Idle on both hands).
    pub unheld_object_mps: u64,
}

/// One trial.
#[derive(Clone, Debug)]
pub struct JigsawsTrial {
    pub task: String,
    /// The JIGSAWS name, e.g. `Suturing_B002`.
    pub name: String,
    /// The surgeon's letter (`B`) and the COMPASS subject (`S02`).
    pub surgeon: char,
    pub subject: String,
    pub trial: u32,
    pub skill: Option<Skill>,
    /// The global rating score, when the meta file gives it.
    pub global_rating: Option<f64>,
    pub kinematics: KinematicsTrial,
    /// Per frame and arm, the index of the MP's label in [`JigsawsSet::vocabulary`]; `None`
    /// is Idle.
    pub mp: Vec<[Option<usize>; ARM_COUNT]>,
    /// Per frame, the JIGSAWS gesture number (`G3` is 3), where the transcription has one.
    pub gestures: Vec<Option<u16>>,
}

/// The trials of one task or all.
#[derive(Clone, Debug)]
pub struct JigsawsSet {
    pub root: PathBuf,
    pub trials: Vec<JigsawsTrial>,
    /// Every MP label of the set ([`CompassMp::label`]), sorted.
    pub vocabulary: Vec<String>,
    pub counts: JigsawsCounts,
}

/// Parses one kinematics file's text into both arms' poses at 30 Hz.
pub fn parse_jigsaws_kinematics(text: &str, path: &Path) -> Result<KinematicsTrial, DataError> {
    let mut frames = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let err = |message: String| DataError::Parse { path: path.into(), line: i + 1, message };
        let values: Vec<f64> = line
            .split_whitespace()
            .map(|v| v.parse::<f64>().ok().filter(|x| x.is_finite()))
            .collect::<Option<_>>()
            .ok_or_else(|| err("a value is not a finite number".into()))?;
        if values.len() != JIGSAWS_COLUMNS {
            return Err(err(format!("expected {JIGSAWS_COLUMNS} columns, found {}", values.len())));
        }
        let mut frame = [ArmPose::identity(); ARM_COUNT];
        for (arm, pose) in frame.iter_mut().enumerate() {
            let c = &values[ARM_FIRST_COLUMN[arm]..ARM_FIRST_COLUMN[arm] + 19];
            let r = Matrix3::new(c[3], c[4], c[5], c[6], c[7], c[8], c[9], c[10], c[11]);
            let off = (r.transpose() * r - Matrix3::identity()).norm().max((r.determinant() - 1.0).abs());
            if off > ORTHONORMAL_TOLERANCE {
                return Err(err(format!(
                    "arm {arm}'s rotation matrix is {off:.2e} from a rotation (at most {ORTHONORMAL_TOLERANCE})"
                )));
            }
            // Within the tolerance, the quaternion of the matrix, renormalised, is the nearest
            // rotation to first order.
            let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
            let orientation = UnitQuaternion::new_normalize(q.into_inner());
            *pose = ArmPose { position_m: Vector3::new(c[0], c[1], c[2]), orientation, gripper_rad: c[18] };
        }
        frames.push(frame);
    }
    let name = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    Ok(KinematicsTrial { name, rate_hz: COMPASS_RATE_HZ, frames })
}

/// One line of a COMPASS label file: its 0-based inclusive frames and MPs.
struct LabelLine {
    start: usize,
    stop: usize,
    mps: Vec<CompassMp>,
    line: usize,
}

/// Parses a COMPASS label file (`Start Stop Motion Primitive` header).
fn parse_compass_labels(text: &str, path: &Path) -> Result<Vec<LabelLine>, DataError> {
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate().skip(1) {
        if line.trim().is_empty() {
            continue;
        }
        let err = |message: String| DataError::Parse { path: path.into(), line: i + 1, message };
        let mut words = line.splitn(3, char::is_whitespace);
        let mut frame = || words.next().and_then(|w| w.trim().parse::<usize>().ok());
        let (Some(start), Some(stop)) = (frame(), frame()) else {
            return Err(err("expected `start stop Verb(Agent, Object)`".into()));
        };
        if stop < start {
            return Err(err(format!("stop {stop} is before start {start}")));
        }
        let rest = words.next().unwrap_or_default();
        // Each MP ends at its `)`.
        let mps = rest
            .split_inclusive(')')
            .filter(|t| !t.trim().is_empty())
            .map(CompassMp::parse)
            .collect::<Result<Vec<_>, _>>()
            .map_err(err)?;
        if mps.is_empty() || mps.len() > ARM_COUNT {
            return Err(err(format!("expected one or two MPs, found {}", mps.len())));
        }
        out.push(LabelLine { start, stop, mps, line: i + 1 });
    }
    Ok(out)
}

/// Who holds which object: per object, the hands that grasped it and have not released it.
#[derive(Default)]
struct Holders(BTreeMap<String, Vec<Grasper>>);

impl Holders {
    fn holder(&self, object: &str) -> Option<Grasper> {
        self.0.get(object).and_then(|h| h.last().copied())
    }

    fn update(&mut self, mp: &CompassMp) {
        let Some(hand) = mp.hand() else { return };
        let hands = self.0.entry(mp.object.clone()).or_default();
        match mp.verb.as_str() {
            "Grasp" => {
                hands.retain(|h| *h != hand);
                hands.push(hand);
            }
            "Release" => hands.retain(|h| *h != hand),
            _ => {}
        }
    }
}

/// One frame's label per arm, as strings (before the vocabulary indexes them).
type ArmLabels = [Option<String>; ARM_COUNT];

/// The labels of each frame and arm (module docs), as label strings.
fn per_frame_labels(
    lines: &[LabelLine],
    n_frames: usize,
    path: &Path,
    counts: &mut JigsawsCounts,
) -> Result<Vec<ArmLabels>, DataError> {
    let arms = GrasperArms::default();
    let mut out = vec![[None, None]; n_frames];
    let mut holders = Holders::default();
    for l in lines {
        if l.stop >= n_frames {
            let message = format!("frames {}–{} run past the kinematics ({n_frames} frames)", l.start, l.stop);
            return Err(DataError::Parse { path: path.into(), line: l.line, message });
        }
        let line_hand = l.mps.iter().find_map(CompassMp::hand);
        let mut taken = [false; ARM_COUNT];
        for mp in &l.mps {
            let hand = mp.hand().or_else(|| holders.holder(&mp.agent)).or(line_hand.filter(|_| l.mps.len() > 1));
            let Some(hand) = hand else {
                counts.unheld_object_mps += 1;
                continue;
            };
            let arm = arms.arm(hand);
            if std::mem::replace(&mut taken[arm], true) {
                counts.same_hand_conflicts += 1;
                continue;
            }
            let label = mp.label();
            for f in &mut out[l.start..=l.stop] {
                f[arm] = Some(label.clone());
            }
        }
        l.mps.iter().for_each(|mp| holders.update(mp));
    }
    Ok(out)
}

/// Per frame, the gesture of a JIGSAWS transcription (`start end Gn`, 1-based inclusive).
fn parse_gestures(text: &str, n_frames: usize, path: &Path) -> Result<Vec<Option<u16>>, DataError> {
    let mut out = vec![None; n_frames];
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let err = |message: String| DataError::Parse { path: path.into(), line: i + 1, message };
        let w: Vec<&str> = line.split_whitespace().collect();
        let parsed = match w.as_slice() {
            [s, e, g] => s
                .parse::<usize>()
                .ok()
                .zip(e.parse::<usize>().ok())
                .zip(g.strip_prefix('G').and_then(|n| n.parse::<u16>().ok())),
            _ => None,
        };
        let Some(((start, end), gesture)) = parsed.filter(|((s, e), _)| *s >= 1 && s <= e) else {
            return Err(err(format!("expected `start end Gn` with 1 ≤ start ≤ end, got `{}`", line.trim())));
        };
        if end > n_frames {
            return Err(err(format!("frames {start}–{end} run past the kinematics ({n_frames} frames)")));
        }
        out[start - 1..end].iter_mut().for_each(|f| *f = Some(gesture));
    }
    Ok(out)
}

/// The meta file's skill and global rating score per trial name.
fn parse_meta(text: &str) -> BTreeMap<String, (Option<Skill>, Option<f64>)> {
    text.lines()
        .filter_map(|l| {
            let w: Vec<&str> = l.split_whitespace().collect();
            let skill = match *w.get(1)? {
                "E" => Some(Skill::Expert),
                "I" => Some(Skill::Intermediate),
                "N" => Some(Skill::Novice),
                _ => None,
            };
            Some((w[0].to_string(), (skill, w.get(2).and_then(|g| g.parse().ok()))))
        })
        .collect()
}

/// `(surgeon letter, trial)` of a COMPASS name `TASK_Sxx_Tyy`.
fn compass_subject_trial(stem: &str, task: &str) -> Option<(char, u32)> {
    let rest = stem.strip_prefix(task)?.strip_prefix("_S")?;
    let (s, t) = rest.split_once("_T")?;
    let s: u8 = s.parse().ok().filter(|s| (1..=26).contains(s))?;
    Some(((b'A' + s - 1) as char, t.parse().ok()?))
}

fn read(path: &Path) -> Result<String, DataError> {
    std::fs::read_to_string(path).map_err(|source| DataError::Io { path: path.into(), source })
}

/// The labelled trials of one task, with labels as strings (indexed by [`load_jigsaws`]).
fn load_task(
    root: &Path,
    task: &str,
    counts: &mut JigsawsCounts,
) -> Result<Vec<(JigsawsTrial, Vec<ArmLabels>)>, DataError> {
    let jig = root.join("jigsaws").join(task);
    let compass_dir = root.join("compass").join(task);
    let kin_dir = jig.join("kinematics").join("AllGestures");
    let meta_path = jig.join(format!("meta_file_{task}.txt"));
    let meta = if meta_path.is_file() { parse_meta(&read(&meta_path)?) } else { BTreeMap::new() };
    let rd = std::fs::read_dir(&compass_dir).map_err(|source| DataError::Io { path: compass_dir.clone(), source })?;
    let mut label_files: Vec<PathBuf> =
        rd.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.extension().is_some_and(|x| x == "txt")).collect();
    label_files.sort();
    // The kinematics files a label file names.
    let mut labelled = BTreeSet::new();
    let mut out = Vec::new();
    for label_path in &label_files {
        let stem = label_path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        let Some((surgeon, trial)) = compass_subject_trial(&stem, task) else {
            let message = format!("a COMPASS label file is named {task}_Sxx_Tyy");
            return Err(DataError::Parse { path: label_path.clone(), line: 0, message });
        };
        let name = format!("{task}_{surgeon}{trial:03}");
        labelled.insert(format!("{name}.txt"));
        let kin_path = kin_dir.join(format!("{name}.txt"));
        let kinematics = match kin_path.is_file() {
            true => Some(parse_jigsaws_kinematics(&read(&kin_path)?, &kin_path)?),
            false => None,
        };
        let Some(kinematics) = kinematics.filter(|k| !k.frames.is_empty()) else {
            counts.skipped_no_kinematics += 1;
            continue;
        };
        let n = kinematics.frames.len();
        let labels = per_frame_labels(&parse_compass_labels(&read(label_path)?, label_path)?, n, label_path, counts)?;
        let gesture_path = jig.join("transcriptions").join(format!("{name}.txt"));
        let gestures = if gesture_path.is_file() {
            parse_gestures(&read(&gesture_path)?, n, &gesture_path)?
        } else {
            vec![None; n]
        };
        let (skill, global_rating) = meta.get(&name).copied().unwrap_or((None, None));
        let subject = format!("S{:02}", surgeon as u8 - b'A' + 1);
        let t = JigsawsTrial {
            task: task.into(),
            name,
            surgeon,
            subject,
            trial,
            skill,
            global_rating,
            kinematics,
            mp: Vec::new(),
            gestures,
        };
        out.push((t, labels));
    }
    let unlabelled = std::fs::read_dir(&kin_dir)
        .map(|rd| rd.filter_map(|e| e.ok()).filter(|e| !labelled.contains(&*e.file_name().to_string_lossy())).count())
        .unwrap_or(0);
    counts.skipped_no_labels += unlabelled as u64;
    Ok(out)
}

/// Loads `jigsaws:ROOT[:TASK]`: every task under `root` (those of [`TASKS`] present), or the
/// one named.
pub fn load_jigsaws(root: &Path, task: Option<&str>) -> Result<JigsawsSet, DataError> {
    let tasks: Vec<&str> = match task {
        Some(t) => vec![t],
        None => TASKS.into_iter().filter(|t| root.join("compass").join(t).is_dir()).collect(),
    };
    if tasks.is_empty() {
        return Err(DataError::NoTrial { path: root.join("compass") });
    }
    let mut counts = JigsawsCounts::default();
    let mut loaded = Vec::new();
    for t in tasks {
        loaded.extend(load_task(root, t, &mut counts)?);
    }
    if loaded.is_empty() {
        return Err(DataError::NoTrial { path: root.into() });
    }
    let vocabulary: Vec<String> = loaded
        .iter()
        .flat_map(|(_, l)| l.iter().flatten().flatten().cloned())
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect();
    let index = |label: &Option<String>| label.as_ref().and_then(|l| vocabulary.binary_search(l).ok());
    let trials = loaded
        .into_iter()
        .map(|(mut t, labels)| {
            t.mp = labels.iter().map(|f| [index(&f[0]), index(&f[1])]).collect();
            t
        })
        .collect();
    Ok(JigsawsSet { root: root.into(), trials, vocabulary, counts })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 76-column row: arm 0's block (39–57) at x = `r_x`, arm 1's (58–76) at x = `l_x`,
    /// both turned `yaw` about z; the master blocks hold zeros.
    fn row(r_x: f64, l_x: f64, yaw: f64) -> String {
        let (c, s) = (yaw.cos(), yaw.sin());
        let block = |x: f64, grip: f64| {
            let mut v = vec![x, 0.02, 0.03, c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0];
            v.extend([0.0; 6]);
            v.push(grip);
            v
        };
        let mut v = vec![0.0; 38];
        v.extend(block(r_x, 0.3));
        v.extend(block(l_x, -0.2));
        v.iter().map(|x| format!("{x:.6}")).collect::<Vec<_>>().join(" ")
    }

    fn write(path: &Path, text: &str) {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(path, text).unwrap();
    }

    /// ROOT with one Suturing trial `B001` of `frames` rows and the given label lines.
    fn root_with(frames: usize, labels: &str) -> tempfile::TempDir {
        let dir = tempfile::tempdir().unwrap();
        let kin: Vec<String> = (0..frames).map(|k| row(0.1 + k as f64 * 1e-3, -0.1, 0.5)).collect();
        let jig = dir.path().join("jigsaws/Suturing");
        write(&jig.join("kinematics/AllGestures/Suturing_B001.txt"), &kin.join("\n"));
        write(&jig.join("transcriptions/Suturing_B001.txt"), "2 5 G1 \n6 10 G12 \n");
        write(&jig.join("meta_file_Suturing.txt"), "Suturing_B001\t\tN\t13\t\t3\t2\t1\t2\t2\t3\n");
        write(
            &dir.path().join("compass/Suturing/Suturing_S02_T01.txt"),
            &format!("Start Stop Motion Primitive\n{labels}"),
        );
        dir
    }

    #[test]
    fn the_crossed_blocks_become_r_and_l_with_quaternions_and_metadata() {
        let dir = root_with(12, "0 3 Grasp(R, Needle)\n");
        let set = load_jigsaws(dir.path(), Some("Suturing")).unwrap();
        let t = &set.trials[0];
        assert_eq!((t.name.as_str(), t.surgeon, t.subject.as_str(), t.trial), ("Suturing_B001", 'B', "S02", 1));
        assert_eq!((t.skill, t.global_rating), (Some(Skill::Novice), Some(13.0)));
        let f = &t.kinematics.frames[2];
        // Arm 0 (PSM1, COMPASS R) is columns 39–57, arm 1 (PSM2, L) 58–76.
        assert!((f[0].position_m.x - 0.102).abs() < 1e-9 && (f[1].position_m.x + 0.1).abs() < 1e-9);
        assert!(
            (f[0].orientation.angle() - 0.5).abs() < 1e-5 && (f[0].orientation.axis().unwrap().z - 1.0).abs() < 1e-9
        );
        assert_eq!((f[0].gripper_rad, f[1].gripper_rad), (0.3, -0.2));
        assert_eq!(t.gestures[0..6], [None, Some(1), Some(1), Some(1), Some(1), Some(12)]);
        assert_eq!(set.vocabulary, ["Grasp(Grasper, Needle)"]);
        assert_eq!((t.mp[3], t.mp[4]), ([Some(0), None], [None, None]));
    }

    #[test]
    fn an_object_mp_belongs_to_the_hand_holding_the_object() {
        let labels =
            "0 1 Grasp(R, Needle)\n2 3 Touch(Needle, Fabric/Tissue)\n4 5 Grasp(L, Needle) Release(R, Needle)\n\
                      6 7 Push(Needle, Fabric/Tissue)\n8 8 Release(L, Needle)\n9 9 Untouch(Needle, Fabric/Tissue)\n\
                      10 10 Untouch(R, Thread) Release(R, Needle)\n";
        let dir = root_with(12, labels);
        let set = load_jigsaws(dir.path(), None).unwrap();
        let label = |k: usize, arm: usize| set.trials[0].mp[k][arm].map(|i| set.vocabulary[i].as_str());
        let (r, l) = (0, 1);
        assert_eq!((label(2, r), label(2, l)), (Some("Touch(Needle, Fabric/Tissue)"), None));
        assert_eq!((label(4, r), label(4, l)), (Some("Release(Grasper, Needle)"), Some("Grasp(Grasper, Needle)")));
        assert_eq!(
            (label(6, r), label(6, l)),
            (None, Some("Push(Needle, Fabric/Tissue)")),
            "after the handover L holds it"
        );
        assert_eq!((label(9, r), label(9, l)), (None, None), "nobody holds the needle");
        assert_eq!(label(10, r), Some("Untouch(Grasper, Thread)"), "the first MP of one hand is kept");
        assert_eq!(label(11, r), None, "no line covers frame 11: Idle");
        assert_eq!((set.counts.unheld_object_mps, set.counts.same_hand_conflicts), (1, 1));
    }

    #[test]
    fn bad_files_name_the_file_and_line() {
        let dir = root_with(6, "0 6 Grasp(R, Needle)\n");
        let e = load_jigsaws(dir.path(), None).unwrap_err().to_string();
        assert!(e.contains("Suturing_S02_T01.txt:2") && e.contains("run past"), "{e}");
        for (text, want) in [
            (format!("{}\n{}", row(0.1, 0.1, 0.0), "1 2 3"), "AllGestures/Suturing_B001.txt:2: expected 76 columns"),
            (
                format!("{}\n{}", row(0.1, 0.1, 0.0), row(0.1, 0.1, 0.0).replacen("1.000000", "1.100000", 1)),
                ":2: arm 0's rotation",
            ),
        ] {
            let dir = root_with(6, "0 1 Grasp(R, Needle)\n");
            write(&dir.path().join("jigsaws/Suturing/kinematics/AllGestures/Suturing_B001.txt"), &text);
            let e = load_jigsaws(dir.path(), None).unwrap_err().to_string();
            assert!(e.contains(want), "{e}");
        }
        let dir = root_with(6, "0 1 Grasp R Needle\n");
        let e = load_jigsaws(dir.path(), None).unwrap_err().to_string();
        assert!(e.contains("Suturing_S02_T01.txt:2") && e.contains("Verb(Agent, Object)"), "{e}");
    }

    #[test]
    fn trials_without_kinematics_or_labels_are_skipped_and_counted() {
        let dir = root_with(12, "0 1 Grasp(R, Needle)\n");
        let c = dir.path().join("compass/Suturing");
        write(&c.join("Suturing_S03_T02.txt"), "Start Stop Motion Primitive\n0 1 Grasp(L, Ring)\n");
        write(&c.join("Suturing_S04_T01.txt"), "Start Stop Motion Primitive\n0 1 Grasp(L, Ring)\n");
        let k = dir.path().join("jigsaws/Suturing/kinematics/AllGestures");
        write(&k.join("Suturing_D001.txt"), "");
        write(&k.join("Suturing_E003.txt"), &row(0.1, 0.1, 0.0));
        let set = load_jigsaws(dir.path(), None).unwrap();
        assert_eq!(set.trials.len(), 1);
        assert_eq!((set.counts.skipped_no_kinematics, set.counts.skipped_no_labels), (2, 1));
    }
}
