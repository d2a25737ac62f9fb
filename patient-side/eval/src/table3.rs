//! Table III (paper V-C): every model of the primitive library per MP, beside the Kalman
//! filter and the Transformer, on whole-MP trajectories of the LOSO test trials.
//!
//! Per fold, every labelled test segment is generated whole:
//! - `dmp`, `promp`, `cnmp`, `tlfsd`: the fold's model for the MP, from the segment's first
//!   pose to its last (the goal the task model gives live), over the MP's learned duration
//!   ([`crate::library_fit::generate`]);
//! - `selected`: the model the fold's library chose for the MP on its validation trials
//!   ([`crate::library_fit`]), i.e. the library as the planner runs it;
//! - `kalman`: the Kalman filter of Fig. 7 (`[predictor.kalman]`) fed the trial's frame
//!   deltas up to the segment's start (one command per frame, the paper protocol), then
//!   predicting every command to the segment's end; its open-loop acceleration decay tuned
//!   per fold on the same validation trials as the library's choice ([`tune_kalman`], with its
//!   process noise), since the short-term default (0.99 per packet) is made for gaps of
//!   a few packets, not whole MPs;
//! - `transformer`: the fold's MP-conditioned predictor, its window the second before the
//!   segment (the first frame repeated where the trial is younger), rolled out on its own
//!   predictions a horizon at a time ("beyond which roll-out on the past predictions of model
//!   are used"). Its MPs come from the fold's recognizer, as live: run on the trial's frames
//!   up to the segment's start, then on the predicted frames, each frame given the MP of the
//!   window that ended a frame before (Idle until the recognizer's window is full);
//! - `transformer_oracle_mp`: the same with the data set's labels up to the start, then the
//!   segment's MP for its arm and the other arm's MP at the start held (perfect labels, and
//!   the MP ahead known: an ablation).
//!
//! Errors: the paper's (RMSE after DTW on position, [`crate::library_fit::score`]) in the
//! columns other tools read, and the frame-by-frame RMSE after resampling to the
//! demonstration's length beside them (`_resampled`), pooled over every segment of every
//! fold. Kalman and Transformer know no goal and predict as many frames as the demonstration
//! has; the four models know the goal and their MP's learned duration.

use std::collections::BTreeMap;
use std::sync::Arc;

use patient_learned::predictor::{Predictor, WindowInput};
use patient_primitives::library::{DmpLibrary, Segment};
use patient_primitives::shape::ModelKind;
use patient_stack::config::PredictorConfig;
use patient_stack::registry;
use teleop_data::dataset::{Dataset, TrainingTrials, Trial};
use teleop_protocol::pose::{ArmPose, BimanualDelta};
use teleop_protocol::task::MotionPrimitive;
use teleop_protocol::wire::ARM_COUNT;

use crate::grid::{search, Axis, GridOutcome};
use crate::horizon_feed::RecognizerSource;
use crate::library_fit::{generate, score};
use crate::path::ErrorSums;
use crate::predictor_tuning::with_values;

/// The methods, in report order.
pub const METHODS: [&str; 8] =
    ["dmp", "promp", "cnmp", "tlfsd", "selected", "kalman", "transformer", "transformer_oracle_mp"];

/// What to run.
pub struct Table3Plan {
    /// Each fold's library, by held-out trial number.
    pub libraries: BTreeMap<u32, Arc<DmpLibrary>>,
    /// Each fold's predictor, by held-out trial number (a fold without one has no
    /// `transformer` rows).
    pub predictors: BTreeMap<u32, Arc<Predictor>>,
    /// Each fold's recognizer, by held-out trial number: the `transformer` row's MPs (a fold
    /// without one runs only `transformer_oracle_mp`).
    pub recognizers: BTreeMap<u32, RecognizerSource>,
    pub predictor: PredictorConfig,
    /// Each fold's Kalman configuration, by held-out trial number ([`tune_kalman`]; a fold
    /// without one runs `predictor`'s).
    pub kalman: BTreeMap<u32, PredictorConfig>,
    pub threads: usize,
}

