//! The whole primitive library of one training fold, and the choice of model per MP made on
//! validation trials inside that fold (never on its test trials).
//!
//! **Models.** Per MP a Cartesian DMP, a ProMP and a TLFSD model (`patient_primitives`) and a
//! CNMP (`patient_learned::cnmp`, candle), all from the same labelled segments; TLFSD also
//! reads whether each segment succeeded (the data set's outcome labels).
//!
//! **Choice.** The fold's training trials are split once more: the trials of its largest
//! trial number are the validation trials ([`validation_trial`]), the rest train every model;
//! each model generates every validation segment whole ([`generate`]) and is scored as Table
//! III scores it (the paper's DTW-aligned RMSE, [`score`]). The model with the least
//! `position RMSE (mm) + SELECTION_MM_PER_RAD × orientation RMSE (rad)` is chosen for the MP.
//! Then every model is learned again from all the fold's training trials, and the library
//! keeps the choice and the validation scores it was made on.

use std::collections::BTreeMap;
use std::sync::Arc;

use patient_learned::cnmp::{train_cnmp, Cnmp, CnmpConfig};
use patient_primitives::dmp::resample;
use patient_primitives::library::{DmpLibrary, LibraryConfig, Segment};
use patient_primitives::shape::{ModelKind, PathModel, ShapeData};
use patient_primitives::PrimitiveError;
use teleop_data::dataset::Dataset;
use teleop_protocol::pose::ArmPose;
use teleop_protocol::task::MotionPrimitive;

use crate::path::{dtw_path, orientation_error_rad, ErrorSums, DTW_BAND_S};

/// The weight of orientation in the choice: 10 mm per radian (0.1 rad counts as 1 mm).
pub const SELECTION_MM_PER_RAD: f64 = 10.0;

