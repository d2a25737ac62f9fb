//! `patient-side train predictor`: the MP-conditioned short-term predictor, per LOSO fold or
//! on every trial, seeded and reproducible, with its loss curve and open-loop test error.

use std::path::Path;

use anyhow::{anyhow, Context, Result};
use patient_learned::experiment::split_items_by_subject;
use patient_learned::predictor::PredictorConfig;
use patient_learned::train::TrainConfig;
use patient_learned::train_predictor::{
    constant_velocity_rmse_mm, prediction_windows, train_predictor, validate_predictor, PredictionTrial,
    PredictorEpoch, PredictorTrainConfig,
};
use serde_json::json;
use teleop_data::dataset::{Dataset, Fold};

use crate::offline::{fix_threads, fold_name, loso_fold, progress_bar, tick, training_record, TrainArgs};

/// The file prefix of a variant: `predictor`, then `_no_mp`, `_no_noise`, `_no_curriculum`.
pub fn model_prefix(no_mp: bool, no_noise: bool, no_curriculum: bool) -> String {
    let mut p = String::from("predictor");
    for (on, s) in [(no_mp, "_no_mp"), (no_noise, "_no_noise"), (no_curriculum, "_no_curriculum")] {
        if on {
            p.push_str(s);
        }
    }
    p
}

/// The folds `--fold` names: `None` for `all` (every trial trains).
fn folds_of(ds: &Dataset, fold: &str) -> Result<Vec<Option<Fold>>> {
    match fold {
        "all" => Ok(vec![None]),
        "every" => Ok(ds.loso_folds().into_iter().map(Some).collect()),
        k => {
            let f = loso_fold(ds, k, "a trial number, `all` or `every`")?;
            Ok(vec![Some(f)])
        }
    }
}

/// `train predictor`.
pub fn train_predictor_command(a: TrainArgs) -> Result<()> {
    let threads = fix_threads(a.threads);
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let (root, ds) = a.data.load(&a.out)?;
    let trials: Vec<PredictionTrial> = ds.trials.iter().map(PredictionTrial::of).collect();
    let cfg = PredictorConfig { use_mp: !a.no_mp, ..PredictorConfig::default() };
    if cfg.use_mp && trials.iter().any(|t| t.mp.is_none()) {
        return Err(anyhow!("the data set has trials without MP labels: train the unlabelled variant with --no-mp"));
    }
    let defaults = PredictorTrainConfig::default();
    let tc = PredictorTrainConfig {
        base: TrainConfig { seed: a.data.seed, max_epochs: a.max_epochs, ..defaults.base },
        noise_sigma: if a.no_noise { 0.0 } else { defaults.noise_sigma },
        curriculum: !a.no_curriculum,
        ..defaults
    };
    let prefix = model_prefix(a.no_mp, a.no_noise, a.no_curriculum);
    for fold in folds_of(&ds, &a.fold)? {
        let job =
            Job { ds: &ds, root: &root, trials: &trials, cfg: &cfg, tc: &tc, prefix: &prefix, out: &a.out, threads };
        let printed = job.train_one(fold.as_ref())?;
        println!("{printed}");
    }
    Ok(())
}

/// One `train predictor` run's fixed inputs.
struct Job<'a> {
    ds: &'a Dataset,
    root: &'a Path,
    trials: &'a [PredictionTrial],
    cfg: &'a PredictorConfig,
    tc: &'a PredictorTrainConfig,
    prefix: &'a str,
    out: &'a Path,
    threads: usize,
}

impl Job<'_> {
    /// Trains, tests (on the fold's held-out trials) and saves one model; returns its summary.
    fn train_one(&self, fold: Option<&Fold>) -> Result<serde_json::Value> {
        let name = fold.map_or("all".to_string(), |f| fold_name(&f.held_out_trial.to_string()));
        let train_index: Vec<usize> = fold.map_or_else(|| (0..self.trials.len()).collect(), |f| f.train.to_vec());
        let (train, validation) = split_items_by_subject(self.trials, |t| &t.subject, &train_index);
        let pb = progress_bar(&format!("{}, fold {name}", self.prefix));
        let (model, history) = train_predictor(&train, &validation, self.cfg, self.tc, &mut |p| tick(&pb, p))?;
        pb.finish_and_clear();
        let test = match fold {
            Some(f) => {
                let test: Vec<PredictionTrial> = f.test.iter().map(|&i| self.trials[i].clone()).collect();
                let index = prediction_windows(&test, self.cfg, 1);
                let (loss, rmse_mm) = validate_predictor(&model, &test, &index)?;
                let cv_mm = constant_velocity_rmse_mm(&test, self.cfg, &index);
                json!({"trials": test.len(), "windows": index.len(), "loss": loss,
                       "horizon_position_rmse_mm": rmse_mm, "constant_velocity_horizon_position_rmse_mm": cv_mm})
            }
            None => serde_json::Value::Null,
        };
        let stem = self.out.join(format!("{}_{name}", self.prefix));
        let fold_label = fold.map_or("all".to_string(), |f| f.held_out_trial.to_string());
        let mut training = training_record(self.ds, self.root, &fold_label, self.tc, self.threads);
        training["history"] = serde_json::to_value(&history)?;
        training["test"] = test.clone();
        training["train_trials"] = json!(train.len());
        training["validation_trials"] = json!(validation.len());
        model.save(&stem, training).with_context(|| format!("saving {}", stem.display()))?;
        write_predictor_curve(&stem, &format!("{}, fold {name}", self.prefix), &history)?;
        tracing::info!(model = %stem.display(), epochs = history.len(), test = %test, "predictor trained");
        Ok(json!({"model": stem.with_extension("safetensors"), "epochs": history.len(),
                  "parameters": model.params().count(), "test": test, "synthetic": self.ds.manifest.synthetic}))
    }
}

/// `<stem>_curve.csv` and `<stem>_curve.png`.
fn write_predictor_curve(stem: &Path, title: &str, history: &[PredictorEpoch]) -> Result<()> {
    let mut csv = String::from("epoch,stage,train_loss,validation_loss,validation_position_rmse_mm\n");
    for r in history {
        csv.push_str(&format!(
            "{},{},{:.6},{:.6},{:.4}\n",
            r.epoch, r.stage, r.train_loss, r.validation_loss, r.validation_position_rmse_mm
        ));
    }
    let csv_path = std::path::PathBuf::from(format!("{}_curve.csv", stem.display()));
    std::fs::write(&csv_path, csv).with_context(|| format!("writing {}", csv_path.display()))?;
    let points: Vec<(f64, f64, f64)> =
        history.iter().map(|r| (r.epoch as f64, r.train_loss, r.validation_loss)).collect();
    let png = std::path::PathBuf::from(format!("{}_curve.png", stem.display()));
    patient_eval::report::plot_loss_curve(&png, title, &points)?;
    Ok(())
}
