//! `patient-side train recognizer` and `patient-side eval recognition`: the learned models'
//! command lines. Both fix candle's thread count (`--threads`, recorded in each model's
//! header) so that a seed gives the same weights again.

use std::path::{Path, PathBuf};

use anyhow::{anyhow, Context, Result};
use clap::{Args, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use patient_learned::experiment::{dataset_features, run_fold, split_by_subject, FoldRecognition, RecognitionReport};
use patient_learned::recognizer::RecognizerConfig;
use patient_learned::train::{train_recognizer, EpochRecord, Progress, TrainConfig};
use serde_json::json;
use teleop_data::dataset::Dataset;

use crate::eval_cli::DataArgs;

/// Which model `train` makes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Model {
    /// The motion-primitive recognizer (a small Transformer over both arms' K11 features).
    Recognizer,
}

#[derive(Args)]
pub struct TrainArgs {
    /// Which model to train.
    #[arg(value_enum)]
    model: Model,
    #[command(flatten)]
    data: DataArgs,
    /// The held-out trial number of a LOSO fold (its model never sees that trial number), or
    /// `all` (every trial number trains: the live node's model).
    #[arg(long, default_value = "all", value_name = "K|all")]
    fold: String,
    /// Output directory: `recognizer_<fold>.safetensors` and `.json` (weights, header with
    /// the data set, seed, fold, hyper-parameters, git revision and metrics), `_curve.csv`
    /// and `_curve.png` (loss per epoch).
    #[arg(long, value_name = "DIR", default_value = "runs/models")]
    out: PathBuf,
    /// Most training epochs (training stops earlier when the validation loss stops falling).
    #[arg(long, default_value_t = 20)]
    max_epochs: usize,
    /// Threads of candle's matrix products; fixed so that a seed gives the same weights.
    #[arg(long, default_value_t = 2)]
    threads: usize,
}

/// Fixes candle's CPU thread count (it reads `RAYON_NUM_THREADS`); before any model runs.
fn fix_threads(threads: usize) -> usize {
    let n = threads.max(1);
    std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    n
}

/// The revision the weights come from: `git rev-parse HEAD`, `-dirty` if the tree has changes.
fn git_revision() -> String {
    let run = |args: &[&str]| std::process::Command::new("git").args(args).output().ok().filter(|o| o.status.success());
    let Some(head) = run(&["rev-parse", "HEAD"]) else { return "unknown".into() };
    let head = String::from_utf8_lossy(&head.stdout).trim().to_string();
    let dirty = run(&["status", "--porcelain", "--untracked-files=no"]).is_some_and(|o| !o.stdout.is_empty());
    if dirty {
        format!("{head}-dirty")
    } else {
        head
    }
}

/// A progress bar over every batch of every epoch (hidden when stderr is not a terminal).
fn progress_bar(label: &str) -> ProgressBar {
    let pb = ProgressBar::new(0);
    pb.set_style(
        ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} batches, {msg} ({elapsed})")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    pb.set_prefix(label.to_string());
    pb
}

fn tick(pb: &ProgressBar, p: &Progress) {
    pb.set_length((p.max_epochs * p.batches) as u64);
    pb.set_position(((p.epoch - 1) * p.batches + p.batch) as u64);
    pb.set_message(format!("epoch {}/{}, loss {:.3}", p.epoch, p.max_epochs, p.train_loss));
}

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

/// What every saved model records about its training.
fn training_record(ds: &Dataset, root: &Path, fold: &str, tc: &TrainConfig, threads: usize) -> serde_json::Value {
    json!({
        "data_set": {"root": root, "manifest": ds.manifest, "trials": ds.trials.len()},
        "fold": fold,
        "train": tc,
        "threads": threads,
        "revision": git_revision(),
    })
}

/// `train recognizer`.
pub fn train(a: TrainArgs) -> Result<()> {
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
        let k: u32 = a.fold.parse().map_err(|_| anyhow!("--fold must be a trial number or `all`, got `{}`", a.fold))?;
        let fold = ds.loso_folds().into_iter().find(|f| f.held_out_trial == k).ok_or_else(|| {
            let known: Vec<u32> = ds.loso_folds().iter().map(|f| f.held_out_trial).collect();
            anyhow!("--fold {k}: the data set's trial numbers are {known:?}")
        })?;
        let (model, outcome) = run_fold(&features, &fold, &cfg, &tc, &mut |p| tick(&pb, p))?;
        let history = outcome.history.clone();
        (model, history, serde_json::to_value(without_history(outcome))?)
    };
    pb.finish_and_clear();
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

fn fold_name(fold: &str) -> String {
    if fold == "all" {
        "all".into()
    } else {
        format!("T{:0>2}", fold)
    }
}

/// A fold's outcome without its epoch history (kept in the curve files).
fn without_history(mut f: FoldRecognition) -> FoldRecognition {
    f.history.clear();
    f
}

/// `eval recognition`: trains and scores the recognizer on every fold; writes
/// `recognition.json` (pooled `accuracy` on top), each fold's model and loss curve.
pub fn eval_recognition(ds: &Dataset, root: &Path, out: &Path, seed: u64, threads: Option<usize>) -> Result<()> {
    let threads = fix_threads(threads.unwrap_or(2));
    let features = dataset_features(ds)?;
    let tc = TrainConfig { seed, ..TrainConfig::default() };
    let cfg = RecognizerConfig::default();
    let models = out.join("models");
    std::fs::create_dir_all(&models).with_context(|| format!("creating {}", models.display()))?;
    let mut folds = Vec::new();
    for fold in ds.loso_folds() {
        let name = format!("T{:02}", fold.held_out_trial);
        let pb = progress_bar(&format!("recognizer, fold {name}"));
        let (model, outcome) = run_fold(&features, &fold, &cfg, &tc, &mut |p| tick(&pb, p))?;
        pb.finish_and_clear();
        tracing::info!(
            fold = %name,
            accuracy = format!("{:.3}", outcome.accuracy),
            macro_f1 = format!("{:.3}", outcome.macro_f1),
            edit = format!("{:.1}", outcome.edit_score),
            epochs = outcome.epochs,
            "fold scored"
        );
        let stem = models.join(format!("recognizer_{name}"));
        let mut training = training_record(ds, root, &fold.held_out_trial.to_string(), &tc, threads);
        training["history"] = serde_json::to_value(&outcome.history)?;
        model.save(&stem, training).with_context(|| format!("saving {}", stem.display()))?;
        write_curve(&stem, &format!("recognizer, fold {name}"), &outcome.history)?;
        folds.push(outcome);
    }
    let report = RecognitionReport::new(folds);
    let path = out.join("recognition.json");
    let body = json!({
        "accuracy": report.accuracy,
        "accuracy_std_over_folds": report.accuracy_std_over_folds,
        "macro_f1": report.macro_f1,
        "edit_score": report.edit_score,
        "frames": report.frames,
        "synthetic": ds.manifest.synthetic,
        "data_set": {"root": root, "manifest": ds.manifest},
        "model": cfg,
        "train": tc,
        "threads": threads,
        "revision": git_revision(),
        "folds": report.folds,
    });
    std::fs::write(&path, serde_json::to_string_pretty(&body)?)
        .with_context(|| format!("writing {}", path.display()))?;
    println!(
        "{}",
        json!({"out": path, "accuracy": report.accuracy, "macro_f1": report.macro_f1, "edit_score": report.edit_score,
               "accuracy_std_over_folds": report.accuracy_std_over_folds, "synthetic": ds.manifest.synthetic})
    );
    Ok(())
}
