//! The primitive library's command lines: `train primitives` (every model per MP and the
//! choice, `patient_eval::library_fit`), the fold libraries that `eval table3` and `eval
//! table4` read, and those two experiments.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{anyhow, Context, Result};
use patient_eval::library_fit::{fit, FitConfig, Fitted};
use patient_primitives::library::DmpLibrary;
use serde_json::json;
use teleop_data::dataset::Dataset;

use crate::offline::{fix_threads, fold_name, git_revision, loso_fold, progress_bar, TrainArgs};

/// What a library file's `made_from` records of its data, to tell whether it was learned on
/// a data set (`library_matches`).
fn made_from(
    root: &Path,
    ds: &Dataset,
    fold: &str,
    trials: usize,
    cfg: &FitConfig,
    f: &Fitted,
) -> Result<BTreeMap<String, String>> {
    Ok(BTreeMap::from([
        ("data_set".to_string(), root.display().to_string()),
        ("manifest".to_string(), serde_json::to_string(&ds.manifest)?),
        ("data_set_trials".to_string(), ds.trials.len().to_string()),
        ("fold".to_string(), fold.to_string()),
        ("trials".to_string(), trials.to_string()),
        ("validation_trial".to_string(), f.validation_trial.map_or("none".into(), |v| v.to_string())),
        ("library".to_string(), serde_json::to_string(&cfg.library)?),
        ("cnmp".to_string(), serde_json::to_string(&cfg.cnmp)?),
        ("threads".to_string(), cfg.threads.to_string()),
        ("revision".to_string(), git_revision()),
    ]))
}

/// Whether a library's `made_from` says it was learned on `ds` (the same manifest and trial
/// count; a data set without a generator manifest never matches).
fn library_matches(made_from: &BTreeMap<String, String>, ds: &Dataset) -> bool {
    let manifest = made_from.get("manifest").and_then(|t| serde_json::from_str(t).ok());
    let trials = made_from.get("data_set_trials").and_then(|t| t.parse().ok());
    matches!((manifest, trials), (Some(m), Some(n)) if ds.generated_as(&m, n))
}

/// Fits the library of the fold that trains on `trials` and writes `library_<name>.json`
/// and `cnmp_<name>.{json,safetensors}` into `out`.
fn fit_and_write(
    root: &Path,
    ds: &Dataset,
    fold: &str,
    trials: &[usize],
    out: &Path,
    (threads, seed): (usize, u64),
) -> Result<(PathBuf, Fitted)> {
    let cnmp = patient_learned::cnmp::CnmpConfig { seed, ..Default::default() };
    let cfg = FitConfig { threads, cnmp, ..FitConfig::default() };
    let pb = progress_bar(&format!("primitive library, fold {fold}"));
    let f = fit(ds, trials, &cfg, &|msg: &str| pb.set_message(msg.to_string())).context("fitting the library")?;
    pb.finish_and_clear();
    let name = fold_name(fold);
    let cnmp_stem = format!("cnmp_{name}");
    let refs: Vec<&patient_learned::cnmp::Cnmp> = f.cnmp.iter().map(|m| m.as_ref()).collect();
    let from = made_from(root, ds, fold, trials.len(), &cfg, &f)?;
    patient_learned::cnmp::save_set(&out.join(&cnmp_stem), &refs, from.clone())?;
    let path = out.join(format!("library_{name}.json"));
    let file = f.library.to_file(from, BTreeMap::from([("cnmp".to_string(), cnmp_stem)]));
    patient_stack::long_term::write_library(&path, &file)?;
    Ok((path, f))
}

/// `train primitives`.
pub fn train_primitives_command(a: TrainArgs) -> Result<()> {
    let threads = fix_threads(a.threads);
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let (root, ds) = a.data.load(&a.out)?;
    if ds.trials.iter().all(|t| t.labels.is_none()) {
        return Err(anyhow!("{}: no labelled segment to learn from (motion_primitives/ missing?)", root.display()));
    }
    let folds: Vec<(String, Vec<usize>)> = match a.fold.as_str() {
        "all" => vec![("all".into(), (0..ds.trials.len()).collect())],
        "every" => {
            ds.loso_folds().into_iter().map(|f| (f.held_out_trial.to_string(), f.train.into_indices())).collect()
        }
        k => vec![(k.to_string(), loso_fold(&ds, k, "a trial number, `all` or `every`")?.train.into_indices())],
    };
    for (fold, trials) in folds {
        let (path, f) = fit_and_write(&root, &ds, &fold, &trials, &a.out, (threads, a.data.seed))?;
        let chosen: serde_json::Map<String, serde_json::Value> =
            f.library.by_mp.keys().map(|mp| (mp.label().to_string(), json!(f.library.chosen(*mp).name()))).collect();
        println!(
            "{}",
            json!({"library": path, "fold": fold, "validation_trial": f.validation_trial, "chosen": chosen,
                   "wall_s": f.wall_s, "synthetic": ds.manifest.synthetic})
        );
    }
    Ok(())
}

