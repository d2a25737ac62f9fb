//! `patient-side train recognizer` and `patient-side eval recognition`: the learned models'
//! command lines. Both fix candle's thread count (`--threads`, recorded in each model's
//! header) so that a seed gives the same weights again.

use std::path::{Path, PathBuf};

use anyhow::{anyhow, Context, Result};
use patient_learned::experiment::{
    dataset_features, run_fold, score_fold, split_by_subject, FoldRecognition, RecognitionReport,
};
use patient_learned::predictor::Predictor;
use patient_learned::recognizer::Recognizer;
use patient_learned::recognizer::RecognizerConfig;
use patient_learned::shipped;
use patient_learned::train::{train_recognizer, EpochRecord, TrainConfig};
use patient_learned::windows::TrialFeatures;
use patient_stack::registry;
use serde::Serialize;
use serde_json::json;
use teleop_data::dataset::{Dataset, Fold};

use crate::offline::{
    fix_threads, fold_name, frame_rate_hz, git_revision, loso_fold, progress_bar, tick, training_record, TrainArgs,
};

/// `<stem>_curve.csv` and `<stem>_curve.png`.
fn write_curve(stem: &Path, title: &str, history: &[EpochRecord]) -> Result<()> {
    let mut csv = String::from("epoch,train_loss,validation_loss,validation_accuracy\n");
    for r in history {
        csv.push_str(&format!(
            "{},{:.6},{:.6},{:.6}\n",
            r.epoch, r.train_loss, r.validation_loss, r.validation_accuracy
        ));
    }
    let csv_path = PathBuf::from(format!("{}_curve.csv", stem.display()));
    std::fs::write(&csv_path, csv).with_context(|| format!("writing {}", csv_path.display()))?;
    let points: Vec<(f64, f64, f64)> =
        history.iter().map(|r| (r.epoch as f64, r.train_loss, r.validation_loss)).collect();
    patient_eval::report::plot_loss_curve(&PathBuf::from(format!("{}_curve.png", stem.display())), title, &points)?;
    Ok(())
}

/// `train recognizer`.
pub(crate) fn train_recognizer_command(a: TrainArgs) -> Result<()> {
    let threads = fix_threads(a.threads);
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let (root, ds) = a.data.load(&a.out)?;
    let features = dataset_features(&ds)?;
    let tc = TrainConfig { seed: a.data.seed, max_epochs: a.max_epochs, ..TrainConfig::default() };
    let cfg = RecognizerConfig::default();
    let pb = progress_bar(&format!("recognizer, fold {}", a.fold));
    let (model, record, metrics) = if a.fold == "all" {
        let all: Vec<usize> = (0..features.len()).collect();
        let (train, validation) = split_by_subject(&features, &all);
        let (model, history) = train_recognizer(&train, &validation, &cfg, &tc, &mut |p| tick(&pb, p))?;
        (model, history, serde_json::Value::Null)
    } else {
        let fold = loso_fold(&ds, &a.fold, "a trial number or `all`")?;
        let (model, outcome) = run_fold(&features, &fold, &cfg, &tc, &mut |p| tick(&pb, p))?;
        let history = outcome.history.clone();
        (model, history, serde_json::to_value(without_history(outcome))?)
    };
    pb.finish_and_clear();
    let mut model = model;
    model.frame_rate_hz = Some(frame_rate_hz(&ds)?);
    let stem = a.out.join(format!("recognizer_{}", fold_name(&a.fold)));
    let mut training = training_record(&ds, &root, &a.fold, &tc, threads);
    training["history"] = serde_json::to_value(&record)?;
    training["test"] = metrics;
    model.save(&stem, training).with_context(|| format!("saving {}", stem.display()))?;
    write_curve(&stem, &format!("recognizer, fold {}", a.fold), &record)?;
    let last = record.last().ok_or_else(|| anyhow!("training ran no epoch"))?;
    println!(
        "{}",
        json!({"model": stem.with_extension("safetensors"), "epochs": record.len(), "parameters": model.params().count(),
               "validation_accuracy": last.validation_accuracy, "synthetic": ds.manifest.synthetic})
    );
    Ok(())
}

