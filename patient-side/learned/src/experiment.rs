//! The recognizer over a data set's leave-one-super-trial-out folds (the harness's folds:
//! fold `k` holds out trial number `k` of every subject).
//!
//! Per fold the training trials are split by subject: every fourth subject in name order
//! (S04, S08 of eight) is the validation split that stops training early, the others train.
//! The held-out trials are never seen until the fold's model labels them. Pooled numbers are
//! over every test frame of every fold; the spread is the standard deviation over folds.

use serde::Serialize;
use teleop_data::dataset::{Dataset, Fold};

use crate::metrics::Confusion;
use crate::recognizer::{Recognizer, RecognizerConfig};
use crate::train::{recognize_trial, train_recognizer, EpochRecord, Progress, TrainConfig};
use crate::windows::{trial_features, TrialFeatures};
use crate::{LearnedError, Result};

/// The training trials of `fold` split into (train, validation) by subject (module docs).
pub fn split_by_subject(features: &[TrialFeatures], train: &[usize]) -> (Vec<TrialFeatures>, Vec<TrialFeatures>) {
    split_items_by_subject(features, |f| &f.subject, train)
}

/// [`split_by_subject`] for any per-trial item with a subject.
pub fn split_items_by_subject<T: Clone>(
    items: &[T],
    subject: impl Fn(&T) -> &str,
    train: &[usize],
) -> (Vec<T>, Vec<T>) {
    let mut subjects: Vec<&str> = train.iter().map(|&i| subject(&items[i])).collect();
    subjects.sort_unstable();
    subjects.dedup();
    let validation: Vec<&str> = subjects.iter().copied().skip(3).step_by(4).collect();
    let (mut tr, mut va) = (Vec::new(), Vec::new());
    for &i in train {
        if validation.contains(&subject(&items[i])) {
            va.push(items[i].clone());
        } else {
            tr.push(items[i].clone());
        }
    }
    if va.is_empty() {
        // Fewer than four subjects: the last training trial validates.
        if let Some(last) = tr.pop() {
            va.push(last);
        }
    }
    (tr, va)
}

/// One fold's outcome.
#[derive(Clone, Debug, Serialize)]
pub struct FoldRecognition {
    pub held_out_trial: u32,
    pub train_trials: usize,
    pub validation_trials: usize,
    pub test_trials: usize,
    pub frames: u64,
    pub accuracy: f64,
    pub macro_f1: f64,
    pub edit_score: f64,
    pub epochs: usize,
    pub history: Vec<EpochRecord>,
    pub confusion: Confusion,
}

/// Trains the recognizer of `fold` and scores it on the fold's test trials.
pub fn run_fold(
    features: &[TrialFeatures],
    fold: &Fold,
    cfg: &RecognizerConfig,
    tc: &TrainConfig,
    progress: &mut dyn FnMut(&Progress),
) -> Result<(Recognizer, FoldRecognition)> {
    let (train, validation) = split_by_subject(features, &fold.train);
    let (model, history) = train_recognizer(&train, &validation, cfg, tc, progress)?;
    let mut out = score_fold(&model, features, fold)?;
    (out.train_trials, out.validation_trials, out.epochs) = (train.len(), validation.len(), history.len());
    out.history = history;
    Ok((model, out))
}

/// Scores `model` on the test trials of `fold` (a shipped or saved model of that fold: its
/// training numbers are then not known here, and are 0).
pub fn score_fold(model: &Recognizer, features: &[TrialFeatures], fold: &Fold) -> Result<FoldRecognition> {
    let mut confusion = Confusion::new();
    let mut edits = Vec::new();
    for &t in &fold.test {
        let r = recognize_trial(model, &features[t], 256)?;
        confusion.merge(&r.confusion());
        edits.push(r.edit_score());
    }
    Ok(FoldRecognition {
        held_out_trial: fold.held_out_trial,
        train_trials: 0,
        validation_trials: 0,
        test_trials: fold.test.len(),
        frames: confusion.total(),
        accuracy: confusion.accuracy(),
        macro_f1: confusion.macro_f1(),
        edit_score: edits.iter().sum::<f64>() / edits.len().max(1) as f64,
        epochs: 0,
        history: Vec::new(),
        confusion,
    })
}

/// Every fold's outcome and the pooled numbers (`recognition.json`).
#[derive(Clone, Debug, Serialize)]
pub struct RecognitionReport {
    /// Frame accuracy over every test frame of every fold.
    pub accuracy: f64,
    pub accuracy_std_over_folds: f64,
    pub macro_f1: f64,
    pub edit_score: f64,
    pub frames: u64,
    pub folds: Vec<FoldRecognition>,
}

impl RecognitionReport {
    pub fn new(folds: Vec<FoldRecognition>) -> Self {
        let mut pooled = Confusion::new();
        for f in &folds {
            pooled.merge(&f.confusion);
        }
        let n = folds.len().max(1) as f64;
        let mean = folds.iter().map(|f| f.accuracy).sum::<f64>() / n;
        let var = folds.iter().map(|f| (f.accuracy - mean).powi(2)).sum::<f64>() / n;
        Self {
            accuracy: pooled.accuracy(),
            accuracy_std_over_folds: var.sqrt(),
            macro_f1: pooled.macro_f1(),
            edit_score: folds.iter().map(|f| f.edit_score).sum::<f64>() / n,
            frames: pooled.total(),
            folds,
        }
    }
}

/// The features of every trial of `ds`; an error if none is labelled.
pub fn dataset_features(ds: &Dataset) -> Result<Vec<TrialFeatures>> {
    if ds.trials.iter().all(|t| t.labels.is_none()) {
        return Err(LearnedError::Data("the data set has no motion-primitive labels to train or score on".into()));
    }
    Ok(ds.trials.iter().map(trial_features).collect())
}