/// Where the fold libraries come from: `dir` (`--library-models`), unless `retrain`; and
/// the seed of those fitted here.
#[derive(Clone, Copy)]
pub struct LibrarySource<'a> {
    pub dir: &'a Path,
    pub retrain: bool,
    /// The CNMPs' seed where a library is fitted.
    pub seed: u64,
}

/// Each LOSO fold's library, by held-out trial number: `dir/library_T0k.json` where it was
/// learned on this data set, else fitted now (and written to `out/libraries/`).
pub fn fold_libraries(
    root: &Path,
    ds: &Dataset,
    source: LibrarySource,
    out: &Path,
    threads: usize,
) -> Result<BTreeMap<u32, Arc<DmpLibrary>>> {
    let (dir, retrain) = (source.dir, source.retrain);
    let mut libs = BTreeMap::new();
    for fold in ds.loso_folds() {
        let k = fold.held_out_trial;
        let path = dir.join(format!("library_{}.json", fold_name(&k.to_string())));
        let shipped = (!retrain && path.is_file()).then(|| read_matching(&path, ds)).transpose()?.flatten();
        let lib = match shipped {
            Some(lib) => {
                tracing::info!(fold = k, path = %path.display(), "fold library read");
                lib
            }
            None => {
                let trained = out.join("libraries");
                std::fs::create_dir_all(&trained).with_context(|| format!("creating {}", trained.display()))?;
                tracing::info!(fold = k, "no fold library learned on this data set: fitting one");
                fit_and_write(root, ds, &k.to_string(), &fold.train, &trained, (threads, source.seed))?.1.library
            }
        };
        libs.insert(k, Arc::new(lib));
    }
    Ok(libs)
}

/// The library at `path` if it was learned on `ds`.
fn read_matching(path: &Path, ds: &Dataset) -> Result<Option<DmpLibrary>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let file: patient_primitives::library::LibraryFile =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    if !library_matches(&file.made_from, ds) {
        return Ok(None);
    }
    let beside = patient_stack::long_term::Attachments::Beside(path.parent().unwrap_or(Path::new(".")));
    Ok(Some(patient_stack::long_term::library_from_file(file, &path.display().to_string(), beside)?))
}

/// `eval table3`.
pub fn run_table3(
    root: &Path,
    ds: &Dataset,
    out: &Path,
    (source, recognizer_models): (LibrarySource, Option<&crate::learn_cli::FoldModels>),
    threads: usize,
) -> Result<()> {
    use patient_eval::table3;
    fix_threads(threads);
    let libraries = fold_libraries(root, ds, source, out, threads)?;
    let predictors = fold_predictors(ds);
    // Open loop: the recognizer's latency plays no part (module docs of `table3`).
    let recognizers =
        crate::learn_cli::fold_recognizers(recognizer_models, ds, &predictors.keys().copied().collect(), 0)?;
    if predictors.is_empty() {
        tracing::warn!(
            "no shipped fold predictor was trained on this data set: Table III runs without the transformer row"
        );
    }
    let base = patient_stack::config::PredictorConfig::default();
    let mut kalman = BTreeMap::new();
    for f in ds.loso_folds() {
        let (cfg, outcome) = table3::tune_kalman(ds, &f.train, &base);
        let best = outcome.map(|o| o.best);
        tracing::info!(fold = f.held_out_trial, ?best, "Kalman process noise and decay tuned on the validation trials");
        kalman.insert(f.held_out_trial, cfg);
    }
    let plan = table3::Table3Plan { libraries, predictors, recognizers, predictor: base, kalman, threads };
    let pb = progress_bar("table III");
    let res = table3::evaluate(ds, &plan, &|done, total| {
        pb.set_length(total as u64);
        pb.set_position(done as u64);
    });
    pb.finish_and_clear();
    let csv = out.join("table3.csv");
    std::fs::write(&csv, table3::csv(&res)).with_context(|| format!("writing {}", csv.display()))?;
    let md = out.join("table3.md");
    std::fs::write(&md, table3::markdown(&res, ds.manifest.synthetic))
        .with_context(|| format!("writing {}", md.display()))?;
    let mut files = vec![csv, md];
    files.extend(patient_eval::figures::fig9(ds, &plan, out).context("drawing Fig. 9")?);
    let (best, chosen) = res.ratios_to_kalman();
    println!(
        "{}",
        json!({"out": out, "files": files, "folds": res.folds, "wall_s": res.wall_s,
               "best_over_kalman": best, "selected_over_kalman": chosen, "synthetic": ds.manifest.synthetic})
    );
    Ok(())
}

