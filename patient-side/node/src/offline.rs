//! What the offline commands (`eval`, `train`) share: the data set they read (`--data`, or
//! a generated synthetic one), the `train` arguments, the LOSO fold by number, candle's
//! fixed thread count, the training record every saved model carries, and the progress bars.
//! It imports no other command module, so the command modules do not import each other in
//! a circle: `eval_cli` uses `learn_cli`, `library_cli` and `ablation_cli`; those and
//! `predictor_cli` use this.

use std::path::{Path, PathBuf};

use anyhow::{anyhow, Context, Result};
use clap::{Args, ValueEnum};
use patient_learned::train::Progress;
use serde::Serialize;
use serde_json::json;
use teleop_data::console_csv::ConsoleCsvScale;
use teleop_data::dataset::{ConsoleFormat, Dataset, Fold};
use teleop_node::progress::ProgressBar;

/// Which data set: `--data`, or a generated synthetic one; shared by `eval` and `train`.
#[derive(Args)]
pub struct DataArgs {
    /// Data set: a directory in the COMPASS layout (kinematics/, optional motion_primitives/
    /// and manifest.json); `jigsaws:ROOT[:TASK]`, JIGSAWS da Vinci kinematics of real surgeons
    /// with COMPASS labels (ROOT holds jigsaws/ and compass/, as ../shared/data/real; TASK
    /// one of Suturing, Needle_Passing, Knot_Tying; pooled deviation only for now); or
    /// recorded console sessions: `console-csv:FILE_OR_DIR` (the
    /// dVTrainer CSV form) or `netfi-log:FILE_OR_DIR` (the study's network-emulator packet
    /// log, LZ4, with receive times). Sessions stream at their own recorded times (`eval
    /// --timing`), units converted by --console-config. Trials without MP labels give the
    /// pooled deviation only. Default: a synthetic data set generated into
    /// OUT/synthetic-data (labelled synthetic).
    #[arg(long, value_name = "DIR|jigsaws:ROOT[:TASK]|console-csv:PATH|netfi-log:PATH")]
    data: Option<PathBuf>,
    /// Console configuration whose `[console_csv]` table converts the console sessions' units,
    /// of both forms (configs/console.toml; default: its documented defaults).
    #[arg(long, value_name = "FILE")]
    console_config: Option<PathBuf>,
    /// Seed of every random draw: the networks, the generated data set, the models' training.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Subjects of the generated synthetic data set (skills in DESK's 2 : 4 : 2 proportions).
    #[arg(long, default_value_t = 8)]
    subjects: usize,
    /// Trials per subject of the generated synthetic data set (one LOSO fold per trial number).
    #[arg(long, default_value_t = 6)]
    trials_per_subject: u32,
    /// Use only the first N trials (quick runs; LOSO folds are formed from these).
    #[arg(long, value_name = "N")]
    max_trials: Option<usize>,
    /// Cut every trial to its first S seconds (quick runs).
    #[arg(long, value_name = "S")]
    max_seconds: Option<f64>,
}

impl DataArgs {
    /// The data set: `--data`, or a synthetic one generated into `out/synthetic-data`; cut
    /// to `--max-trials` and `--max-seconds`. Returns its root and the loaded set.
    pub fn load(&self, out: &std::path::Path) -> Result<(PathBuf, Dataset)> {
        let root = match &self.data {
            Some(d) => d.clone(),
            None => {
                let d = out.join("synthetic-data");
                tracing::info!(
                    "generating a synthetic data set ({} × {} trials) in {}",
                    self.subjects,
                    self.trials_per_subject,
                    d.display()
                );
                teleop_data::synthetic::generate_dataset(&d, self.subjects, self.trials_per_subject, self.seed)
                    .with_context(|| format!("writing the synthetic data set to {}", d.display()))?;
                d
            }
        };
        let mut ds = load_dataset(&root, self.console_config.as_deref())?;
        for note in &ds.load_notes {
            tracing::warn!("{note}");
        }
        if let Some(n) = self.max_trials {
            if n == 0 {
                return Err(anyhow!("--max-trials must be at least 1"));
            }
            ds.trials.truncate(n);
        }
        if let Some(s) = self.max_seconds {
            if !(s > 0.0 && s.is_finite()) {
                return Err(anyhow!("--max-seconds must be a positive number, got {s}"));
            }
            ds.truncate_to_seconds(s);
        }
        Ok((root, ds))
    }
}

/// The prefix of `--data` that names a JIGSAWS set with COMPASS labels.
const JIGSAWS_PREFIX: &str = "jigsaws:";

/// `--data`: a COMPASS directory, `jigsaws:ROOT[:TASK]` (real surgeons), or
/// `console-csv:PATH` / `netfi-log:PATH` (recorded console sessions).
fn load_dataset(root: &std::path::Path, console_config: Option<&std::path::Path>) -> Result<Dataset> {
    let text = root.to_string_lossy();
    if let Some(spec) = text.strip_prefix(JIGSAWS_PREFIX) {
        // `jigsaws:ROOT[:TASK]`; a task name has no `:` and no `/`.
        let (path, task) = match spec.rsplit_once(':') {
            Some((p, t)) if !t.contains('/') => (p, Some(t)),
            _ => (spec, None),
        };
        let set = teleop_data::jigsaws::load_jigsaws(std::path::Path::new(path), task)
            .with_context(|| format!("loading JIGSAWS at {path}"))?;
        return Ok(Dataset::from_jigsaws(set));
    }
    let Some((format, path)) = ConsoleFormat::split_spec(&text) else {
        return Dataset::load(root).with_context(|| format!("loading the data set at {}", root.display()));
    };
    let scale = match console_config {
        None => ConsoleCsvScale::default(),
        Some(p) => {
            #[derive(serde::Deserialize, Default)]
            #[serde(default)]
            struct ConsoleToml {
                console_csv: ConsoleCsvScale,
            }
            let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            let c: ConsoleToml = toml::from_str(&text).with_context(|| format!("console config {}", p.display()))?;
            c.console_csv
        }
    };
    Dataset::load_console_sessions(std::path::Path::new(path), format, &scale)
        .with_context(|| format!("loading console sessions at {path}"))
}