/// A fold's outcome without its epoch history (kept in the curve files).
fn without_history(mut f: FoldRecognition) -> FoldRecognition {
    f.history.clear();
    f
}

/// Where `eval recognition` takes each fold's model from.
#[derive(Clone, Debug)]
pub enum FoldModels {
    /// The shipped fold models when they were trained on this data set, else train.
    Auto,
    /// `DIR/recognizer_T0k` from `train recognizer --fold k` or an earlier `eval recognition`.
    Dir(PathBuf),
    /// Train every fold.
    Train,
}

/// The model of `fold` that `source` gives without training, and how to name it; `None` to
/// train. A named file that is missing, corrupt or of another shape is an error.
fn given_model(source: &FoldModels, ds: &Dataset, held_out: u32) -> Result<Option<(Recognizer, String)>> {
    match source {
        FoldModels::Train => Ok(None),
        FoldModels::Dir(dir) => {
            let stem = dir.join(format!("recognizer_T{held_out:02}"));
            let (model, header) = Recognizer::load(&stem).with_context(|| format!("--models {}", dir.display()))?;
            if !shipped::trained_on(&header, ds) {
                tracing::warn!(model = %stem.display(), "this model's header names another data set than the one scored");
            }
            Ok(Some((model, stem.display().to_string())))
        }
        FoldModels::Auto => match shipped::fold_recognizer(held_out) {
            Some(loaded) => {
                let (model, header) = loaded.context("a shipped fold model")?;
                let name = format!("models/recognizer/recognizer_T{held_out:02} (embedded)");
                Ok(shipped::trained_on(&header, ds).then_some((model, name)))
            }
            None => Ok(None),
        },
    }
}

/// `recognition.json`: the pooled numbers on top, then where they come from.
#[derive(Serialize)]
struct RecognitionFile<'a> {
    #[serde(flatten)]
    report: &'a RecognitionReport,
    synthetic: bool,
    data_set: serde_json::Value,
    /// Per fold: the model file scored, or "trained" (this run trained it).
    models: Vec<String>,
    model: RecognizerConfig,
    train: TrainConfig,
    threads: usize,
    revision: String,
}

/// `eval recognition`: scores the recognizer on every fold, with the fold models `source`
/// gives or trained here; writes `recognition.json` (pooled `accuracy` on top), and each
/// trained fold's model and loss curve under `models/`.
pub fn eval_recognition(
    ds: &Dataset,
    root: &Path,
    out: &Path,
    seed: u64,
    threads: Option<usize>,
    source: &FoldModels,
) -> Result<()> {
    let threads = fix_threads(threads.unwrap_or(2));
    let features = dataset_features(ds)?;
    let tc = TrainConfig { seed, ..TrainConfig::default() };
    let cfg = RecognizerConfig::default();
    let models = out.join("models");
    // Every given model is read before any work: a bad file fails at start.
    let folds_and_models = ds
        .loso_folds()
        .into_iter()
        .map(|f| given_model(source, ds, f.held_out_trial).map(|m| (f, m)))
        .collect::<Result<Vec<_>>>()?;
    let (mut folds, mut used) = (Vec::new(), Vec::new());
    for (fold, given) in folds_and_models {
        let name = format!("T{:02}", fold.held_out_trial);
        let outcome = match given {
            Some((model, file)) => {
                tracing::info!(fold = %name, model = %file, "scoring a given model (no training)");
                used.push(file);
                score_fold(&model, &features, &fold)?
            }
            None => {
                used.push("trained".into());
                train_and_save_fold(ds, root, &features, &fold, &models, (&cfg, &tc, threads))?
            }
        };
        tracing::info!(
            fold = %name,
            accuracy = format!("{:.3}", outcome.accuracy),
            macro_f1 = format!("{:.3}", outcome.macro_f1),
            edit = format!("{:.1}", outcome.edit_score),
            epochs = outcome.epochs,
            "fold scored"
        );
        folds.push(outcome);
    }
    let report = RecognitionReport::new(folds);
    let path = out.join("recognition.json");
    let file = RecognitionFile {
        report: &report,
        synthetic: ds.manifest.synthetic,
        data_set: json!({"root": root, "manifest": ds.manifest}),
        models: used,
        model: cfg,
        train: tc,
        threads,
        revision: git_revision(),
    };
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    std::fs::write(&path, serde_json::to_string_pretty(&file)?)
        .with_context(|| format!("writing {}", path.display()))?;
    println!(
        "{}",
        json!({"out": path, "accuracy": report.accuracy, "macro_f1": report.macro_f1, "edit_score": report.edit_score,
               "accuracy_std_over_folds": report.accuracy_std_over_folds, "synthetic": ds.manifest.synthetic})
    );
    Ok(())
}

