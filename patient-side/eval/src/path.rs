//! Path deviation per motion primitive (§IV-E1): position RMSE and orientation RMSE
//! `2·acos|q_exec · q_intended|` after dynamic time warping.
//!
//! Each arm's samples are cut into segments by the MP the trial labels at that time. Within
//! a segment both paths are taken relative to their pose at the segment's start, so the
//! deviation counted is what arose *during* that MP (an offset left by an earlier loss is not
//! charged again to every later MP). The two relative paths are aligned by DTW on position
//! with a Sakoe–Chiba band ([`DTW_BAND_S`]) and the same alignment is used for orientation.
//! Squared errors are pooled over all aligned pairs of all segments of an MP, so long
//! segments weigh more, as in the paper's per-sample RMSE.
//!
//! A trial without MP labels (a recorded console session, COMPASS kinematics without
//! `motion_primitives/`) has no per-MP rows: its samples are cut into windows of
//! [`UNLABELLED_SEGMENT_S`] wherever the arm follows the surgeon, and counted in the pooled
//! row only.

use std::collections::BTreeMap;

use nalgebra::UnitQuaternion;
use serde::Serialize;
use teleop_protocol::pose::ArmPose;
use teleop_protocol::task::MotionPrimitive;
use teleop_protocol::wire::{Mode, ARM_COUNT};

use crate::session::Sample;

/// Half width of the DTW band, seconds: how far in time a point may be matched.
pub const DTW_BAND_S: f64 = 0.5;

/// Window of an unlabelled trial's segments, seconds: about the median MP duration in the
/// four real DESK label files of `shared/data` (1.7 s over 115 MPs; mean 3.8 s).
pub const UNLABELLED_SEGMENT_S: f64 = 2.0;

/// Sums behind an RMSE.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct ErrorSums {
    pub sq_position_m2: f64,
    pub sq_orientation_rad2: f64,
    pub pairs: u64,
    pub segments: u64,
}

impl ErrorSums {
    pub fn merge(&mut self, o: &ErrorSums) {
        self.sq_position_m2 += o.sq_position_m2;
        self.sq_orientation_rad2 += o.sq_orientation_rad2;
        self.pairs += o.pairs;
        self.segments += o.segments;
    }

    pub fn position_rmse_mm(&self) -> f64 {
        if self.pairs == 0 {
            f64::NAN
        } else {
            (self.sq_position_m2 / self.pairs as f64).sqrt() * 1e3
        }
    }

    pub fn orientation_rmse_rad(&self) -> f64 {
        if self.pairs == 0 {
            f64::NAN
        } else {
            (self.sq_orientation_rad2 / self.pairs as f64).sqrt()
        }
    }
}

/// Per-MP error sums of a run (or of many, merged).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PathDeviation {
    pub by_mp: BTreeMap<MotionPrimitive, ErrorSums>,
    pub all: ErrorSums,
}

impl PathDeviation {
    pub fn merge(&mut self, o: &PathDeviation) {
        for (mp, e) in &o.by_mp {
            self.by_mp.entry(*mp).or_default().merge(e);
        }
        self.all.merge(&o.all);
    }

    /// Pooled over the task's MPs: every labelled MP but Idle (`task MPs` in the tables).
    pub fn task_mps(&self) -> ErrorSums {
        let mut e = ErrorSums::default();
        for (_, s) in self.by_mp.iter().filter(|(mp, _)| **mp != MotionPrimitive::Idle) {
            e.merge(s);
        }
        e
    }
}

