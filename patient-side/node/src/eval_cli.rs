//! `patient-side eval fig7|table2|all`: the evaluation harness's command line.

use std::path::PathBuf;

use anyhow::{anyhow, Context, Result};
use clap::builder::TypedValueParser as _;
use clap::{Args, ValueEnum};
use patient_eval::experiments::{
    default_loss_profiles, evaluate, EvalPlan, NamedProfile, FIG8_WINDOW_S, LOSS_PROFILES, TABLE2_NETWORK,
};
use patient_eval::protocol::{ConsoleTiming, Protocol, StreamSpec};
use patient_eval::report::{duration_rows, write_all, ProtocolResults, RunDescription};
use patient_eval::session::SessionOptions;
use patient_eval::tuning::TuningGrid;
use patient_stack::config::PatientConfig;
use patient_stack::registry::{self, ShortTermKind};
use teleop_data::dataset::Dataset;
use teleop_data::interpolation::Interpolation;

use crate::offline::DataArgs;

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Experiment {
    /// Path deviation per MP at 5/10/25/50 % loss, without recovery and with each predictor.
    Fig7,
    /// The four switching timers at 25 % loss + 50 ms mean exponential delay, and Fig. 8.
    Table2,
    /// Both.
    All,
    /// The motion-primitive recognizer, trained and scored per fold: frame accuracy, macro-F1
    /// and edit score (OUT/recognition.json).
    Recognition,
    /// The DMP library offline: per fold, one Cartesian DMP per MP learned from the training
    /// trials, every test segment generated whole beside a straight line and no recovery
    /// (OUT/primitives.csv, OUT/primitives.md).
    Primitives,
    /// The predictor's ablation over training seeds: the full model, without MP labels,
    /// without noise, without curriculum, from --predictor-models DIR/seed<S>/ (OUT/ablation.md).
    Ablation,
    /// Long-term recovery on complete outages at --per-mp random points per MP of the test
    /// trials: the DMP planner beside decelerate-to-stop and Kalman-only (safe-state rate,
    /// path RMSE, envelope clamps: OUT/interruptions.csv, OUT/interruptions.md).
    Interruptions,
    /// Table III: per MP every model of the primitive library (DMP, ProMP, CNMP, TLFSD, the
    /// validation-chosen one) beside Kalman and the Transformer on whole test MPs, with
    /// Fig. 9 (OUT/table3.csv, OUT/table3.md, OUT/fig9.png); the fold libraries from
    /// --library-models, fitted where they were not learned on this data set.
    Table3,
    /// Table IV: end-to-end recovery (Transformer, then the chosen primitives) against
    /// Transformer-only and primitives-only on --per-mp outages per MP, with Fig. 10
    /// (OUT/table4.csv, OUT/table4.md, OUT/fig10.png, OUT/fig10.mcap).
    Table4,
}

/// `--protocol`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum ProtocolArg {
    Paper,
    Live,
}

impl ProtocolArg {
    fn protocol(self) -> Protocol {
        match self {
            ProtocolArg::Paper => Protocol::Paper,
            ProtocolArg::Live => Protocol::Live,
        }
    }
}

/// `--timing`: when a recorded console session's packets are sent.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum TimingArg {
    /// At the times the session recorded (its own cadence and bunching).
    Recorded,
    /// Evenly over the recorded span, at the session's mean rate.
    Even,
}

impl TimingArg {
    fn timing(self) -> ConsoleTiming {
        match self {
            TimingArg::Recorded => ConsoleTiming::Recorded,
            TimingArg::Even => ConsoleTiming::Even,
        }
    }
}