/// The shipped fold predictors trained on `ds`, by held-out trial number.
pub fn fold_predictors(ds: &Dataset) -> BTreeMap<u32, Arc<patient_learned::predictor::Predictor>> {
    let mut out = BTreeMap::new();
    for fold in ds.loso_folds() {
        let k = fold.held_out_trial;
        match patient_learned::shipped::fold_predictor("predictor", k) {
            Some(Ok((p, header))) if patient_learned::shipped::training_matches(&header.training, ds) => {
                out.insert(k, Arc::new(p));
            }
            Some(Err(e)) => tracing::warn!(fold = k, error = %e, "the shipped fold predictor did not load"),
            _ => {}
        }
    }
    out
}

/// `eval table4`.
pub fn run_table4(
    root: &Path,
    ds: &Dataset,
    base: &patient_stack::config::PatientConfig,
    out: &Path,
    source: LibrarySource,
    plan: patient_eval::interruptions::InterruptionPlan,
    (latencies, recognizers): (crate::learn_cli::ModelLatencies, Option<&crate::learn_cli::FoldModels>),
) -> Result<()> {
    use patient_eval::table4;
    fix_threads(plan.threads);
    let libraries = fold_libraries(root, ds, source, out, plan.threads)?;
    let predictors = fold_predictors(ds);
    if predictors.len() < libraries.len() {
        return Err(anyhow!(
            "Table IV needs a fold predictor for every fold; the shipped ones were trained on another data set \
             (train them with `patient-side train predictor --fold k` and see models/README.md)"
        ));
    }
    // The Transformer takes its MPs from the fold's recognizer, as live (`eval::horizon_feed`).
    let latency_ns = crate::learn_cli::ModelLatencies::ns(latencies.predictor_ms, "predictor-latency-ms")?;
    let recognizer_ns = crate::learn_cli::ModelLatencies::ns(latencies.recognizer_ms, "recognizer-latency-ms")?;
    let by_fold =
        crate::learn_cli::fold_recognizers(recognizers, ds, &predictors.keys().copied().collect(), recognizer_ns)?;
    let horizons = predictors
        .into_iter()
        .map(|(k, model)| {
            let recognizer = by_fold.get(&k).cloned();
            (k, patient_eval::horizon_feed::HorizonSource { model, latency_ns, recognizer })
        })
        .collect();
    let kalman = patient_eval::predictor_tuning::fold_kalman(ds, base, plan.stream, plan.seed, plan.threads);
    let folds = patient_eval::interruptions::FoldInputs { libraries, horizons, kalman };
    let pb = progress_bar("table IV");
    let res = table4::evaluate(ds, base, &plan, &folds, &|done, total| {
        pb.set_length(total as u64);
        pb.set_position(done as u64);
    });
    pb.finish_and_clear();
    let csv = out.join("table4.csv");
    std::fs::write(&csv, table4::csv(&res)).with_context(|| format!("writing {}", csv.display()))?;
    let md = out.join("table4.md");
    let text = table4::markdown(&res, ds.manifest.synthetic, base.controller.t_max_ms);
    std::fs::write(&md, text).with_context(|| format!("writing {}", md.display()))?;
    let runs = out.join("table4_runs.csv");
    std::fs::write(&runs, patient_eval::interruptions::runs_csv(ds, &res))
        .with_context(|| format!("writing {}", runs.display()))?;
    let mut files = vec![csv, md, runs];
    files.extend(table4::fig10(ds, base, &plan, &folds, out).context("drawing Fig. 10")?);
    let (to_dmp, to_transformer) = table4::ratios(&res, None);
    println!(
        "{}",
        json!({"out": out, "files": files, "interruptions": res.interruptions, "wall_s": res.wall_s,
               "end_to_end_over_dmp_only": to_dmp, "end_to_end_over_transformer_only": to_transformer,
               "synthetic": ds.manifest.synthetic})
    );
    Ok(())
}