/// Angle between two orientations, radians: `2·acos|⟨q_a, q_b⟩|`.
pub fn orientation_error_rad(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> f64 {
    2.0 * a.coords.dot(&b.coords).abs().min(1.0).acos()
}

/// Dynamic time warping of `n` against `m` points with a Sakoe–Chiba band of `band` points
/// around the diagonal; returns the aligned index pairs from `(0, 0)` to `(n − 1, m − 1)`.
pub fn dtw_path(n: usize, m: usize, band: usize, cost: impl Fn(usize, usize) -> f64) -> Vec<(usize, usize)> {
    if n == 0 || m == 0 {
        return Vec::new();
    }
    // Row i covers columns centre(i) − w ..= centre(i) + w, w ≥ the slope's need.
    let w = band.max(n.abs_diff(m)) + 1;
    let width = 2 * w + 1;
    let centre = |i: usize| if n > 1 { i * (m - 1) / (n - 1) } else { 0 };
    let col0 = |i: usize| centre(i).saturating_sub(w);
    let mut acc = vec![f64::INFINITY; n * width];
    let at = |acc: &Vec<f64>, i: usize, j: usize| -> f64 {
        let c0 = col0(i);
        if j < c0 || j >= c0 + width || j >= m {
            f64::INFINITY
        } else {
            acc[i * width + (j - c0)]
        }
    };
    for i in 0..n {
        let c0 = col0(i);
        for j in c0..(c0 + width).min(m) {
            let best_prev = if i == 0 && j == 0 {
                0.0
            } else {
                let mut b = f64::INFINITY;
                if i > 0 {
                    b = b.min(at(&acc, i - 1, j));
                    if j > 0 {
                        b = b.min(at(&acc, i - 1, j - 1));
                    }
                }
                if j > 0 {
                    b = b.min(at(&acc, i, j - 1));
                }
                b
            };
            acc[i * width + (j - c0)] = best_prev + cost(i, j);
        }
    }
    // Backtrack.
    let (mut i, mut j) = (n - 1, m - 1);
    let mut path = vec![(i, j)];
    while i > 0 || j > 0 {
        let candidates = [
            (i > 0 && j > 0).then(|| (at(&acc, i - 1, j - 1), i - 1, j - 1)),
            (i > 0).then(|| (at(&acc, i - 1, j), i - 1, j)),
            (j > 0).then(|| (at(&acc, i, j - 1), i, j - 1)),
        ];
        let Some((_, pi, pj)) = candidates.into_iter().flatten().min_by(|a, b| a.0.total_cmp(&b.0)) else { break };
        i = pi;
        j = pj;
        path.push((i, j));
    }
    path.reverse();
    path
}

/// Errors of one segment: executed against intended, both relative to their first pose.
pub fn segment_errors(executed: &[ArmPose], intended: &[ArmPose], band: usize) -> ErrorSums {
    let (Some(e0), Some(i0)) = (executed.first(), intended.first()) else { return ErrorSums::default() };
    let rel = |p: &ArmPose, p0: &ArmPose| (p.position_m - p0.position_m, p.orientation * p0.orientation.inverse());
    let e: Vec<_> = executed.iter().map(|p| rel(p, e0)).collect();
    let t: Vec<_> = intended.iter().map(|p| rel(p, i0)).collect();
    let path = dtw_path(e.len(), t.len(), band, |a, b| (e[a].0 - t[b].0).norm_squared());
    let mut s = ErrorSums { segments: 1, ..Default::default() };
    for (a, b) in path {
        s.sq_position_m2 += (e[a].0 - t[b].0).norm_squared();
        s.sq_orientation_rad2 += orientation_error_rad(&e[a].1, &t[b].1).powi(2);
        s.pairs += 1;
    }
    s
}

/// Path deviation of a session's samples (see the module docs). Only samples that follow
/// the surgeon count (Teleoperation, Short-Term Recovery); a segment is also cut where the
/// arm stops following. `labelled`: whether the trial has MP labels (otherwise windows).
pub fn path_deviation(samples: &[Sample], sample_period_s: f64, labelled: bool) -> PathDeviation {
    let band = (DTW_BAND_S / sample_period_s).round().max(1.0) as usize;
    let window = (UNLABELLED_SEGMENT_S / sample_period_s).round().max(2.0) as usize;
    let mut out = PathDeviation::default();
    let flush = |key: Option<SegmentKey>, run: &mut Vec<usize>, arm: usize, out: &mut PathDeviation| {
        if let (Some(key), true) = (key, run.len() >= 2) {
            let exe: Vec<ArmPose> = run.iter().map(|&i| samples[i].executed[arm]).collect();
            let int: Vec<ArmPose> = run.iter().map(|&i| samples[i].intended[arm]).collect();
            let e = segment_errors(&exe, &int, band);
            if let SegmentKey::Mp(mp) = key {
                out.by_mp.entry(mp).or_default().merge(&e);
            }
            out.all.merge(&e);
        }
        run.clear();
    };
    for arm in 0..ARM_COUNT {
        let mut run: Vec<usize> = Vec::new();
        let mut run_key: Option<SegmentKey> = None;
        for (i, s) in samples.iter().enumerate() {
            let follows = matches!(s.mode, Mode::Teleoperation | Mode::ShortTermRecovery);
            let key = match (follows, labelled) {
                (false, _) => None,
                (true, true) => s.mp[arm].map(SegmentKey::Mp),
                (true, false) => Some(SegmentKey::Window),
            };
            if key != run_key || (run.len() >= window && key == Some(SegmentKey::Window)) {
                flush(run_key, &mut run, arm, &mut out);
                run_key = key;
            }
            if key.is_some() {
                run.push(i);
            }
        }
        flush(run_key, &mut run, arm, &mut out);
    }
    out
}

/// What a segment is cut by.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum SegmentKey {
    Mp(MotionPrimitive),
    /// A window of an unlabelled trial.
    Window,
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    fn pose(x: f64) -> ArmPose {
        ArmPose { position_m: Vector3::new(x, 0.0, 0.0), orientation: UnitQuaternion::identity(), gripper_rad: 0.0 }
    }

    #[test]
    fn dtw_absorbs_a_time_shift_but_not_a_shape_error() {
        // The same ramp, one delayed by 5 samples: DTW matches all but the end, where the
        // delayed path is 1..5 mm short (RMSE √(55/105) ≈ 0.72 mm; 22 mm without warping).
        let a: Vec<ArmPose> = (0..100).map(|i| pose(i as f64 * 1e-3)).collect();
        let b: Vec<ArmPose> = (0..100).map(|i| pose((i as f64 - 5.0).max(0.0) * 1e-3)).collect();
        let shifted = segment_errors(&b, &a, 20);
        assert!(shifted.position_rmse_mm() < 0.8, "{}", shifted.position_rmse_mm());
        // Half the motion executed: a real deviation that no warping removes.
        let c: Vec<ArmPose> = (0..100).map(|i| pose(i as f64 * 0.5e-3)).collect();
        let half = segment_errors(&c, &a, 20);
        assert!(half.position_rmse_mm() > 10.0, "{}", half.position_rmse_mm());
        // An offset at the start does not count: paths are relative to their first pose.
        let d: Vec<ArmPose> = (0..100).map(|i| pose(0.05 + i as f64 * 1e-3)).collect();
        assert!(segment_errors(&d, &a, 20).position_rmse_mm() < 1e-9);
    }

    #[test]
    fn dtw_path_is_monotone_and_spans_both_sequences() {
        let p = dtw_path(30, 40, 5, |i, j| ((i as f64) * 4.0 / 3.0 - j as f64).abs());
        assert_eq!(p.first(), Some(&(0, 0)));
        assert_eq!(p.last(), Some(&(29, 39)));
        for w in p.windows(2) {
            assert!(w[1].0 >= w[0].0 && w[1].1 >= w[0].1 && w[1] != w[0]);
            assert!(w[1].0 - w[0].0 <= 1 && w[1].1 - w[0].1 <= 1);
        }
    }

    #[test]
    fn orientation_error_is_the_rotation_angle() {
        let a = UnitQuaternion::identity();
        let b = UnitQuaternion::from_euler_angles(0.0, 0.0, 0.3);
        assert!((orientation_error_rad(&a, &b) - 0.3).abs() < 1e-9);
        let neg = UnitQuaternion::new_unchecked(-b.into_inner());
        assert!((orientation_error_rad(&a, &neg) - 0.3).abs() < 1e-9, "q ≡ −q");
    }
}
