//! The movement-primitive library offline (paper V-C, the DMP rows of Table III): per LOSO
//! fold, one Cartesian DMP per MP learned from the training trials' segments, then every
//! test segment generated whole from its first pose and compared with the demonstration.
//!
//! Methods, each from the segment's first pose:
//! - `dmp`: the MP's DMP toward the segment's own last pose (the goal the task model will
//!   give live);
//! - `dmp_mean_goal`: the same DMP toward the learned mean end pose of the MP, which knows
//!   nothing of the board: how much the result owes to knowing the goal;
//! - `min_jerk_line`: a minimum-jerk straight line (slerp for the orientation) toward the
//!   segment's last pose, a baseline that knows the goal as well as `dmp` does;
//! - `hold`: the first pose held (no recovery).
//!
//! A generated trajectory runs on the DMP's own (median) duration, so it is resampled to the
//! demonstration's frame count before the frame-by-frame errors: the comparison is of the
//! path's course, not its timing. Position RMSE in mm, orientation RMSE in rad (the angle
//! between the quaternions).

use std::collections::BTreeMap;

use patient_primitives::dmp::{resample, DmpConfig};
use patient_primitives::library::{segments, DmpLibrary, Segment};
use patient_primitives::PrimitiveError;
use teleop_data::dataset::{Dataset, Trial};
use teleop_protocol::pose::ArmPose;
use teleop_protocol::task::MotionPrimitive;
use teleop_protocol::wire::ARM_COUNT;

use crate::path::ErrorSums;

/// The methods, in report order.
pub const METHODS: [&str; 4] = ["dmp", "dmp_mean_goal", "min_jerk_line", "hold"];

/// Segments shorter than this are left out (frames).
pub const MIN_SEGMENT_FRAMES: usize = 4;

