//! COMPASS motion-primitive label files (`motion_primitives/*.txt`).
//!
//! ```text
//! Start Stop Motion Primitive
//! 0 969 Touch(L, Ball/Block/Sleeve)
//! 1300 1459 Release(R, Ball/Block/Sleeve) Touch(Ball/Block/Sleeve, Pole)
//! ```
//!
//! Each line gives an inclusive range of 30 Hz frames and one or two labels (two when both
//! arms act at once). Frames no line covers are Idle. Labels map onto the task model:
//!
//! | label | motion primitive | actor |
//! |---|---|---|
//! | `Touch(L\|R, obj)` | Touch(Grasper, Peg) | that grasper |
//! | `Grasp(L\|R, obj)` | Grasp(Grasper, Peg) | that grasper |
//! | `Release(L\|R, obj)` | Release(Grasper, Peg) | that grasper |
//! | `Untouch(L\|R, obj)` | Untouch(Grasper, Peg) | that grasper |
//! | `Untouch(obj, Pole)` | Untouch(Peg, Pole) | the arm holding the peg |
//! | `Touch(obj, Pole)` | Touch(Peg, Pole) | the arm holding the peg |
//!
//! The holder is the grasper of the most recent Grasp not yet Released (or, before any grasp,
//! the grasper of the line's other label, else none). Graspers map to arms by
//! [`GrasperArms`]; the default puts R on PSM1 and L on PSM2, because in the real
//! `Peg_Transfer_S01_T01.csv` PSM1 starts at x = +0.091 m and PSM2 at x = −0.034 m in the
//! camera frame (x to the right).

use std::path::{Path, PathBuf};

use crate::compass::DataError;
pub use teleop_protocol::task::GrasperArms;
use teleop_protocol::task::{Grasper, MotionPrimitive};
use teleop_protocol::wire::ARM_COUNT;

/// Who performs a labelled MP.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Actor {
    Grasper(Grasper),
    /// The peg (`Touch/Untouch(obj, Pole)`): performed by whichever arm holds it.
    Object,
}

/// One label of a line.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MpLabel {
    pub mp: MotionPrimitive,
    pub actor: Actor,
}

/// One line: frames `start..=stop` and their labels.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LabelSegment {
    pub start: u32,
    pub stop: u32,
    pub labels: Vec<MpLabel>,
    /// 1-based line in the file.
    pub line: usize,
}

/// A parsed label file.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LabelFile {
    pub path: PathBuf,
    pub segments: Vec<LabelSegment>,
}

/// The labels of one frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FrameLabels {
    /// Per arm; Idle where the arm does nothing labelled.
    pub arm: [MotionPrimitive; ARM_COUNT],
    /// The frame's task-level MP: the line's first label, or Idle.
    pub task: MotionPrimitive,
}

fn parse_label(text: &str) -> Result<MpLabel, String> {
    let text = text.trim();
    let open = text.find('(').ok_or_else(|| format!("`{text}` is not of the form Verb(A, B)"))?;
    if !text.ends_with(')') {
        return Err(format!("`{text}` is not of the form Verb(A, B)"));
    }
    let verb = &text[..open];
    let args: Vec<&str> = text[open + 1..text.len() - 1].split(',').map(str::trim).collect();
    if args.len() != 2 {
        return Err(format!("`{text}` must have two arguments"));
    }
    let grasper = match args[0] {
        "L" => Some(Grasper::Left),
        "R" => Some(Grasper::Right),
        _ => None,
    };
    let on_pole = args[1] == "Pole";
    let (mp, actor) = match (verb, grasper, on_pole) {
        ("Touch", Some(g), false) => (MotionPrimitive::TouchGrasperPeg, Actor::Grasper(g)),
        ("Grasp", Some(g), false) => (MotionPrimitive::GraspGrasperPeg, Actor::Grasper(g)),
        ("Release", Some(g), false) => (MotionPrimitive::ReleaseGrasperPeg, Actor::Grasper(g)),
        ("Untouch", Some(g), false) => (MotionPrimitive::UntouchGrasperPeg, Actor::Grasper(g)),
        ("Untouch", None, true) => (MotionPrimitive::UntouchPegPole, Actor::Object),
        ("Touch", None, true) => (MotionPrimitive::TouchPegPole, Actor::Object),
        _ => return Err(format!("unknown label `{text}`")),
    };
    Ok(MpLabel { mp, actor })
}

/// One MP's outcome: frames `start..=stop` of `label` succeeded or not (the synthetic
/// generator's `outcomes/<trial>.csv`; a data set without the folder has none).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Outcome {
    pub start: u32,
    pub stop: u32,
    pub label: MpLabel,
    pub succeeded: bool,
}