/// What can fail fitting a library.
#[derive(Debug, thiserror::Error)]
pub enum FitError {
    #[error(transparent)]
    Primitive(#[from] PrimitiveError),
    #[error(transparent)]
    Learned(#[from] patient_learned::LearnedError),
    #[error("no labelled segment to learn from (is motion_primitives/ missing?)")]
    NoSegments,
}

/// The constants of every family.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FitConfig {
    pub library: LibraryConfig,
    pub cnmp: CnmpConfig,
    /// Worker threads for the CNMPs (one MP each).
    pub threads: usize,
}

/// A fitted library.
pub struct Fitted {
    /// Every model, the CNMPs attached, the choice and its validation scores.
    pub library: DmpLibrary,
    /// The CNMPs, in MP order (to save them).
    pub cnmp: Vec<Arc<Cnmp>>,
    /// The trial number the choice was validated on (`None`: a single trial number, no
    /// choice; every MP runs its DMP).
    pub validation_trial: Option<u32>,
    pub wall_s: f64,
}

/// The labelled segments of `trials` (indices into `ds.trials`), outcomes applied.
pub fn segments_of(ds: &Dataset, trials: &[usize]) -> Vec<Segment> {
    trials.iter().flat_map(|&i| crate::primitives::trial_segments(&ds.trials[i]).unwrap_or_default()).collect()
}

/// Every model of every MP of `segments` (module docs), the CNMPs attached.
pub fn learn_models(
    segments: &[Segment],
    cfg: &FitConfig,
    progress: &(dyn Fn(&str) + Sync),
) -> Result<(DmpLibrary, Vec<Arc<Cnmp>>), FitError> {
    if segments.is_empty() {
        return Err(FitError::NoSegments);
    }
    let mut lib = DmpLibrary::learn_all(&cfg.library, segments)?;
    let mps: Vec<MotionPrimitive> = lib.by_mp.keys().copied().collect();
    let trained = crate::experiments::parallel(mps.len(), cfg.threads, |i| {
        let mp = mps[i];
        let demos: Vec<(patient_primitives::dmp::Demonstration, bool)> = segments
            .iter()
            .filter(|s| s.mp == mp)
            .map(|s| (patient_primitives::dmp::Demonstration { poses: &s.poses, rate_hz: s.rate_hz }, s.succeeded))
            .collect();
        let data = ShapeData::new(&demos)?;
        let model = train_cnmp(mp, &data, &cfg.cnmp, &mut |_, _| {})?;
        progress(&format!("CNMP {} trained ({} demonstrations)", mp.label(), demos.len()));
        Ok::<_, FitError>(Arc::new(model))
    });
    let mut cnmp = Vec::new();
    for m in trained {
        let m = m?;
        lib.attached.insert((m.mp, ModelKind::Cnmp), Arc::clone(&m) as _);
        cnmp.push(m);
    }
    Ok((lib, cnmp))
}

/// The trial number that validates the choice for a fold training on `trials`: the
/// largest one among them, when there are at least two.
pub fn validation_trial(ds: &Dataset, trials: &[usize]) -> Option<u32> {
    let numbers: std::collections::BTreeSet<u32> = trials.iter().map(|&i| ds.trials[i].trial).collect();
    (numbers.len() >= 2).then(|| numbers.iter().next_back().copied()).flatten()
}

/// A model's whole path for segment `s`: from its first pose to its last, over the MP's
/// learned duration `duration_s` at the segment's rate (its length may differ from the
/// demonstration's; the DTW of [`score`] aligns them, as the paper does).
pub fn generate(model: &dyn PathModel, duration_s: f64, s: &Segment) -> Vec<ArmPose> {
    let frames = ((duration_s * s.rate_hz).round() as usize + 1).max(2);
    model.path(&s.poses[0], &s.poses[s.poses.len() - 1], frames)
}

/// The errors of `made` against the demonstration `shown` (at `rate_hz`): the paper's,
/// after DTW on position with a band of [`DTW_BAND_S`] (at least the length difference), and
/// frame by frame after resampling `made` to `shown`'s length (the course, not the timing).
pub fn score(shown: &[ArmPose], made: &[ArmPose], rate_hz: f64) -> (ErrorSums, ErrorSums) {
    let band = (DTW_BAND_S * rate_hz).round() as usize;
    let pairs =
        dtw_path(shown.len(), made.len(), band, |i, j| (shown[i].position_m - made[j].position_m).norm_squared());
    let mut dtw = ErrorSums { segments: 1, ..Default::default() };
    for (i, j) in pairs {
        dtw.sq_position_m2 += (shown[i].position_m - made[j].position_m).norm_squared();
        dtw.sq_orientation_rad2 += orientation_error_rad(&shown[i].orientation, &made[j].orientation).powi(2);
        dtw.pairs += 1;
    }
    let resampled = if made.len() >= 2 && shown.len() >= 2 {
        crate::primitives::errors(shown, &resample(made, shown.len()))
    } else {
        ErrorSums::default()
    };
    (dtw, resampled)
}

/// The paper's errors of every model of `lib` on `segments`, per MP and model.
pub fn validation_scores(
    lib: &DmpLibrary,
    segments: &[Segment],
) -> BTreeMap<MotionPrimitive, BTreeMap<ModelKind, ErrorSums>> {
    let mut out: BTreeMap<MotionPrimitive, BTreeMap<ModelKind, ErrorSums>> = BTreeMap::new();
    for s in segments {
        let Some(dmp) = lib.by_mp.get(&s.mp) else { continue };
        for kind in ModelKind::ALL {
            let Some(model) = lib.model(s.mp, kind) else { continue };
            let (dtw, _) = score(&s.poses, &generate(model, dmp.duration_s, s), s.rate_hz);
            out.entry(s.mp).or_default().entry(kind).or_default().merge(&dtw);
        }
    }
    out
}

/// The model with the least selection score (module docs) per MP.
pub fn choose(
    scores: &BTreeMap<MotionPrimitive, BTreeMap<ModelKind, ErrorSums>>,
) -> BTreeMap<MotionPrimitive, ModelKind> {
    let cost = |e: &ErrorSums| e.position_rmse_mm() + SELECTION_MM_PER_RAD * e.orientation_rmse_rad();
    scores
        .iter()
        .filter_map(|(mp, by)| {
            by.iter()
                .filter(|(_, e)| cost(e).is_finite())
                .min_by(|a, b| cost(a.1).total_cmp(&cost(b.1)))
                .map(|(k, _)| (*mp, *k))
        })
        .collect()
}

/// The library of a fold training on `trials` (module docs).
pub fn fit(
    ds: &Dataset,
    trials: &[usize],
    cfg: &FitConfig,
    progress: &(dyn Fn(&str) + Sync),
) -> Result<Fitted, FitError> {
    let wall = std::time::Instant::now();
    let validation = validation_trial(ds, trials);
    let mut chosen = BTreeMap::new();
    let mut scores = BTreeMap::new();
    if let Some(v) = validation {
        let (inner, held): (Vec<usize>, Vec<usize>) = trials.iter().partition(|&&i| ds.trials[i].trial != v);
        progress(&format!("choosing on trial number {v}: {} trials train, {} validate", inner.len(), held.len()));
        let (lib, _) = learn_models(&segments_of(ds, &inner), cfg, progress)?;
        scores = validation_scores(&lib, &segments_of(ds, &held));
        chosen = choose(&scores);
    }
    progress("learning every model on the whole fold");
    let (mut library, cnmp) = learn_models(&segments_of(ds, trials), cfg, progress)?;
    library.selected = chosen;
    library.validation = scores
        .iter()
        .map(|(mp, by)| (*mp, by.iter().map(|(k, e)| (*k, [e.position_rmse_mm(), e.orientation_rmse_rad()])).collect()))
        .collect();
    Ok(Fitted { library, cnmp, validation_trial: validation, wall_s: wall.elapsed().as_secs_f64() })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// On a small SYNTHETIC set: every MP gets all four models and a choice made on the
    /// validation trial number, and the chosen model generates the held-out segments at
    /// least as well as the validation said it would be ranked (it is the best or near it).
    #[test]
    fn a_fold_gets_every_model_and_a_choice_from_its_validation_trials() {
        let dir = tempfile::tempdir().unwrap();
        teleop_data::synthetic::generate_dataset(dir.path(), 3, 3, 5).unwrap();
        let ds = Dataset::load(dir.path()).unwrap();
        let fold = &ds.loso_folds()[0];
        let cfg = FitConfig { cnmp: CnmpConfig { steps: 60, ..Default::default() }, threads: 2, ..Default::default() };
        let f = fit(&ds, &fold.train, &cfg, &|_| {}).unwrap();
        assert_eq!(f.validation_trial, Some(3));
        let mps = f.library.by_mp.len();
        assert!(mps >= 5, "{mps} MPs");
        for mp in f.library.by_mp.keys() {
            for kind in ModelKind::ALL {
                assert!(f.library.model(*mp, kind).is_some(), "{mp:?} has no {kind:?}");
            }
            let chosen = f.library.chosen(*mp);
            let v = &f.library.validation[mp];
            let cost = |k: &ModelKind| v[k][0] + SELECTION_MM_PER_RAD * v[k][1];
            assert!(v.keys().all(|k| cost(&chosen) <= cost(k)), "{mp:?}: {chosen:?} is not the least of {v:?}");
        }
        assert_eq!(f.cnmp.len(), mps);
    }
}
