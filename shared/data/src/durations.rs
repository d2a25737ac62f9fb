//! How long each motion primitive lasts in a data set, beside the paper's Table I and the four
//! real DESK label files of `shared/data` (embedded, so every evaluation can say how its data
//! set compares).
//!
//! A duration is one contiguous run of the MP on one arm ([`crate::dataset::label_runs`]),
//! in seconds at the label files' 30 Hz. Table I lists the grasper MPs per grasper (left and
//! right); [`table1_mean_s`] gives the mean of the two rows for the per-arm MPs.

use std::path::Path;

use teleop_protocol::task::MotionPrimitive;
use teleop_protocol::wire::ARM_COUNT;

use crate::compass::COMPASS_RATE_HZ;
use crate::dataset::{label_runs, Dataset};
use crate::labels::{parse_labels, GrasperArms};
use crate::synthetic::table1;

/// The four real DESK peg-transfer label files: `(name, text)`.
pub const REAL_DESK_LABELS: [(&str, &str); 4] = [
    ("Peg_Transfer_S01_T02", include_str!("../tests/fixtures/motion_primitives/Peg_Transfer_S01_T02.txt")),
    ("Peg_Transfer_S04_T01", include_str!("../tests/fixtures/motion_primitives/Peg_Transfer_S04_T01.txt")),
    ("Peg_Transfer_S06_T01", include_str!("../tests/fixtures/motion_primitives/Peg_Transfer_S06_T01.txt")),
    ("Peg_Transfer_S08_T01", include_str!("../tests/fixtures/motion_primitives/Peg_Transfer_S08_T01.txt")),
];

/// Summary of a set of durations, seconds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DurationStats {
    pub segments: usize,
    pub mean_s: f64,
    pub median_s: f64,
    pub p90_s: f64,
}

impl DurationStats {
    /// `None` for no durations.
    pub fn of(durations_s: &[f64]) -> Option<Self> {
        if durations_s.is_empty() {
            return None;
        }
        let mut v = durations_s.to_vec();
        teleop_stats::quantile::sort(&mut v);
        let q = |f: f64| teleop_stats::quantile::of_sorted(&v, f).unwrap_or(f64::NAN);
        Some(Self {
            segments: v.len(),
            mean_s: v.iter().sum::<f64>() / v.len() as f64,
            median_s: q(0.5),
            p90_s: q(0.9),
        })
    }

    /// The spread the issue tracks: 90th percentile over median.
    pub fn p90_over_median(&self) -> f64 {
        self.p90_s / self.median_s
    }
}

/// The durations of `mp` in a data set's labelled trials, seconds.
pub fn dataset_durations_s(ds: &Dataset, mp: MotionPrimitive) -> Vec<f64> {
    ds.segments(mp).iter().map(|s| (s.stop - s.start + 1) as f64 / ds.trials[s.trial].kinematics.rate_hz).collect()
}

/// The durations of `mp` in the four real label files, seconds (a file that does not parse
/// contributes nothing; a test checks that all four do).
pub fn real_label_durations_s(mp: MotionPrimitive) -> Vec<f64> {
    let mut out = Vec::new();
    for (name, text) in REAL_DESK_LABELS {
        let Ok(file) = parse_labels(text, Path::new(name)) else { continue };
        let Ok(frames) = file.per_frame(file.frame_count() as usize, GrasperArms::default()) else { continue };
        for arm in 0..ARM_COUNT {
            out.extend(label_runs(&frames, arm, mp).iter().map(|(a, b)| (b - a + 1) as f64 / COMPASS_RATE_HZ));
        }
    }
    out
}

/// The paper's Table I mean duration of `mp`, seconds (per-grasper rows averaged).
pub fn table1_mean_s(mp: MotionPrimitive) -> Option<f64> {
    use MotionPrimitive::*;
    Some(match mp {
        TouchGrasperPeg => (table1::TOUCH_L_PEG + table1::TOUCH_R_PEG) / 2.0,
        GraspGrasperPeg => (table1::GRASP_L + table1::GRASP_R) / 2.0,
        UntouchPegPole => table1::UNTOUCH_PEG_POLE,
        TouchPegPole => table1::TOUCH_PEG_POLE,
        ReleaseGrasperPeg => (table1::RELEASE_L + table1::RELEASE_R) / 2.0,
        UntouchGrasperPeg => table1::UNTOUCH_L_PEG,
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_real_label_files_parse_and_touch_is_heavy_tailed() {
        for (name, text) in REAL_DESK_LABELS {
            let f = parse_labels(text, Path::new(name)).unwrap();
            assert!(f.per_frame(f.frame_count() as usize, GrasperArms::default()).is_ok(), "{name}");
        }
        let touch = DurationStats::of(&real_label_durations_s(MotionPrimitive::TouchGrasperPeg)).unwrap();
        assert!(touch.segments >= 20, "{touch:?}");
        assert!(touch.p90_over_median() > 2.5, "{touch:?}");
        assert!(DurationStats::of(&[]).is_none());
        let s = DurationStats::of(&[1.0, 2.0, 3.0, 10.0]).unwrap();
        assert_eq!((s.median_s, s.mean_s), (3.0, 4.0));
    }
}