/// Parses an outcome file, `start,stop,label,success` with a header line and the label
/// quoted (`0,66,"Touch(L, Ball/Block/Sleeve)",true`); `path` names it in errors.
pub fn parse_outcomes(text: &str, path: &Path) -> Result<Vec<Outcome>, DataError> {
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate().skip(1) {
        let line_no = i + 1;
        if line.trim().is_empty() {
            continue;
        }
        let err = |message: String| DataError::Parse { path: path.into(), line: line_no, message };
        let (frames, rest) =
            line.split_once(",\"").ok_or_else(|| err("expected start,stop,\"label\",success".into()))?;
        let (label, success) = rest.rsplit_once("\",").ok_or_else(|| err("the label must be quoted".into()))?;
        let (start, stop) = frames.split_once(',').ok_or_else(|| err("expected start,stop".into()))?;
        let number = |t: &str| t.trim().parse::<u32>().map_err(|e| err(format!("frame `{t}`: {e}")));
        let succeeded = match success.trim() {
            "true" => true,
            "false" => false,
            other => return Err(err(format!("success must be true or false, got `{other}`"))),
        };
        let (start, stop) = (number(start)?, number(stop)?);
        if stop < start {
            return Err(err(format!("stop {stop} before start {start}")));
        }
        out.push(Outcome { start, stop, label: parse_label(label).map_err(err)?, succeeded });
    }
    Ok(out)
}

/// Reads and parses an outcome file.
pub fn load_outcomes(path: &Path) -> Result<Vec<Outcome>, DataError> {
    let text = std::fs::read_to_string(path).map_err(|source| DataError::Io { path: path.into(), source })?;
    parse_outcomes(&text, path)
}

/// Splits a line's label text into labels: `Verb(a, b) Verb(c, d)`.
fn split_labels(text: &str) -> Result<Vec<&str>, String> {
    let mut out = Vec::new();
    let mut depth = 0i32;
    let mut start = 0;
    for (i, c) in text.char_indices() {
        match c {
            '(' => depth += 1,
            ')' => {
                depth -= 1;
                if depth == 0 {
                    out.push(text[start..=i].trim());
                    start = i + 1;
                }
            }
            _ => {}
        }
        if !(0..=1).contains(&depth) {
            return Err("unbalanced parentheses".into());
        }
    }
    if depth != 0 || !text[start..].trim().is_empty() {
        return Err(format!("cannot read labels from `{}`", text.trim()));
    }
    Ok(out)
}

/// Parses label-file text; `path` names the file in errors.
pub fn parse_labels(text: &str, path: &Path) -> Result<LabelFile, DataError> {
    let mut segments: Vec<LabelSegment> = Vec::new();
    for (idx, raw) in text.lines().enumerate() {
        let line = idx + 1;
        let err = |message: String| DataError::Parse { path: path.into(), line, message };
        let t = raw.trim();
        if t.is_empty() || (idx == 0 && t.starts_with("Start")) {
            continue;
        }
        let mut it = t.splitn(3, char::is_whitespace);
        let (Some(a), Some(b), Some(rest)) = (it.next(), it.next(), it.next()) else {
            return Err(err("expected `START STOP LABEL [LABEL]`".into()));
        };
        let start: u32 = a.parse().map_err(|_| err(format!("start frame `{a}` is not a non-negative integer")))?;
        let stop: u32 = b.parse().map_err(|_| err(format!("stop frame `{b}` is not a non-negative integer")))?;
        if stop < start {
            return Err(err(format!("stop frame {stop} is before start frame {start}")));
        }
        if let Some(prev) = segments.last() {
            if start <= prev.stop {
                return Err(err(format!(
                    "frames {start}–{stop} overlap the previous line's {}–{}",
                    prev.start, prev.stop
                )));
            }
        }
        let labels: Vec<MpLabel> =
            split_labels(rest).map_err(&err)?.into_iter().map(parse_label).collect::<Result<_, _>>().map_err(err)?;
        if labels.is_empty() || labels.len() > 2 {
            return Err(err(format!("expected one or two labels, found {}", labels.len())));
        }
        segments.push(LabelSegment { start, stop, labels, line });
    }
    Ok(LabelFile { path: path.into(), segments })
}

/// Reads and parses a label file.
pub fn load_labels(path: &Path) -> Result<LabelFile, DataError> {
    let text = std::fs::read_to_string(path).map_err(|source| DataError::Io { path: path.into(), source })?;
    parse_labels(&text, path)
}

impl LabelFile {
    /// Frames covered by the last line, plus one.
    pub fn frame_count(&self) -> u32 {
        self.segments.last().map_or(0, |s| s.stop + 1)
    }

    /// The sequence of labelled MPs (one entry per label, in file order).
    pub fn sequence(&self) -> Vec<MpLabel> {
        self.segments.iter().flat_map(|s| s.labels.iter().copied()).collect()
    }