/// Errors per (method, MP), pooled over every fold's test segments.
#[derive(Clone, Debug, Default)]
pub struct PrimitiveResults {
    pub cells: BTreeMap<(&'static str, MotionPrimitive), ErrorSums>,
    pub folds: usize,
    /// Training segments per MP, summed over the folds.
    pub trained_on: BTreeMap<MotionPrimitive, usize>,
}

impl PrimitiveResults {
    /// Every MP of `method` pooled.
    pub fn pooled(&self, method: &str) -> ErrorSums {
        let mut all = ErrorSums::default();
        for ((m, _), e) in &self.cells {
            if *m == method {
                all.merge(e);
            }
        }
        all
    }
}

/// The library learned from the labelled segments of `trials` (indices into `ds.trials`).
pub fn library_for(ds: &Dataset, trials: &[usize], cfg: &DmpConfig) -> Result<DmpLibrary, PrimitiveError> {
    let segments: Vec<Segment> =
        trials.iter().flat_map(|&i| trial_segments(&ds.trials[i]).unwrap_or_default()).collect();
    DmpLibrary::learn(cfg, &segments)
}

/// The labelled segments of a trial (`None` without labels), each marked failed where the
/// trial's outcome labels say its MP failed ([`succeeded`]).
pub fn trial_segments(t: &Trial) -> Option<Vec<Segment>> {
    let labels: Vec<[MotionPrimitive; ARM_COUNT]> = t.labels.as_ref()?.iter().map(|l| l.arm).collect();
    let mut out = segments(&t.kinematics.frames, &labels, t.kinematics.rate_hz, MIN_SEGMENT_FRAMES);
    for s in &mut out {
        s.succeeded = succeeded(t, s);
    }
    Some(out)
}

/// Whether segment `s` of trial `t` succeeded: `false` only if an outcome of the same MP,
/// performed by the segment's arm (a peg's MP: by either), covers the segment's middle frame
/// and says it failed.
pub fn succeeded(t: &Trial, s: &Segment) -> bool {
    use teleop_data::labels::Actor;
    let arms = teleop_data::labels::GrasperArms::default();
    let middle = (s.start + s.poses.len() / 2) as u32;
    !t.outcomes.iter().flatten().any(|o| {
        let arm_ok = match o.label.actor {
            Actor::Grasper(g) => arms.arm(g) == s.arm,
            Actor::Object => true,
        };
        !o.succeeded && o.label.mp == s.mp && arm_ok && (o.start..=o.stop).contains(&middle)
    })
}

/// Runs every LOSO fold (module docs).
pub fn evaluate_primitives(ds: &Dataset, cfg: &DmpConfig) -> Result<PrimitiveResults, PrimitiveError> {
    let per_trial: Vec<Vec<Segment>> = ds.trials.iter().map(|t| trial_segments(t).unwrap_or_default()).collect();
    let mut res = PrimitiveResults::default();
    for fold in ds.loso_folds() {
        let train: Vec<Segment> = fold.train.iter().flat_map(|&i| per_trial[i].iter().cloned()).collect();
        if train.is_empty() {
            continue;
        }
        let lib = DmpLibrary::learn(cfg, &train)?;
        for (mp, n) in &lib.demonstrations {
            *res.trained_on.entry(*mp).or_default() += n;
        }
        for s in fold.test.iter().flat_map(|&i| per_trial[i].iter()) {
            let Some(dmp) = lib.by_mp.get(&s.mp) else { continue };
            let (start, goal) = (s.poses[0], s.poses[s.poses.len() - 1]);
            let n = s.poses.len();
            let made = [
                resample(&dmp.generate(&start, &goal, s.rate_hz, 1e-4), n),
                resample(&dmp.generate(&start, &dmp.mean_goal, s.rate_hz, 1e-4), n),
                min_jerk_line(&start, &goal, n),
                vec![start; n],
            ];
            for (method, path) in METHODS.iter().zip(&made) {
                res.cells.entry((method, s.mp)).or_default().merge(&errors(&s.poses, path));
            }
        }
        res.folds += 1;
    }
    Ok(res)
}

/// A minimum-jerk straight line of `n` poses from `a` to `b`.
fn min_jerk_line(a: &ArmPose, b: &ArmPose, n: usize) -> Vec<ArmPose> {
    (0..n)
        .map(|k| {
            let s = k as f64 / (n.max(2) - 1) as f64;
            a.interpolate(b, teleop_protocol::pose::min_jerk(s))
        })
        .collect()
}

/// Frame-by-frame errors of `made` against `shown` (same length).
pub(crate) fn errors(shown: &[ArmPose], made: &[ArmPose]) -> ErrorSums {
    let mut e = ErrorSums { segments: 1, ..Default::default() };
    for (a, b) in shown.iter().zip(made) {
        e.sq_position_m2 += (a.position_m - b.position_m).norm_squared();
        e.sq_orientation_rad2 += a.orientation.angle_to(&b.orientation).powi(2);
        e.pairs += 1;
    }
    e
}

/// `primitives.csv`: `method,mp,position_rmse_mm,orientation_rmse_rad,segments` (pooled row
/// `all MPs`).
pub fn csv(res: &PrimitiveResults) -> String {
    let mut s = String::from("method,mp,position_rmse_mm,orientation_rmse_rad,segments\n");
    for method in METHODS {
        let rows = res.cells.iter().filter(|((m, _), _)| *m == method).map(|((_, mp), e)| (mp.label(), *e));
        for (label, e) in rows.chain([("all MPs", res.pooled(method))]) {
            s.push_str(&format!(
                "{method},\"{label}\",{:.4},{:.5},{}\n",
                e.position_rmse_mm(),
                e.orientation_rmse_rad(),
                e.segments
            ));
        }
    }
    s
}

/// `primitives.md`: one table, MPs down, methods across.
pub fn markdown(res: &PrimitiveResults, synthetic: bool) -> String {
    let data = if synthetic { "SYNTHETIC data" } else { "real data" };
    let mut md = format!(
        "# The DMP library offline ({data})\n\n{} LOSO folds; every test segment generated whole from its first pose \
         (module docs of `patient_eval::primitives`). Position RMSE mm / orientation RMSE rad.\n\n| MP | segments |",
        res.folds
    );
    for m in METHODS {
        md.push_str(&format!(" {m} |"));
    }
    md.push_str(&format!("\n|---|---|{}\n", "---|".repeat(METHODS.len())));
    let mps: std::collections::BTreeSet<MotionPrimitive> = res.cells.keys().map(|(_, mp)| *mp).collect();
    for mp in mps.iter().map(|m| Some(*m)).chain([None]) {
        let cell = |m: &'static str| match mp {
            Some(mp) => res.cells.get(&(m, mp)).copied().unwrap_or_default(),
            None => res.pooled(m),
        };
        let segs = cell(METHODS[0]).segments;
        md.push_str(&format!("| {} | {segs} |", mp.map_or("all MPs", |m| m.label())));
        for m in METHODS {
            let e = cell(m);
            md.push_str(&format!(" {:.2} / {:.3} |", e.position_rmse_mm(), e.orientation_rmse_rad()));
        }
        md.push('\n');
    }
    md
}

#[cfg(test)]
mod tests {
    use super::*;

    /// On a small SYNTHETIC set the learned library beats no recovery on every MP that
    /// moves, and the straight line where the demonstrations curve (up and over the board).
    #[test]
    fn the_library_beats_holding_and_the_line_where_the_path_curves() {
        let dir = tempfile::tempdir().unwrap();
        teleop_data::synthetic::generate_dataset(dir.path(), 4, 3, 5).unwrap();
        let ds = Dataset::load(dir.path()).unwrap();
        let res = evaluate_primitives(&ds, &DmpConfig::default()).unwrap();
        assert_eq!(res.folds, 3);
        let rmse = |m: &'static str, mp| res.cells[&(m, mp)].position_rmse_mm();
        for mp in [MotionPrimitive::TouchGrasperPeg, MotionPrimitive::UntouchPegPole, MotionPrimitive::TouchPegPole] {
            assert!(rmse("dmp", mp) < 0.7 * rmse("hold", mp), "{mp:?}: {} vs {}", rmse("dmp", mp), rmse("hold", mp));
        }
        let over = MotionPrimitive::TouchPegPole;
        assert!(
            rmse("dmp", over) < rmse("min_jerk_line", over),
            "{} vs {}",
            rmse("dmp", over),
            rmse("min_jerk_line", over)
        );
        assert!(res.pooled("dmp").position_rmse_mm() < res.pooled("dmp_mean_goal").position_rmse_mm());
        let text = csv(&res);
        assert!(text.lines().any(|l| l.starts_with("dmp,\"all MPs\",")), "{text}");
    }
}