/// Which model `train` makes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Model {
    /// The motion-primitive recognizer (a small Transformer over both arms' K11 features).
    Recognizer,
    /// The MP-conditioned short-term predictor (1 s of poses from 1 s of K11 and MP labels).
    Predictor,
    /// The movement-primitive library of long-term recovery: per MP a Cartesian DMP, a
    /// ProMP, a TLFSD model and a CNMP from the labelled segments, and the model chosen per MP
    /// on validation trials inside the fold (`library_<fold>.json`, `cnmp_<fold>.{json,
    /// safetensors}`; seeded by --seed).
    Primitives,
}

#[derive(Args)]
pub struct TrainArgs {
    /// Which model to train.
    #[arg(value_enum)]
    pub(crate) model: Model,
    #[command(flatten)]
    pub(crate) data: DataArgs,
    /// The held-out trial number of a LOSO fold (its model never sees that trial number),
    /// `all` (every trial number trains: the live node's model), or `every` (each LOSO fold in
    /// turn: what `eval --predictor-models` reads).
    #[arg(long, default_value = "all", value_name = "K|all|every")]
    pub(crate) fold: String,
    /// Output directory: `recognizer_<fold>.safetensors` and `.json` (weights, header with
    /// the data set, seed, fold, hyper-parameters, git revision and metrics), `_curve.csv`
    /// and `_curve.png` (loss per epoch).
    #[arg(long, value_name = "DIR", default_value = "runs/models")]
    pub(crate) out: PathBuf,
    /// Most training epochs (training stops earlier when the validation loss stops falling).
    #[arg(long, default_value_t = 20)]
    pub(crate) max_epochs: usize,
    /// Threads of candle's matrix products; fixed so that a seed gives the same weights.
    #[arg(long, default_value_t = 2)]
    pub(crate) threads: usize,
    /// The predictor: without MP labels (`transformer_no_mp`; files `predictor_no_mp_*`).
    #[arg(long)]
    pub(crate) no_mp: bool,
    /// The predictor: without the random-walk input noise (an ablation; `*_no_noise_*`).
    #[arg(long)]
    pub(crate) no_noise: bool,
    /// The predictor: without the skill curriculum (an ablation; `*_no_curriculum_*`).
    #[arg(long)]
    pub(crate) no_curriculum: bool,
}

/// Fixes candle's CPU thread count (it reads `RAYON_NUM_THREADS`); before any model runs.
pub(crate) fn fix_threads(threads: usize) -> usize {
    let n = threads.max(1);
    std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    n
}

/// The revision the weights come from: `git rev-parse HEAD`, `-dirty` if the tree has changes.
pub(crate) fn git_revision() -> String {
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
pub(crate) fn progress_bar(label: &str) -> ProgressBar {
    teleop_node::progress::bar(label, 0, "batches")
}

pub(crate) fn tick(pb: &ProgressBar, p: &Progress) {
    pb.set_length((p.max_epochs * p.batches) as u64);
    pb.set_position(((p.epoch - 1) * p.batches + p.batch) as u64);
    pb.set_message(format!("epoch {}/{}, loss {:.3}", p.epoch, p.max_epochs, p.train_loss));
}

/// The data set's one kinematic frame rate, Hz (saved with each model: the live recognizer
/// samples its window at it).
pub(crate) fn frame_rate_hz(ds: &Dataset) -> Result<f64> {
    let rates: Vec<f64> = ds.trials.iter().map(|t| t.kinematics.rate_hz).collect();
    let first = *rates.first().ok_or_else(|| anyhow!("the data set has no trials"))?;
    if rates.iter().any(|r| (r - first).abs() > 1e-9 * first) {
        return Err(anyhow!("the data set's trials have different frame rates ({rates:?} Hz): a recognizer needs one"));
    }
    Ok(first)
}

/// What every saved model records about its training.
pub(crate) fn training_record(
    ds: &Dataset,
    root: &Path,
    fold: &str,
    tc: &impl Serialize,
    threads: usize,
) -> serde_json::Value {
    json!({
        "data_set": {"root": root, "manifest": ds.manifest, "trials": ds.trials.len()},
        "fold": fold,
        "train": tc,
        "threads": threads,
        "revision": git_revision(),
    })
}

/// The LOSO fold that holds out trial number `fold` (`--fold K`); `expected` says what else
/// `--fold` takes, for the error.
pub(crate) fn loso_fold(ds: &Dataset, fold: &str, expected: &str) -> Result<Fold> {
    let k: u32 = fold.parse().map_err(|_| anyhow!("--fold must be {expected}, got `{fold}`"))?;
    ds.loso_folds().into_iter().find(|f| f.held_out_trial == k).ok_or_else(|| {
        let known: Vec<u32> = ds.loso_folds().iter().map(|f| f.held_out_trial).collect();
        anyhow!("--fold {k}: the data set's trial numbers are {known:?}")
    })
}

/// The fold's name in file names: `all`, or `T` and the trial number on two digits.
pub(crate) fn fold_name(fold: &str) -> String {
    if fold == "all" {
        "all".into()
    } else {
        format!("T{:0>2}", fold)
    }
}