    /// Per-frame labels for a trial of `n_frames` frames. A line past the kinematics is an
    /// error naming the file and the line.
    pub fn per_frame(&self, n_frames: usize, arms: GrasperArms) -> Result<Vec<FrameLabels>, DataError> {
        let mut out =
            vec![FrameLabels { arm: [MotionPrimitive::Idle; ARM_COUNT], task: MotionPrimitive::Idle }; n_frames];
        let mut holders: Vec<Grasper> = Vec::new();
        for seg in &self.segments {
            if seg.stop as usize >= n_frames {
                return Err(DataError::Parse {
                    path: self.path.clone(),
                    line: seg.line,
                    message: format!("frames {}–{} run past the kinematics ({n_frames} frames)", seg.start, seg.stop),
                });
            }
            // The line's own grasper, for an object MP before any grasp.
            let line_grasper = seg.labels.iter().find_map(|l| match l.actor {
                Actor::Grasper(g) => Some(g),
                Actor::Object => None,
            });
            for l in &seg.labels {
                let g = match l.actor {
                    Actor::Grasper(g) => Some(g),
                    Actor::Object => holders.last().copied().or(line_grasper),
                };
                if let Some(g) = g {
                    let a = arms.arm(g);
                    for f in &mut out[seg.start as usize..=seg.stop as usize] {
                        f.arm[a] = l.mp;
                    }
                }
            }
            for f in &mut out[seg.start as usize..=seg.stop as usize] {
                f.task = seg.labels[0].mp;
            }
            for l in &seg.labels {
                match (l.mp, l.actor) {
                    (MotionPrimitive::GraspGrasperPeg, Actor::Grasper(g)) => {
                        holders.retain(|h| *h != g);
                        holders.push(g);
                    }
                    (MotionPrimitive::ReleaseGrasperPeg, Actor::Grasper(g)) => holders.retain(|h| *h != g),
                    _ => {}
                }
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_labels_on_one_line_and_object_mps() {
        let text = "Start Stop Motion Primitive\n0 9 Grasp(L, Ball/Block/Sleeve)\n10 19 Untouch(Ball/Block/Sleeve, Pole)\n\
                    20 29 Grasp(R, Ball/Block/Sleeve)\n30 39 Release(L, Ball/Block/Sleeve) Touch(Ball/Block/Sleeve, Pole)\n";
        let f = parse_labels(text, Path::new("x.txt")).unwrap();
        assert_eq!(f.segments.len(), 4);
        assert_eq!(f.segments[3].labels.len(), 2);
        let frames = f.per_frame(45, GrasperArms::default()).unwrap();
        let (l, r) = (1, 0);
        assert_eq!(frames[15].arm[l], MotionPrimitive::UntouchPegPole, "L holds the peg");
        assert_eq!(frames[15].arm[r], MotionPrimitive::Idle);
        // After R grasps, R holds: the peg's Touch(Peg, Pole) is R's, the Release is L's.
        assert_eq!(frames[35].arm[l], MotionPrimitive::ReleaseGrasperPeg);
        assert_eq!(frames[35].arm[r], MotionPrimitive::TouchPegPole);
        assert_eq!(frames[35].task, MotionPrimitive::ReleaseGrasperPeg);
        assert_eq!(frames[42].task, MotionPrimitive::Idle, "uncovered frames are Idle");
    }

    #[test]
    fn bad_files_name_the_line() {
        let cases = [
            ("0 9 Touch(L, Ball/Block/Sleeve)\n5 12 Grasp(L, Ball/Block/Sleeve)\n", "x.txt:2", "overlap"),
            ("0 9 Touch(L, Ball/Block/Sleeve)\n12 10 Grasp(L, Ball/Block/Sleeve)\n", "x.txt:2", "before start"),
            ("0 9 Poke(L, Ball/Block/Sleeve)\n", "x.txt:1", "unknown label"),
            ("0 9\n", "x.txt:1", "START STOP"),
            ("a 9 Touch(L, X)\n", "x.txt:1", "start frame"),
            ("0 9 Touch(L, X) Grasp(L, X) Release(L, X)\n", "x.txt:1", "one or two"),
        ];
        for (text, at, what) in cases {
            let e = parse_labels(text, Path::new("x.txt")).expect_err(text).to_string();
            assert!(e.contains(at) && e.contains(what), "{text} → {e}");
        }
        let f = parse_labels("0 99 Touch(L, X)\n", Path::new("x.txt")).unwrap();
        let e = f.per_frame(50, GrasperArms::default()).unwrap_err().to_string();
        assert!(e.contains("x.txt:1") && e.contains("run past"), "{e}");
    }

    #[test]
    fn outcome_files_parse_and_bad_lines_name_the_line() {
        let text = "start,stop,label,success\n0,66,\"Touch(L, Ball/Block/Sleeve)\",true\n67,126,\"Grasp(L, Ball/Block/Sleeve)\",false\n";
        let o = parse_outcomes(text, Path::new("o.csv")).unwrap();
        assert_eq!(o.len(), 2);
        assert_eq!((o[1].start, o[1].stop, o[1].succeeded), (67, 126, false));
        assert_eq!(o[1].label.mp, MotionPrimitive::GraspGrasperPeg);
        assert_eq!(o[1].label.actor, Actor::Grasper(Grasper::Left));
        let bad = parse_outcomes("h\n1,2,\"Touch(L, X)\",maybe\n", Path::new("o.csv")).unwrap_err().to_string();
        assert!(bad.contains("o.csv") && bad.contains('2') && bad.contains("maybe"), "{bad}");
    }
}