/// The Kalman configuration of the fold training on `train`: `base` with the constants of the
/// Kalman kind's tuning group (`registry::KALMAN.tuning`: process noise and open-loop
/// acceleration decay) whose whole-MP paths have the least position RMSE (after DTW) on the
/// validation trials ([`crate::library_fit::validation_trial`]), searched by the widening grid of
/// [`crate::grid`]; `base` itself without validation trials. The short-term defaults are made for
/// gaps of a few packets, not whole MPs.
pub fn tune_kalman(
    ds: &Dataset,
    train: &TrainingTrials,
    base: &PredictorConfig,
) -> (PredictorConfig, Option<GridOutcome>) {
    let Some(v) = crate::library_fit::validation_trial(ds, train) else { return (base.clone(), None) };
    let held: Vec<usize> = train.iter().copied().filter(|&i| ds.trials[i].trial == v).collect();
    let Some(group) = registry::KALMAN.tuning.first() else { return (base.clone(), None) };
    let with = |values: &[f64]| with_values(base, group, values);
    let rmse = |cfg: &PredictorConfig| {
        let mut e = ErrorSums::default();
        for &i in &held {
            for s in crate::primitives::trial_segments(&ds.trials[i]).unwrap_or_default() {
                e.merge(&score(&s.poses, &kalman_path(&ds.trials[i], &s, cfg), s.rate_hz).0);
            }
        }
        e.position_rmse_mm()
    };
    let axes = group.iter().map(|t| Axis::new(t.name, t.grid, t.scale)).collect();
    let outcome = search(axes, |batch| batch.iter().map(|v| rmse(&with(v))).collect());
    (with(&outcome.best), Some(outcome))
}

/// Both error kinds of one cell.
#[derive(Clone, Copy, Debug, Default)]
pub struct Table3Cell {
    pub dtw: ErrorSums,
    pub resampled: ErrorSums,
}

impl Table3Cell {
    fn add(&mut self, (dtw, resampled): (ErrorSums, ErrorSums)) {
        self.dtw.merge(&dtw);
        self.resampled.merge(&resampled);
    }
}

/// Errors per (method, MP).
#[derive(Clone, Debug, Default)]
pub struct Table3Results {
    pub cells: BTreeMap<(&'static str, MotionPrimitive), Table3Cell>,
    /// The model each fold chose per MP: (held-out trial, MP) → model.
    pub chosen: BTreeMap<(u32, MotionPrimitive), ModelKind>,
    /// Each fold's Kalman `(process noise, open-loop acceleration decay)`.
    pub kalman_constants: BTreeMap<u32, (f64, f64)>,
    pub folds: usize,
    pub wall_s: f64,
}

impl Table3Results {
    pub fn cell(&self, method: &str, mp: Option<MotionPrimitive>) -> Table3Cell {
        let mut c = Table3Cell::default();
        for ((m, p), e) in &self.cells {
            if *m == method && mp.is_none_or(|x| x == *p) {
                c.dtw.merge(&e.dtw);
                c.resampled.merge(&e.resampled);
            }
        }
        c
    }

    pub fn mps(&self) -> Vec<MotionPrimitive> {
        let set: std::collections::BTreeSet<MotionPrimitive> = self.cells.keys().map(|(_, mp)| *mp).collect();
        set.into_iter().collect()
    }