/// Trains the model of `fold` (with a progress bar), saves it with its loss curve under
/// `models`, and scores it.
fn train_and_save_fold(
    ds: &Dataset,
    root: &Path,
    features: &[TrialFeatures],
    fold: &Fold,
    models: &Path,
    (cfg, tc, threads): (&RecognizerConfig, &TrainConfig, usize),
) -> Result<FoldRecognition> {
    let name = format!("T{:02}", fold.held_out_trial);
    std::fs::create_dir_all(models).with_context(|| format!("creating {}", models.display()))?;
    let pb = progress_bar(&format!("recognizer, fold {name}"));
    let (mut model, outcome) = run_fold(features, fold, cfg, tc, &mut |p| tick(&pb, p))?;
    pb.finish_and_clear();
    model.frame_rate_hz = Some(frame_rate_hz(ds)?);
    let stem = models.join(format!("recognizer_{name}"));
    let mut training = training_record(ds, root, &fold.held_out_trial.to_string(), tc, threads);
    training["history"] = serde_json::to_value(&outcome.history)?;
    model.save(&stem, training).with_context(|| format!("saving {}", stem.display()))?;
    write_curve(&stem, &format!("recognizer, fold {name}"), &outcome.history)?;
    Ok(outcome)
}

/// The latencies the harness gives the learned models, milliseconds (`eval
/// --predictor-latency-ms`, `--recognizer-latency-ms`).
#[derive(Clone, Copy, Debug)]
pub struct ModelLatencies {
    pub predictor_ms: f64,
    pub recognizer_ms: f64,
}

impl ModelLatencies {
    pub(crate) fn ns(ms: f64, flag: &str) -> Result<u64> {
        if !(ms >= 0.0 && ms.is_finite()) {
            return Err(anyhow!("--{flag} must be ≥ 0, got {ms}"));
        }
        Ok((ms * 1e6).round() as u64)
    }
}

/// The horizon sources of Fig. 7's learned rows: for each horizon-driven kind of the registry
/// and each fold of `ds`, `dir/<prefix>_T0k` if it exists (a corrupt or mismatched file is an
/// error); no `dir`: the shipped fold models when they were trained on `ds`, else none, and
/// those rows are not run. A kind that takes MP labels gets its fold's recognizer from
/// `recognizers` (as `eval recognition` finds it), where there is one.
pub fn horizon_sources(
    dir: Option<&Path>,
    latencies: ModelLatencies,
    recognizers: Option<&FoldModels>,
    ds: &Dataset,
) -> Result<std::collections::BTreeMap<(String, u32), patient_eval::horizon_feed::HorizonSource>> {
    let latency_ns = ModelLatencies::ns(latencies.predictor_ms, "predictor-latency-ms")?;
    let mut out = predictor_sources(dir, latency_ns, ds)?;
    let recognizer_latency_ns = ModelLatencies::ns(latencies.recognizer_ms, "recognizer-latency-ms")?;
    let uses_mp = |kind: &str| {
        registry::lookup::<registry::ShortTermKind>(kind).is_ok_and(|k| k.horizon.is_some_and(|h| h.use_mp))
    };
    let folds: std::collections::BTreeSet<u32> =
        out.keys().filter(|(kind, _)| uses_mp(kind)).map(|(_, held_out)| *held_out).collect();
    let by_fold = fold_recognizers(recognizers, ds, &folds, recognizer_latency_ns)?;
    for ((kind, held_out), src) in out.iter_mut() {
        if uses_mp(kind) {
            src.recognizer = by_fold.get(held_out).cloned();
        }
    }
    Ok(out)
}