#[derive(Args)]
pub struct EvalArgs {
    /// Which experiment to run.
    #[arg(value_enum)]
    experiment: Experiment,
    #[command(flatten)]
    pub data: DataArgs,
    /// Output directory (results.md, CSV, PNG, summary.json).
    #[arg(long, value_name = "DIR", default_value = "runs/eval")]
    out: PathBuf,
    /// Worker threads (default: the machine's cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Which stream the network impairs, repeatable; default both. `paper`: one packet per
    /// recorded frame at the data set's frame rate (DESK: 30 Hz; a burst of 8 packets is
    /// 267 ms), as the paper does. `live`: the console's stream at --command-rate-hz with
    /// --interpolation between frames (a burst of 8 is 16 ms at 500 Hz).
    #[arg(long, value_enum, value_name = "PROTOCOL")]
    protocol: Vec<ProtocolArg>,
    /// Console command rate of the live protocol, Hz.
    #[arg(long, default_value_t = 500.0)]
    command_rate_hz: f64,
    /// When a recorded console session's packets (`--data console-csv:` or `netfi-log:`) are
    /// sent, under either protocol: `recorded`, at the times the session recorded (a receive
    /// log's bunching included); `even`, evenly over the same span at its mean rate. The
    /// network's impairments act on top of either. Other data sets stream as --protocol says.
    #[arg(long, value_enum, default_value = "recorded", value_name = "TIMING")]
    timing: TimingArg,
    /// Between frames under the live protocol: `cubic` (continuous velocity) or `linear`
    /// (lerp and slerp; its piecewise-constant velocity flatters constant-velocity and Kalman
    /// prediction), as `master-console stream --interpolation`.
    #[arg(long, default_value = "cubic", value_name = "KIND")]
    interpolation: Interpolation,
    /// Short-term predictor of Table II (any registered kind; Fig. 7 runs them all).
    #[arg(long, default_value = "kalman", value_parser = short_term_kind_arg())]
    table2_predictor: &'static ShortTermKind,
    /// Release Table II's delayed packets in order (head-of-line blocking) instead of letting
    /// each packet keep its own delay.
    #[arg(long)]
    table2_in_order: bool,
    /// Patient configuration (controller, monitor, predictors, robot) the runs start from.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Directory with loss-05/10/25/50.toml to use instead of the shipped profiles.
    #[arg(long, value_name = "DIR")]
    profiles: Option<PathBuf>,
    /// Record every run of the N-th trial (0-based, in file-name order) as MCAP under
    /// OUT/recordings/ (executed and intended tool poses, /tf, mode events; opens in Foxglove).
    #[arg(long, value_name = "N")]
    record_trial: Option<usize>,
    /// Highest false-positive rate the adaptive timer's tuning accepts.
    #[arg(long, default_value_t = 0.01)]
    max_fpr: f64,
    /// Fig. 7 and Table II: run every predictor with --config's constants instead of tuning
    /// them per fold on its training trials (the default; `patient_eval::predictor_tuning`).
    /// For comparing with numbers from before predictor tuning.
    #[arg(long)]
    untuned_predictors: bool,
    /// The fold recognizers DIR/recognizer_T0k (from `train recognizer --fold k` or an earlier
    /// run's OUT/models). `eval recognition` scores them instead of training; the `transformer`
    /// rows of Fig. 7, Table II, III and IV take their MPs from them, run online on the
    /// measured (or, in Table III, predicted) poses as live (`transformer_oracle_mp` is fed the
    /// data set's labels). By default the shipped fold models, when the data set is the one
    /// they were trained on (the default synthetic set); otherwise `eval recognition` trains
    /// every fold, and the tables run only `transformer_oracle_mp` (Table IV: labels).
    #[arg(long, value_name = "DIR")]
    models: Option<PathBuf>,
    /// `eval recognition`, `eval table3`, `eval table4`: train every fold even where a shipped
    /// model matches.
    #[arg(long)]
    retrain: bool,
    /// Fig. 7's `transformer` and `transformer_no_mp` rows: the fold models
    /// DIR/predictor_T0k and DIR/predictor_no_mp_T0k (`train predictor --fold k`). Without
    /// it, or for a fold without a model, those rows are not run. `eval ablation`: DIR/seed<S>/
    /// with the four variants' fold models of each training seed S.
    #[arg(long, value_name = "DIR")]
    predictor_models: Option<PathBuf>,
    /// `eval table3`, `eval table4`: the fold libraries DIR/library_T0k.json (`train
    /// primitives --fold every`); a fold whose library was learned on another data set (or
    /// with --retrain) is fitted and written to OUT/libraries/.
    #[arg(long, value_name = "DIR", default_value = "models/primitives")]
    library_models: PathBuf,
    /// `eval interruptions`, `eval table4`: outages per MP.
    #[arg(long, default_value_t = 30)]
    per_mp: usize,
    /// The predictor's inference latency the harness models: a horizon reaches the
    /// controller this long after its window ends (BENCHMARKS.md, the predictor's p99).
    #[arg(long, default_value_t = 1.0, value_name = "MS")]
    predictor_latency_ms: f64,
    /// The recognizer's inference latency the harness models: its MP reaches the predictor
    /// this long after its window ends (BENCHMARKS.md: the live thread's p99 is 0.6 ms).
    #[arg(long, default_value_t = 1.0, value_name = "MS")]
    recognizer_latency_ms: f64,
    /// Feed the learned predictor the data set's MP labels instead of its fold's recognizer
    /// everywhere (the ablation of perfect labels; Fig. 7 and Table III run it beside as
    /// `transformer_oracle_mp` anyway, so this is for Table II and IV).
    #[arg(long)]
    oracle_mp: bool,
}