    /// Per MP, the best of the four models on the test folds over Kalman's position RMSE,
    /// averaged over MPs (the goal; the paper's Touch: 1.67 / 5.92), and the same for
    /// the validation-chosen `selected` row.
    pub fn ratios_to_kalman(&self) -> (f64, f64) {
        let mps = self.mps();
        let pos = |m: &str, mp| self.cell(m, Some(mp)).dtw.position_rmse_mm();
        let (mut best, mut chosen) = (0.0, 0.0);
        for &mp in &mps {
            let k = pos("kalman", mp);
            let b = ["dmp", "promp", "cnmp", "tlfsd"].iter().map(|m| pos(m, mp)).fold(f64::INFINITY, f64::min);
            best += b / k;
            chosen += pos("selected", mp) / k;
        }
        let n = mps.len().max(1) as f64;
        (best / n, chosen / n)
    }
}

/// Every test segment of every fold (module docs).
pub fn evaluate(ds: &Dataset, plan: &Table3Plan, progress: &(dyn Fn(usize, usize) + Sync)) -> Table3Results {
    let wall = std::time::Instant::now();
    let jobs: Vec<(u32, usize)> = ds
        .loso_folds()
        .iter()
        .filter(|f| plan.libraries.contains_key(&f.held_out_trial))
        .flat_map(|f| f.test.iter().map(move |&t| (f.held_out_trial, t)))
        .collect();
    let done = std::sync::atomic::AtomicUsize::new(0);
    let per_trial = crate::experiments::parallel(jobs.len(), plan.threads, |j| {
        let (fold, t) = jobs[j];
        let kalman = plan.kalman.get(&fold).unwrap_or(&plan.predictor);
        let learned = plan.predictors.get(&fold).map(|p| (p, plan.recognizers.get(&fold)));
        let out = trial_cells(&ds.trials[t], &plan.libraries[&fold], learned, kalman);
        progress(done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1, jobs.len());
        out
    });
    let mut res = Table3Results::default();
    for cells in per_trial {
        for (key, c) in cells {
            res.cells.entry(key).or_default().add((c.dtw, c.resampled));
        }
    }
    for (fold, lib) in &plan.libraries {
        for mp in lib.by_mp.keys() {
            res.chosen.insert((*fold, *mp), lib.chosen(*mp));
        }
    }
    res.kalman_constants = plan
        .libraries
        .keys()
        .map(|k| {
            let c = &plan.kalman.get(k).unwrap_or(&plan.predictor).kalman;
            (*k, (c.process_noise, c.open_loop_acceleration_decay))
        })
        .collect();
    res.folds = plan.libraries.len();
    res.wall_s = wall.elapsed().as_secs_f64();
    res
}

/// Every method on every segment of one test trial.
fn trial_cells(
    trial: &Trial,
    lib: &DmpLibrary,
    learned: Option<(&Arc<Predictor>, Option<&RecognizerSource>)>,
    kalman: &PredictorConfig,
) -> BTreeMap<(&'static str, MotionPrimitive), Table3Cell> {
    let mut out: BTreeMap<(&'static str, MotionPrimitive), Table3Cell> = BTreeMap::new();
    for s in crate::primitives::trial_segments(trial).unwrap_or_default() {
        let Some(dmp) = lib.by_mp.get(&s.mp) else { continue };
        for (name, kind) in ["dmp", "promp", "cnmp", "tlfsd"].into_iter().zip(ModelKind::ALL) {
            let Some(model) = lib.model(s.mp, kind) else { continue };
            let scored = score(&s.poses, &generate(model, dmp.duration_s, &s), s.rate_hz);
            out.entry((name, s.mp)).or_default().add(scored);
            if lib.chosen(s.mp) == kind {
                out.entry(("selected", s.mp)).or_default().add(scored);
            }
        }
        out.entry(("kalman", s.mp)).or_default().add(score(&s.poses, &kalman_path(trial, &s, kalman), s.rate_hz));
        let Some((p, recognizer)) = learned else { continue };
        let mut rows = vec![("transformer_oracle_mp", None)];
        if let Some(r) = recognizer {
            rows.push(("transformer", Some(r)));
        }
        for (name, recognizer) in rows {
            if let Some(path) = transformer_path(p, recognizer, trial, &s) {
                out.entry((name, s.mp)).or_default().add(score(&s.poses, &path, s.rate_hz));
            }
        }
    }
    out
}

/// The Kalman filter's path for segment `s` (module docs).
pub fn kalman_path(trial: &Trial, s: &Segment, cfg: &PredictorConfig) -> Vec<ArmPose> {
    let frames = &trial.kinematics.frames;
    let delta = |a: &[ArmPose; ARM_COUNT], b: &[ArmPose; ARM_COUNT]| {
        let mut d = BimanualDelta::zero();
        for arm in 0..ARM_COUNT {
            d.arms[arm] = a[arm].delta_to(&b[arm]);
        }
        d
    };
    let mut p = (registry::KALMAN.build)(cfg);
    for k in 1..=s.start {
        p.observe(k as u64, &delta(&frames[k - 1], &frames[k]));
    }
    let mut pose = frames[s.start][s.arm];
    let mut out = Vec::with_capacity(s.poses.len());
    out.push(pose);
    for k in s.start + 1..s.start + s.poses.len() {
        let d = p.predict(k as u64).unwrap_or_else(|_| BimanualDelta::zero());
        pose = pose.apply(&d.arms[s.arm]);
        out.push(pose);
    }
    out
}

/// The Transformer's path for segment `s` (module docs), its MPs from `recognizer` or, with
/// none, the trial's labels; `None` if inference fails or the trial has no labels.
pub fn transformer_path(
    p: &Predictor,
    recognizer: Option<&RecognizerSource>,
    trial: &Trial,
    s: &Segment,
) -> Option<Vec<ArmPose>> {
    let (w, frames) = (p.cfg.window, &trial.kinematics.frames);
    let labels = trial.labels.as_ref()?;
    let at = |k: isize| k.clamp(0, frames.len() as isize - 1) as usize;
    let first = s.start as isize + 1 - w as isize;
    let mut poses: Vec<[ArmPose; ARM_COUNT]> = (0..w).map(|i| frames[at(first + i as isize)]).collect();
    let mut online = recognizer.map(|r| r.online());
    let (mut mps, mut ahead): (Vec<[MotionPrimitive; ARM_COUNT]>, _) = match online.as_mut() {
        None => {
            let label = |k: usize| labels.get(k).map_or([MotionPrimitive::Idle; ARM_COUNT], |l| l.arm);
            let mut ahead = label(s.start);
            ahead[s.arm] = s.mp;
            ((0..w).map(|i| label(at(first + i as isize))).collect(), ahead)
        }
        Some(r) => {
            let known = recognized_before(r, frames, s.start, w);
            let ahead = recognize(r, frames[s.start], known[s.start]);
            ((0..w).map(|i| known[at(first + i as isize)]).collect(), ahead)
        }
    };
    let mut out = vec![frames[s.start][s.arm]];
    while out.len() < s.poses.len() {
        let input = WindowInput { poses: &poses, mp: p.cfg.use_mp.then_some(mps.as_slice()) };
        let future = p.predict(&input).ok()?;
        for f in future {
            if out.len() >= s.poses.len() {
                break;
            }
            out.push(f[s.arm]);
            poses.remove(0);
            poses.push(f);
            mps.remove(0);
            mps.push(ahead);
            if let Some(r) = online.as_mut() {
                ahead = recognize(r, f, ahead);
            }
        }
    }
    Some(out)
}

/// The recognizer's MP of frames `0..=last` as live: frame `k` is given what the window
/// ending at frame `k − 1` recognized (Idle before the window is full). The trial's frames
/// before `last` are pushed, `last` itself is not; only those the last `seen` frames' MPs
/// depend on (the recognizer's window before them), the earlier ones stay Idle.
fn recognized_before(
    r: &mut patient_learned::live::OnlineRecognizer,
    frames: &[[ArmPose; ARM_COUNT]],
    last: usize,
    seen: usize,
) -> Vec<[MotionPrimitive; ARM_COUNT]> {
    let mut known = vec![[MotionPrimitive::Idle; ARM_COUNT]; last + 1];
    let from = last.saturating_sub(seen + r.window_frames());
    for k in from..last {
        known[k + 1] = recognize(r, frames[k], known[k]);
    }
    known
}

/// Pushes `frame` and returns what the recognizer gives after it (`before` until its window
/// is full or if inference fails).
fn recognize(
    r: &mut patient_learned::live::OnlineRecognizer,
    frame: [ArmPose; ARM_COUNT],
    before: [MotionPrimitive; ARM_COUNT],
) -> [MotionPrimitive; ARM_COUNT] {
    match r.push(0, frame) {
        Ok(Some(out)) => out.arms.map(|a| a.mp),
        Ok(None) => before,
        Err(e) => {
            tracing::warn!(error = %e, "the recognizer failed on a window: the MP before it is kept");
            before
        }
    }
}

/// `table3.csv`: `method,mp,position_rmse_mm,orientation_rmse_rad,position_rmse_resampled_mm,
/// orientation_rmse_resampled_rad,segments` (pooled row `all MPs`).
pub fn csv(res: &Table3Results) -> String {
    let mut s = String::from(
        "method,mp,position_rmse_mm,orientation_rmse_rad,position_rmse_resampled_mm,orientation_rmse_resampled_rad,segments\n",
    );
    for method in METHODS {
        if res.cell(method, None).dtw.segments == 0 {
            continue;
        }
        let rows = res.mps().into_iter().map(|mp| (mp.label(), res.cell(method, Some(mp))));
        for (label, c) in rows.chain([("all MPs", res.cell(method, None))]) {
            s.push_str(&format!(
                "{method},\"{label}\",{:.4},{:.5},{:.4},{:.5},{}\n",
                c.dtw.position_rmse_mm(),
                c.dtw.orientation_rmse_rad(),
                c.resampled.position_rmse_mm(),
                c.resampled.orientation_rmse_rad(),
                c.dtw.segments
            ));
        }
    }
    s
}

/// The paper's Table III (DESK), position mm / orientation rad, in our MP order: Touch(G,P),
/// Grasp, Untouch(P,Pole), Release, Touch(P,Pole), Untouch(G,P).
const PAPER: [(&str, [(f64, f64); 6]); 6] = [
    ("cnmp", [(2.11, 0.34), (0.09, 0.018), (1.89, 0.07), (0.14, 0.006), (2.65, 0.32), (0.87, 0.031)]),
    ("dmp", [(1.67, 0.11), (0.17, 0.009), (1.5, 0.03), (0.29, 0.013), (1.38, 0.1), (1.3, 0.025)]),
    ("promp", [(1.84, 0.2), (0.16, 0.013), (1.46, 0.03), (0.22, 0.016), (1.77, 0.24), (1.09, 0.03)]),
    ("tlfsd", [(2.09, 0.27), (0.13, 0.031), (1.15, 0.04), (0.15, 0.014), (1.95, 0.27), (0.92, 0.036)]),
    ("kalman", [(5.92, 0.021), (1.3, 0.14), (2.23, 0.07), (1.27, 0.061), (5.02, 0.35), (4.42, 0.04)]),
    ("transformer", [(3.83, 0.17), (0.95, 0.12), (1.51, 0.08), (0.51, 0.041), (3.34, 0.33), (3.47, 0.05)]),
];

/// The paper's MPs in its column order (Tables III and IV), as ours are named.
pub(crate) const PAPER_MPS: [MotionPrimitive; 6] = [
    MotionPrimitive::TouchGrasperPeg,
    MotionPrimitive::GraspGrasperPeg,
    MotionPrimitive::UntouchPegPole,
    MotionPrimitive::ReleaseGrasperPeg,
    MotionPrimitive::TouchPegPole,
    MotionPrimitive::UntouchGrasperPeg,
];

/// A table of the paper's numbers: MPs down ([`PAPER_MPS`]), `rows`' methods across,
/// position mm / orientation rad.
pub(crate) fn paper_table(rows: &[(&str, [(f64, f64); 6])]) -> String {
    let mut md = String::from("| MP |");
    for (m, _) in rows {
        md.push_str(&format!(" {m} |"));
    }
    md.push_str(&format!("\n|---|{}\n", "---|".repeat(rows.len())));
    for (i, mp) in PAPER_MPS.iter().enumerate() {
        md.push_str(&format!("| {} |", mp.label()));
        for (_, v) in rows {
            md.push_str(&format!(" {:.2} / {:.3} |", v[i].0, v[i].1));
        }
        md.push('\n');
    }
    md
}

/// `table3.md`: ours (both error kinds), the choice per fold, the goal, the paper's.
pub fn markdown(res: &Table3Results, synthetic: bool) -> String {
    let data = if synthetic { "SYNTHETIC data" } else { "real data" };
    let mut md = format!(
        "# Table III: the primitive library on whole MPs ({data})\n\n{} LOSO folds; every test segment generated whole \
         (module docs of `patient_eval::table3`). Position RMSE mm / orientation RMSE rad after DTW (the paper's metric); \
         in brackets the position RMSE after resampling to the demonstration's length. Evaluated in {:.0} s.\n\n",
        res.folds, res.wall_s
    );
    md.push_str(&table(res, |c| {
        format!(
            "{:.2} / {:.3} ({:.2})",
            c.dtw.position_rmse_mm(),
            c.dtw.orientation_rmse_rad(),
            c.resampled.position_rmse_mm()
        )
    }));
    let (best, chosen) = res.ratios_to_kalman();
    md.push_str(&format!(
        "\nGoal (issue 16): the best model over Kalman, position, averaged over MPs ≤ 0.30: **{best:.2}** for the best \
         of the four on the test folds, **{chosen:.2}** for the model each fold chose on its validation trials \
         (`selected`).\n\nThe Kalman filter's process noise and open-loop acceleration decay per packet, tuned per \
         fold on its validation trials (`table3::tune_kalman`): {:?} (fold: (process noise, decay)).\n\nThe choice \
         per MP (folds choosing each model):\n\n",
        res.kalman_constants
    ));
    for mp in res.mps() {
        let mut counts: BTreeMap<&str, usize> = BTreeMap::new();
        for ((_, m), k) in &res.chosen {
            if *m == mp {
                *counts.entry(k.name()).or_default() += 1;
            }
        }
        let list: Vec<String> = counts.iter().map(|(k, n)| format!("{k} {n}")).collect();
        md.push_str(&format!("- {}: {}\n", mp.label(), list.join(", ")));
    }
    md.push_str("\nThe paper's Table III (DESK, real surgeons), position mm / orientation rad:\n\n");
    md.push_str(&paper_table(&PAPER));
    md
}

/// MPs down, the methods that ran across.
fn table(res: &Table3Results, cell: impl Fn(&Table3Cell) -> String) -> String {
    let methods: Vec<&str> = METHODS.into_iter().filter(|m| res.cell(m, None).dtw.segments > 0).collect();
    let mut md = String::from("| MP | segments |");
    for m in &methods {
        md.push_str(&format!(" {m} |"));
    }
    md.push_str(&format!("\n|---|---|{}\n", "---|".repeat(methods.len())));
    for mp in res.mps().into_iter().map(Some).chain([None]) {
        let segs = res.cell("dmp", mp).dtw.segments;
        md.push_str(&format!("| {} | {segs} |", mp.map_or("all MPs", |m| m.label())));
        for m in &methods {
            md.push_str(&format!(" {} |", cell(&res.cell(m, mp))));
        }
        md.push('\n');
    }
    md
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::horizon_feed::tests::{pose, tiny_recognizer};
    use patient_primitives::library::LibraryConfig;

    /// Frame `k` gets what the window ending at frame `k − 1` recognized, Idle before the
    /// window is full; only the frames the last `seen` need are pushed.
    #[test]
    fn each_frame_gets_the_mp_recognized_up_to_the_frame_before() {
        let frames: Vec<[ArmPose; ARM_COUNT]> = (0..=20).map(pose).collect();
        let src = RecognizerSource::new(tiny_recognizer(), 0, "tiny".into()).unwrap();
        let (mut r, mut reference) = (src.online(), src.online());
        let known = recognized_before(&mut r, &frames, 20, 3);
        // Pushed from frame 20 − 3 − 4 = 13: the first full window ends at 16, given to 17.
        let expected: Vec<_> =
            (13..20).filter_map(|k| reference.push(0, frames[k]).unwrap()).map(|o| o.arms.map(|a| a.mp)).collect();
        assert_eq!(expected.len(), 4);
        assert_eq!(known[17..], expected[..]);
        assert!(known[..17].iter().all(|m| *m == [MotionPrimitive::Idle; ARM_COUNT]));
        assert_eq!(r.counters.window.frames, 7);
    }

    /// On a small SYNTHETIC set, with each fold's DMP, ProMP and TLFSD (no CNMP, no
    /// Transformer: the rows that did not run are left out): the models that know the goal
    /// beat the Kalman filter on the long reaches, and `selected` is the chosen model's row.
    #[test]
    fn the_library_models_beat_the_kalman_filter_on_whole_reaches() {
        let dir = tempfile::tempdir().unwrap();
        teleop_data::synthetic::generate_dataset(dir.path(), 3, 3, 5).unwrap();
        let ds = Dataset::load(dir.path()).unwrap();
        let mut libraries = BTreeMap::new();
        for fold in ds.loso_folds() {
            let segs = crate::library_fit::segments_of(&ds, &fold.train);
            let mut lib = DmpLibrary::learn_all(&LibraryConfig::default(), &segs).unwrap();
            for mp in lib.by_mp.keys().copied().collect::<Vec<_>>() {
                lib.selected.insert(mp, ModelKind::Promp);
            }
            libraries.insert(fold.held_out_trial, Arc::new(lib));
        }
        let base = PredictorConfig::default();
        // The first fold's Kalman tuned on its validation trials (the search is dear in a debug
        // build), the others as configured.
        let folds = ds.loso_folds();
        let (tuned, outcome) = tune_kalman(&ds, &folds[0].train, &base);
        let outcome = outcome.expect("the fold has validation trials");
        assert!(outcome.candidates >= 48 && outcome.objective.is_finite(), "{outcome:?}");
        let kalman = BTreeMap::from([(folds[0].held_out_trial, tuned)]);
        let plan = Table3Plan {
            libraries,
            predictors: BTreeMap::new(),
            recognizers: BTreeMap::new(),
            predictor: base,
            kalman,
            threads: 2,
        };
        let res = evaluate(&ds, &plan, &|_, _| {});
        assert_eq!(res.folds, 3);
        let pos = |m: &str, mp| res.cell(m, Some(mp)).dtw.position_rmse_mm();
        for mp in [MotionPrimitive::TouchGrasperPeg, MotionPrimitive::TouchPegPole] {
            for m in ["dmp", "promp", "tlfsd"] {
                assert!(pos(m, mp) < pos("kalman", mp), "{m} {mp:?}: {} vs kalman {}", pos(m, mp), pos("kalman", mp));
            }
        }
        assert_eq!(res.cell("selected", None).dtw, res.cell("promp", None).dtw);
        let text = csv(&res);
        assert!(text.starts_with("method,mp,position_rmse_mm,orientation_rmse_rad,"), "{text}");
        assert!(text.contains("kalman,\"all MPs\"") && !text.contains("transformer,"), "{text}");
        let (best, _) = res.ratios_to_kalman();
        assert!(best < 1.0, "{best}");
    }
}