/// The recognizer of each fold in `folds` that `source` gives without training (as `eval
/// recognition` finds them), online, with the latency the harness gives it. A fold without
/// one is left out, and logged: its `transformer` rows run on the data set's labels only.
/// No `source` (`eval --oracle-mp`): none, and every learned row reads the labels.
pub fn fold_recognizers(
    source: Option<&FoldModels>,
    ds: &Dataset,
    folds: &std::collections::BTreeSet<u32>,
    latency_ns: u64,
) -> Result<std::collections::BTreeMap<u32, patient_eval::horizon_feed::RecognizerSource>> {
    let mut out = std::collections::BTreeMap::new();
    let Some(source) = source else {
        tracing::info!("--oracle-mp: the learned predictor reads the data set's MP labels, not the recognizer's");
        return Ok(out);
    };
    for &held_out in folds {
        let Some((model, name)) = given_model(source, ds, held_out)? else {
            tracing::warn!(
                held_out,
                "no recognizer for this fold (--models DIR, or the shipped ones on their own data set): \
                 its transformer rows run on the data set's labels only (transformer_oracle_mp)"
            );
            continue;
        };
        let src = patient_eval::horizon_feed::RecognizerSource::new(model, latency_ns, name)
            .map_err(|e| anyhow!("the recognizer of fold T{held_out:02}: {e}"))?;
        out.insert(held_out, src);
    }
    Ok(out)
}

/// The predictors of [`horizon_sources`], without recognizers.
fn predictor_sources(
    dir: Option<&Path>,
    latency_ns: u64,
    ds: &Dataset,
) -> Result<std::collections::BTreeMap<(String, u32), patient_eval::horizon_feed::HorizonSource>> {
    let mut out = std::collections::BTreeMap::new();
    let Some(dir) = dir else {
        shipped_horizon_sources(ds, latency_ns, &mut out)?;
        return Ok(out);
    };
    for kind in patient_stack::registry::SHORT_TERM_KINDS {
        let Some(input) = kind.horizon else { continue };
        for fold in ds.loso_folds() {
            let stem = dir.join(format!("{}_T{:02}", input.model_prefix, fold.held_out_trial));
            if !stem.with_extension("safetensors").exists() {
                tracing::warn!(model = %stem.display(), kind = kind.name, "no model for this fold: its rows are not run");
                continue;
            }
            let (model, _) = Predictor::load(&stem).with_context(|| format!("--predictor-models {}", dir.display()))?;
            if model.cfg.use_mp != input.use_mp {
                return Err(anyhow!(
                    "{}: use_mp = {}, but `{}` needs {}",
                    stem.display(),
                    model.cfg.use_mp,
                    kind.name,
                    input.use_mp
                ));
            }
            let src = patient_eval::horizon_feed::HorizonSource {
                model: std::sync::Arc::new(model),
                latency_ns,
                recognizer: None,
            };
            out.insert((kind.name.to_string(), fold.held_out_trial), src);
        }
    }
    Ok(out)
}

/// The shipped predictor fold models (`transformer`, `transformer_no_mp`), when `ds` is the
/// data set they were trained on; otherwise none, and Fig. 7 runs no learned rows.
fn shipped_horizon_sources(
    ds: &Dataset,
    latency_ns: u64,
    out: &mut std::collections::BTreeMap<(String, u32), patient_eval::horizon_feed::HorizonSource>,
) -> Result<()> {
    for kind in patient_stack::registry::SHORT_TERM_KINDS {
        let Some(input) = kind.horizon else { continue };
        for fold in ds.loso_folds() {
            let Some(loaded) = shipped::fold_predictor(input.model_prefix, fold.held_out_trial) else { continue };
            let (model, header) = loaded.context("a shipped predictor")?;
            if !shipped::training_matches(&header.training, ds) {
                tracing::info!("the shipped predictors were trained on another data set: Fig. 7 runs no learned rows (train them, then --predictor-models DIR)");
                out.clear();
                return Ok(());
            }
            let src = patient_eval::horizon_feed::HorizonSource {
                model: std::sync::Arc::new(model),
                latency_ns,
                recognizer: None,
            };
            out.insert((kind.name.to_string(), fold.held_out_trial), src);
        }
    }
    Ok(())
}