/// `--table2-predictor`: the registry's names, listed in `--help`.
fn short_term_kind_arg() -> impl clap::builder::TypedValueParser<Value = &'static ShortTermKind> {
    clap::builder::PossibleValuesParser::new(registry::names::<ShortTermKind>())
        .try_map(|name| registry::lookup::<ShortTermKind>(&name))
}

/// `--profiles DIR`: for each network `loss-NN`, `DIR/loss-NN.toml` or the one file
/// `DIR/loss-NN-*.toml` (e.g. `loss-25-netfi.toml`); the network keeps its name `loss-NN`
/// and the report states each profile's loss semantics.
fn load_profiles(dir: &std::path::Path) -> Result<Vec<NamedProfile>> {
    let files: Vec<std::path::PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("reading --profiles {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    LOSS_PROFILES
        .iter()
        .map(|(name, loss)| {
            let stem_of = |p: &std::path::PathBuf| p.file_stem().map(|s| s.to_string_lossy().into_owned());
            let exact = files.iter().find(|p| stem_of(p).as_deref() == Some(*name));
            let variants: Vec<&std::path::PathBuf> =
                files.iter().filter(|p| stem_of(p).is_some_and(|s| s.starts_with(&format!("{name}-")))).collect();
            let path = match (exact, variants.as_slice()) {
                (Some(p), _) => p.clone(),
                (None, [p]) => (*p).clone(),
                (None, []) => return Err(anyhow!("--profiles {}: no {name}.toml or {name}-*.toml", dir.display())),
                (None, many) => {
                    return Err(anyhow!("--profiles {}: several {name}-*.toml ({many:?}); keep one", dir.display()))
                }
            };
            let profile = netem::Profile::load(&path).with_context(|| format!("loading {}", path.display()))?;
            Ok(NamedProfile { name: name.to_string(), target_loss: *loss, profile })
        })
        .collect()
}

pub fn run(a: EvalArgs) -> Result<()> {
    if !(a.command_rate_hz > 0.0 && a.command_rate_hz <= 10_000.0) {
        return Err(anyhow!("--command-rate-hz must be in (0, 10000], got {}", a.command_rate_hz));
    }
    if !(0.0..=1.0).contains(&a.max_fpr) {
        return Err(anyhow!("--max-fpr must be in [0, 1], got {}", a.max_fpr));
    }
    let base = match &a.config {
        Some(p) => PatientConfig::load(p)?,
        None => PatientConfig::default(),
    };
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let (root, ds) = a.data.load(&a.out)?;
    let threads = a.threads.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get())).max(1);
    let library_source =
        crate::library_cli::LibrarySource { dir: &a.library_models, retrain: a.retrain, seed: a.data.seed };
    match a.experiment {
        Experiment::Recognition => {
            let source = match (&a.models, a.retrain) {
                (Some(_), true) => return Err(anyhow!("--models and --retrain exclude each other")),
                (Some(d), false) => crate::learn_cli::FoldModels::Dir(d.clone()),
                (None, true) => crate::learn_cli::FoldModels::Train,
                (None, false) => crate::learn_cli::FoldModels::Auto,
            };
            crate::learn_cli::eval_recognition(&ds, &root, &a.out, a.data.seed, a.threads, &source)
        }
        Experiment::Primitives => run_primitives(&ds, &a.out),
        Experiment::Table3 => crate::library_cli::run_table3(
            &root,
            &ds,
            &a.out,
            (library_source, recognizer_models(&a).as_ref()),
            threads,
        ),
        Experiment::Table4 => {
            let stream = StreamSpec::live(a.command_rate_hz, a.interpolation).with_console_timing(a.timing.timing());
            let plan = patient_eval::interruptions::InterruptionPlan {
                per_mp: a.per_mp,
                seed: a.data.seed,
                stream,
                max_run_s: 60.0,
                threads,
            };
            let recognizers = recognizer_models(&a);
            let models = (model_latencies(&a), recognizers.as_ref());
            crate::library_cli::run_table4(&root, &ds, &base, &a.out, library_source, plan, models)
        }
        Experiment::Interruptions => {
            let stream = StreamSpec::live(a.command_rate_hz, a.interpolation).with_console_timing(a.timing.timing());
            run_interruptions(&ds, &base, &a.out, a.per_mp, a.data.seed, stream, threads)
        }
        Experiment::Fig7 | Experiment::Table2 | Experiment::All | Experiment::Ablation => {
            run_paper_experiments(&a, base, root, &ds, threads)
        }
    }
}

/// The protocols `--protocol` selects (all when none is given).
fn selected_streams(a: &EvalArgs) -> Vec<StreamSpec> {
    Protocol::ALL
        .into_iter()
        .filter(|p| a.protocol.is_empty() || a.protocol.iter().any(|q| q.protocol() == *p))
        .map(|p| match p {
            Protocol::Paper => StreamSpec::paper().with_console_timing(a.timing.timing()),
            Protocol::Live => {
                StreamSpec::live(a.command_rate_hz, a.interpolation).with_console_timing(a.timing.timing())
            }
        })
        .collect()
}

/// Says what in the data set the experiments treat apart (unlabelled trials, console
/// sessions' own timing) and checks `--record-trial`.
fn check_dataset(a: &EvalArgs, ds: &Dataset) -> Result<()> {
    let unlabelled = ds.trials.iter().filter(|t| t.labels.is_none()).count();
    if unlabelled > 0 {
        tracing::info!(
            unlabelled,
            "trials without motion-primitive labels count in the pooled deviation only ({} s windows)",
            patient_eval::path::UNLABELLED_SEGMENT_S
        );
    }
    if ds.trials.iter().any(|t| t.send_times_s.is_some()) {
        let timing = match a.timing {
            TimingArg::Recorded => "at their recorded times",
            TimingArg::Even => "evenly over their recorded span (--timing even)",
        };
        tracing::info!("console sessions stream {timing}; --command-rate-hz applies to the others");
    }
    if let Some(t) = a.record_trial {
        if t >= ds.trials.len() {
            return Err(anyhow!("--record-trial {t}: the data set has {} trials (0-based index)", ds.trials.len()));
        }
    }
    if a.table2_predictor.horizon.is_some() {
        return Err(anyhow!(
            "--table2-predictor {}: Table II's first predictor is a filter (kalman, ukf); it runs the transformer \
             beside it when --predictor-models has its fold models",
            a.table2_predictor.name
        ));
    }
    Ok(())
}

/// The networks' descriptions for the run's summary: each loss profile's model and its
/// semantics, Table II's base network.
struct Networks {
    loss_models: Vec<(String, String)>,
    network_semantics: Vec<(String, String)>,
    table2_loss_model: String,
}

impl Networks {
    fn of(loss_profiles: &[NamedProfile]) -> Self {
        let table2_base = patient_eval::experiments::table2_base_profile(loss_profiles);
        let semantics = |l: &netem::profile::LossConfig| l.semantics().map_or(l.model_name(), |s| s.name()).to_string();
        let mut network_semantics: Vec<(String, String)> =
            loss_profiles.iter().map(|p| (p.name.clone(), semantics(&p.profile.loss))).collect();
        network_semantics.push(("loss-00".into(), "none".into()));
        network_semantics.push((TABLE2_NETWORK.into(), semantics(&table2_base.loss)));
        Self {
            loss_models: loss_profiles.iter().map(|p| (p.name.clone(), p.profile.loss.describe())).collect(),
            network_semantics,
            table2_loss_model: table2_base.loss.describe(),
        }
    }

    /// What the report says about the run: the data, the seed, the command, the networks.
    fn describe_run(self, a: &EvalArgs, root: PathBuf, ds: &Dataset, threads: usize) -> RunDescription {
        RunDescription {
            dataset_root: root,
            synthetic: ds.manifest.synthetic,
            manifest: serde_json::to_value(&ds.manifest).unwrap_or_default(),
            trials: ds.trials.len(),
            seed: a.data.seed,
            table2_predictor: a.table2_predictor.name.into(),
            threads,
            command: std::env::args().collect::<Vec<_>>().join(" "),
            loss_models: self.loss_models,
            table2_loss_model: self.table2_loss_model,
            network_semantics: self.network_semantics,
            durations: duration_rows(ds),
            load_notes: ds.load_notes.clone(),
        }
    }
}

/// `--predictor-latency-ms` and `--recognizer-latency-ms`.
fn model_latencies(a: &EvalArgs) -> crate::learn_cli::ModelLatencies {
    crate::learn_cli::ModelLatencies { predictor_ms: a.predictor_latency_ms, recognizer_ms: a.recognizer_latency_ms }
}

/// The fold recognizers the learned predictor's rows read MPs from: `--models DIR`, else the
/// shipped ones where they match the data set; none with `--oracle-mp`.
fn recognizer_models(a: &EvalArgs) -> Option<crate::learn_cli::FoldModels> {
    match (&a.models, a.oracle_mp) {
        (_, true) => None,
        (Some(d), false) => Some(crate::learn_cli::FoldModels::Dir(d.clone())),
        (None, false) => Some(crate::learn_cli::FoldModels::Auto),
    }
}

/// Fig. 7, Table II (and Fig. 8), both, or the predictor's ablation, per protocol.
fn run_paper_experiments(a: &EvalArgs, base: PatientConfig, root: PathBuf, ds: &Dataset, threads: usize) -> Result<()> {
    check_dataset(a, ds)?;
    let loss_profiles = match &a.profiles {
        Some(d) => load_profiles(d)?,
        None => default_loss_profiles(),
    };
    let networks = Networks::of(&loss_profiles);
    let specs = selected_streams(a);
    let horizon_sources = match a.experiment {
        Experiment::Ablation => Default::default(), // per variant, in ablation_cli
        _ => crate::learn_cli::horizon_sources(
            a.predictor_models.as_deref(),
            model_latencies(a),
            recognizer_models(a).as_ref(),
            ds,
        )?,
    };
    let plan = EvalPlan {
        fig7: matches!(a.experiment, Experiment::Fig7 | Experiment::All),
        table2: matches!(a.experiment, Experiment::Table2 | Experiment::All),
        fig7_predictors: registry::SHORT_TERM_KINDS
            .iter()
            .copied()
            .filter(|k| k.horizon.is_none() || horizon_sources.keys().any(|(name, _)| name == k.name))
            .collect(),
        loss_profiles,
        table2_predictors: std::iter::once(a.table2_predictor)
            .chain(
                horizon_sources
                    .keys()
                    .any(|(name, _)| name == registry::TRANSFORMER.name)
                    .then_some(&registry::TRANSFORMER),
            )
            .collect(),
        table2_in_order: a.table2_in_order,
        base,
        stream: specs[0],
        seed: a.data.seed,
        threads,
        grid: TuningGrid { max_fpr: a.max_fpr, ..TuningGrid::default() },
        fig8_trial: 0,
        fig8_window_s: FIG8_WINDOW_S,
        session: SessionOptions { poses_in_task_frame: ds.manifest.in_task_frame(), ..SessionOptions::default() },
        record_trial: a.record_trial.map(|t| (t, a.out.join("recordings"))),
        horizon_sources,
        tune_predictors: !a.untuned_predictors,
    };
    let total_s: f64 = ds.trials.iter().map(|t| t.kinematics.frames.len() as f64 / t.kinematics.rate_hz).sum();
    tracing::info!(
        "evaluating {:?} on {} trials ({:.0} s of data, {}), {} threads, per protocol",
        a.experiment,
        ds.trials.len(),
        total_s,
        if ds.manifest.synthetic { "SYNTHETIC" } else { "real" },
        threads
    );
    if a.experiment == Experiment::Ablation {
        if !(a.predictor_latency_ms >= 0.0 && a.predictor_latency_ms.is_finite()) {
            return Err(anyhow!("--predictor-latency-ms must be ≥ 0, got {}", a.predictor_latency_ms));
        }
        let latency_ns = (a.predictor_latency_ms * 1e6).round() as u64;
        return crate::ablation_cli::run(ds, plan, &a.out, a.predictor_models.as_deref(), latency_ns);
    }
    let runs = evaluate_protocols(ds, plan, specs);
    let files = write_all(&a.out, &runs, &networks.describe_run(a, root, ds, threads))?;
    let (simulated_s, wall_s) =
        runs.iter().fold((0.0, 0.0), |(s, w), p| (s + p.results.simulated_s, w + p.results.wall_s));
    println!(
        "{}",
        serde_json::json!({
            "out": a.out,
            "files": files,
            "protocols": runs.iter().map(|p| p.spec.protocol.name()).collect::<Vec<_>>(),
            "simulated_s": simulated_s,
            "wall_s": wall_s,
            "speed_vs_real_time": simulated_s / wall_s.max(1e-9),
            "synthetic": ds.manifest.synthetic,
        })
    );
    Ok(())
}

/// `plan` on every protocol of `specs`, with a progress bar each.
fn evaluate_protocols(ds: &Dataset, mut plan: EvalPlan, specs: Vec<StreamSpec>) -> Vec<ProtocolResults> {
    let mut runs = Vec::new();
    for spec in specs {
        plan.stream = spec;
        tracing::info!("protocol {}", spec.describe());
        let pb = teleop_node::progress::bar(&format!("protocol {}", spec.protocol), ds.trials.len() as u64, "trials");
        let progress = |done: usize, total: usize, name: &str| {
            pb.set_length(total as u64);
            pb.set_position(done as u64);
            pb.set_message(name.to_string());
            pb.suspend(|| tracing::debug!("[{}: {done}/{total}] {name}", spec.protocol));
        };
        runs.push(ProtocolResults { spec, results: evaluate(ds, &plan, &progress) });
        pb.finish_and_clear();
    }
    runs
}

/// `eval interruptions` (`patient_eval::interruptions`).
fn run_interruptions(
    ds: &Dataset,
    base: &PatientConfig,
    out: &std::path::Path,
    per_mp: usize,
    seed: u64,
    stream: StreamSpec,
    threads: usize,
) -> Result<()> {
    use patient_eval::interruptions as ir;
    if ds.trials.iter().all(|t| t.labels.is_none()) {
        return Err(anyhow!("eval interruptions needs MP labels (motion_primitives/); this data set has none"));
    }
    let plan = ir::InterruptionPlan { per_mp, seed, stream, max_run_s: 60.0, threads };
    let pb = crate::offline::progress_bar("interruptions");
    let res = ir::evaluate(ds, base, &plan, &|done, total| {
        pb.set_length(total as u64);
        pb.set_position(done as u64);
    })
    .context("learning the fold libraries")?;
    pb.finish_and_clear();
    let csv = out.join("interruptions.csv");
    std::fs::write(&csv, ir::csv(&res)).with_context(|| format!("writing {}", csv.display()))?;
    let md = out.join("interruptions.md");
    std::fs::write(&md, ir::markdown(&res, ds.manifest.synthetic, base.controller.t_max_ms))
        .with_context(|| format!("writing {}", md.display()))?;
    let runs = out.join("interruptions_runs.csv");
    std::fs::write(&runs, ir::runs_csv(ds, &res)).with_context(|| format!("writing {}", runs.display()))?;
    let pooled = |m: &str| {
        let c = res.cell(m, None);
        serde_json::json!({"safe_state_rate": c.safe_state_rate(), "position_rmse_mm": c.errors.position_rmse_mm(), "envelope_violations": c.envelope_clamps})
    };
    let methods: serde_json::Map<String, serde_json::Value> =
        ir::METHODS.iter().map(|m| (m.to_string(), pooled(m))).collect();
    println!(
        "{}",
        serde_json::json!({"out": out, "files": [csv, md, runs], "interruptions": res.interruptions, "wall_s": res.wall_s,
                           "pooled": methods, "synthetic": ds.manifest.synthetic})
    );
    Ok(())
}

/// `eval primitives` (`patient_eval::primitives`).
fn run_primitives(ds: &Dataset, out: &std::path::Path) -> Result<()> {
    if ds.trials.iter().all(|t| t.labels.is_none()) {
        return Err(anyhow!("eval primitives needs MP labels (motion_primitives/); this data set has none"));
    }
    let wall = std::time::Instant::now();
    let cfg = patient_primitives::dmp::DmpConfig::default();
    let res = patient_eval::primitives::evaluate_primitives(ds, &cfg).context("learning the DMP library")?;
    let wall_s = wall.elapsed().as_secs_f64();
    let csv = out.join("primitives.csv");
    std::fs::write(&csv, patient_eval::primitives::csv(&res)).with_context(|| format!("writing {}", csv.display()))?;
    let md = out.join("primitives.md");
    let text = patient_eval::primitives::markdown(&res, ds.manifest.synthetic);
    std::fs::write(&md, &text).with_context(|| format!("writing {}", md.display()))?;
    println!(
        "{}",
        serde_json::json!({"out": out, "files": [csv, md], "folds": res.folds, "wall_s": wall_s, "synthetic": ds.manifest.synthetic})
    );
    Ok(())
}
