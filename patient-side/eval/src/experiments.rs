//! The paper's experiments (Fig. 7, Table II, Fig. 8) over a data set, leave-one-super-trial-
//! out, in virtual time.
//!
//! Phases:
//! 1. per trial (in parallel): the command-axis maxima and, under the Table II network with
//!    tuning seeds, the gap records of [`crate::tuning`];
//! 2. per fold: the adaptive timer's normalisation from the fold's training trials and its
//!    `c1, γ, δ` tuned on them;
//! 3. per trial (in parallel): every closed-loop run of the requested experiments, with the
//!    constants of the fold that holds the trial out;
//! 4. the runs pooled per experiment cell.
//!
//! Seeds: the network of trial `i` under profile `j` uses `seed · 1 000 003 + 100 i + j`,
//! identical for every predictor and timer (paired comparisons); tuning uses the same
//! formula offset by 2⁴⁰, so tuning never sees a test run's losses.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use netem::profile::{DelayConfig, DelayModelKind, LossConfig, Profile};
use serde::Serialize;
use teleop_data::dataset::{command_axis_maxima, Dataset, Fold};
use teleop_protocol::pose::COMMAND_AXES;
use teleop_protocol::wire::ARM_COUNT;

use crate::detection::{CycleCounts, DetectionCounts};
use crate::horizon_feed::HorizonSource;
use crate::path::{path_deviation, ErrorSums, PathDeviation};
use crate::predictor_tuning::{tune_predictor, PredictorTuning, ReplayMemo, TunedConstant, TuningSetup};
use crate::protocol::StreamSpec;
use crate::session::{run_session, SessionOptions, TimerTracePoint};
use crate::stream::{Delivery, TrialStream};
use crate::tuning::{
    constant_wait_curve, gap_durations_ms, gap_records, tune_median_c_sigma, tune_widening, GapRecord, TuningGrid,
    TuningResult,
};
use patient_core::monitor::MonitorConfig;
use patient_core::timer::AdaptiveTimerConfig;
use patient_stack::config::{MedianCSigmaConfig, PatientConfig, PredictorConfig, TimerConfig};
use patient_stack::registry::{self, ShortTermKind, TimerKind};

/// A loss profile of Fig. 7.
#[derive(Clone, Debug)]
pub struct NamedProfile {
    pub name: String,
    /// Target loss rate (fraction), as the profile states it.
    pub target_loss: f64,
    pub profile: Profile,
}

/// Fig. 7's loss profiles: file stem in `configs/netem/` and target loss rate.
pub const LOSS_PROFILES: [(&str, f64); 4] =
    [("loss-05", 0.05), ("loss-10", 0.10), ("loss-25", 0.25), ("loss-50", 0.50)];

/// The fitted profiles shipped in `configs/netem/`, embedded so the harness needs no files.
pub fn default_loss_profiles() -> Vec<NamedProfile> {
    // In [`LOSS_PROFILES`] order.
    let texts = [
        include_str!("../../../configs/netem/loss-05.toml"),
        include_str!("../../../configs/netem/loss-10.toml"),
        include_str!("../../../configs/netem/loss-25.toml"),
        include_str!("../../../configs/netem/loss-50.toml"),
    ];
    LOSS_PROFILES
        .iter()
        .zip(texts)
        .filter_map(|((name, loss), text)| {
            // The shipped files are validated by netem's tests; a bad one is skipped here.
            Profile::parse(text).ok().map(|profile| NamedProfile {
                name: name.to_string(),
                target_loss: *loss,
                profile,
            })
        })
        .collect()
}

/// Table II's network: the 25 % profile plus an independent exponential delay with a 50 ms
/// mean per packet. `in_order = false`: each packet keeps its own delay, so packets reorder
/// (as NetFI's per-packet timers do). In-order release (`max` with the previous release) at
/// 500 Hz turns a 50 ms mean into ~165 ms of head-of-line blocking and bursts of hundreds of
/// packets, which is a different network from the paper's.
pub fn table2_profile(loss_25: &Profile, in_order: bool) -> Profile {
    let mut p = loss_25.clone();
    p.delay = DelayConfig { model: DelayModelKind::Exponential, mean_ms: 50.0, in_order, ..DelayConfig::default() };
    p
}

fn lossless() -> NamedProfile {
    NamedProfile {
        name: "loss-00".into(),
        target_loss: 0.0,
        profile: Profile { loss: LossConfig::None, ..Default::default() },
    }
}

/// What to run.
#[derive(Clone, Debug)]
pub struct EvalPlan {
    pub fig7: bool,
    pub table2: bool,
    /// Predictors of Fig. 7, each also run on a lossless network (`loss-00`: nothing is lost,
    /// so recovery must not hurt; late and bunched packets still trigger it).
    pub fig7_predictors: Vec<&'static ShortTermKind>,
    pub loss_profiles: Vec<NamedProfile>,
    /// Predictors Table II runs its timers under: the first gives the `table2` cells (and Fig.
    /// 8), each further one the cells of [`table2_experiment`] (a horizon kind only in the folds
    /// with a model, as in Fig. 7).
    pub table2_predictors: Vec<&'static ShortTermKind>,
    /// Release Table II's delayed packets in order ([`table2_profile`]).
    pub table2_in_order: bool,
    pub base: PatientConfig,
    /// How trials become packet streams (the protocol).
    pub stream: StreamSpec,
    pub seed: u64,
    pub threads: usize,
    pub grid: TuningGrid,
    /// Trial index whose Fig. 8 traces are recorded, and the window (seconds).
    pub fig8_trial: usize,
    pub fig8_window_s: (f64, f64),
    pub session: SessionOptions,
    /// Record every run of this trial (index) as MCAP into this directory.
    pub record_trial: Option<(usize, std::path::PathBuf)>,
    /// The learned models of the horizon-driven kinds (`transformer`, `transformer_no_mp`),
    /// by kind name and the held-out trial number of their fold; a trial whose fold has no
    /// model runs no row of that kind.
    pub horizon_sources: BTreeMap<(String, u32), HorizonSource>,
    /// Tune every predictor's constants per fold on its training trials
    /// ([`crate::predictor_tuning`]); false runs `base`'s constants everywhere (the numbers
    /// before tuning, for comparison).
    pub tune_predictors: bool,
}

/// One cell of a results table, pooled over trials.
#[derive(Clone, Debug, Default)]
pub struct Cell {
    pub deviation: PathDeviation,
    pub detection: DetectionCounts,
    /// The paper's per-cycle FN and TN.
    pub cycles: CycleCounts,
    /// The paper's Table II RMSE: Short-Term Recovery episodes after each trigger.
    pub trigger_deviation: ErrorSums,
    /// The learned predictor's horizons: used, refused, and commands from the fallback.
    pub horizon: Option<patient_core::horizon::HorizonCounters>,
    /// How often the MP labels fed to the learned predictor were wrong.
    pub mp_feed: Option<crate::horizon_feed::MpFeedCounters>,
    pub runs: u64,
    pub simulated_s: f64,
    pub wall_s: f64,
    pub predicted: u64,
    pub estops: u64,
    pub packets: u64,
    pub dropped: u64,
}

impl Cell {
    fn add(&mut self, o: &Cell) {
        self.deviation.merge(&o.deviation);
        self.detection.merge(&o.detection);
        self.cycles.merge(&o.cycles);
        self.trigger_deviation.merge(&o.trigger_deviation);
        if let Some(h) = &o.horizon {
            self.horizon.get_or_insert_with(Default::default).merge(h);
        }
        if let Some(m) = &o.mp_feed {
            self.mp_feed.get_or_insert_with(Default::default).merge(m);
        }
        self.runs += o.runs;
        self.simulated_s += o.simulated_s;
        self.wall_s += o.wall_s;
        self.predicted += o.predicted;
        self.estops += o.estops;
        self.packets += o.packets;
        self.dropped += o.dropped;
    }

    pub fn measured_loss(&self) -> f64 {
        if self.packets == 0 {
            0.0
        } else {
            self.dropped as f64 / self.packets as f64
        }
    }
}

/// Key of a cell: (experiment, network, method).
pub type CellKey = (String, String, String);

#[derive(Clone, Debug, Serialize)]
pub struct FoldInfo {
    pub held_out_trial: u32,
    pub train_trials: usize,
    pub test_trials: usize,
    pub axis_maxima: [[f64; COMMAND_AXES]; ARM_COUNT],
    /// The adaptive timer's `c1, γ, δ`.
    pub tuning: TuningResult,
    /// Median + c·σ's `c` (as `c1`).
    pub median_c_sigma: TuningResult,
    /// Each predictor kind's constants tuned on the fold's training trials.
    pub predictors: Vec<PredictorTuning>,
}

/// The timer constants of one fold.
struct FoldTimers {
    /// The configured adaptive constants with the fold's axis maxima.
    untuned: AdaptiveTimerConfig,
    tuned: AdaptiveTimerConfig,
    c_sigma: f64,
}

/// Table II's rows: every timer, the tuned ones with their fold's constants.
fn table2_timers(base: &TimerConfig, fold: &FoldTimers) -> Vec<(&'static str, TimerConfig)> {
    let with = |kind: &'static TimerKind, adaptive: &AdaptiveTimerConfig| TimerConfig {
        kind,
        adaptive: adaptive.clone(),
        median_c_sigma: MedianCSigmaConfig { c: fold.c_sigma },
        ..base.clone()
    };
    vec![
        ("mean", with(&registry::MEAN, &fold.untuned)),
        ("median", with(&registry::MEDIAN, &fold.untuned)),
        ("median_std", with(&registry::MEDIAN_STD, &fold.untuned)),
        ("median_c_sigma", with(&registry::MEDIAN_C_SIGMA, &fold.untuned)),
        ("never_fire", with(&registry::NEVER_FIRE, &fold.untuned)),
        ("adaptive_untuned", with(&registry::ADAPTIVE, &fold.untuned)),
        ("adaptive", with(&registry::ADAPTIVE, &fold.tuned)),
    ]
}

/// Everything an evaluation produced.
#[derive(Debug, Default)]
pub struct EvalResults {
    pub cells: BTreeMap<CellKey, Cell>,
    pub folds: Vec<FoldInfo>,
    /// Fig. 8: timer traces per timer name.
    pub fig8_traces: BTreeMap<String, Vec<TimerTracePoint>>,
    /// Fig. 8: `(seq, send ms, reception ms or None if lost)` of the traced trial.
    pub fig8_packets: Vec<(u64, f64, Option<f64>)>,
    pub fig8_trial_name: String,
    /// Table II's network: a constant-wait timer at every wait of
    /// [`crate::tuning::constant_waits_ms`], pooled over the test runs.
    pub constant_wait: Vec<(f64, DetectionCounts)>,
    /// Table II's network: gap durations (ms) of the test runs, `(lost, late)`.
    pub gap_durations_ms: (Vec<f64>, Vec<f64>),
    pub wall_s: f64,
    pub simulated_s: f64,
}

fn network_seed(seed: u64, trial: usize, profile: usize) -> u64 {
    seed.wrapping_mul(1_000_003).wrapping_add(100 * trial as u64 + profile as u64)
}

/// Network seed streams (the `profile` argument of [`network_seed`]): Fig. 7 uses one per
/// profile, `0..=LOSS_PROFILES.len()` (the lossless run first); Table II's closed-loop runs
/// and the tuning replay take their own streams, far from those, so that adding a Fig. 7
/// profile changes neither.
const TABLE2_SEED_STREAM: usize = 50;
const TUNING_SEED_STREAM: usize = 99;
/// Added to the tuning streams' seeds so that tuning never sees the losses of a test run,
/// whatever the trial index (`network_seed` spreads trials by 100 per stream).
const TUNING_SEED_OFFSET: u64 = 1 << 40;

/// The experiment name of Table II's cells under the `index`-th of
/// [`EvalPlan::table2_predictors`]: `table2` for the first, `table2:<kind>` for the others.
pub fn table2_experiment(index: usize, kind: &ShortTermKind) -> String {
    if index == 0 {
        "table2".into()
    } else {
        format!("table2:{}", kind.name)
    }
}

/// Table II's network (paper §V-B): the Fig. 7 profile of this loss rate, plus 50 ms
/// exponential delay ([`table2_profile`]).
pub const TABLE2_TARGET_LOSS: f64 = 0.25;

/// Table II's network in reports: the loss profile's name and the delay.
pub const TABLE2_NETWORK: &str = "loss-25+exp50ms";

/// Fig. 8's window, seconds into [`EvalPlan::fig8_trial`]: past the monitor's start-up, long
/// enough for several bursts at 25 % loss, short enough (750 packets at 500 Hz) to read
/// single packets.
pub const FIG8_WINDOW_S: (f64, f64) = (10.0, 11.5);

/// The network monitor of a run on `stream`: the configured one, expecting the stream's own
/// packet period before it has measured one (a 30 Hz paper-protocol stream is not the 2 ms
/// the live default expects).
fn monitor_for(stream: &TrialStream, base: &PatientConfig) -> MonitorConfig {
    MonitorConfig { nominal_period_ms: stream.period_ns as f64 / 1e6, ..base.controller.monitor.clone() }
}

/// Runs `f` over `0..n` on `threads` workers; results in index order.
pub(crate) fn parallel<T: Send>(n: usize, threads: usize, f: impl Fn(usize) -> T + Sync) -> Vec<T> {
    let next = AtomicUsize::new(0);
    let out: Mutex<Vec<Option<T>>> = Mutex::new((0..n).map(|_| None).collect());
    std::thread::scope(|s| {
        for _ in 0..threads.clamp(1, n.max(1)) {
            s.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                if i >= n {
                    break;
                }
                let r = f(i);
                if let Ok(mut o) = out.lock() {
                    o[i] = Some(r);
                }
            });
        }
    });
    out.into_inner().unwrap_or_default().into_iter().flatten().collect()
}

/// The loss profile Table II adds its delay to: the plan's profile at
/// [`TABLE2_TARGET_LOSS`], else the shipped one (a plan without it is told so in the log).
/// The loss profile Table II adds its delay to: the plan's 25 % one (else the shipped one).
pub fn table2_base_profile(plan_profiles: &[NamedProfile]) -> Profile {
    let at_target = |ps: &[NamedProfile]| {
        ps.iter().find(|p| (p.target_loss - TABLE2_TARGET_LOSS).abs() < 1e-9).map(|p| p.profile.clone())
    };
    at_target(plan_profiles).unwrap_or_else(|| {
        tracing::warn!(
            "no {:.0} % loss profile in the plan: Table II uses the shipped one",
            TABLE2_TARGET_LOSS * 100.0
        );
        at_target(&default_loss_profiles()).unwrap_or_default()
    })
}

/// The timers' constants of one fold, tuned on its training trials' gaps (`phase1[t].1`). A
/// fold without training trials (a data set of one trial number) keeps the configured
/// constants: tuning on its test trials would score them on their own data.
fn tune_fold_timers(
    f: &Fold,
    phase1: &[([[f64; COMMAND_AXES]; ARM_COUNT], Vec<GapRecord>)],
    plan: &EvalPlan,
    period_ns: u64,
) -> (FoldInfo, FoldTimers) {
    let train = &f.train;
    let mut maxima = [[0.0f64; COMMAND_AXES]; ARM_COUNT];
    for &t in train.iter() {
        for a in 0..ARM_COUNT {
            for k in 0..COMMAND_AXES {
                maxima[a][k] = maxima[a][k].max(phase1[t].0[a][k]);
            }
        }
    }
    let base = AdaptiveTimerConfig { axis_maxima: maxima, ..plan.base.timer.adaptive.clone() };
    let gaps: Vec<GapRecord> = train.iter().flat_map(|&t| phase1[t].1.iter().copied()).collect();
    let (tuning, c_sigma) = if train.is_empty() {
        tracing::warn!(
            held_out = f.held_out_trial,
            "only one trial number in the data set: no training trials, so the timers keep their configured constants"
        );
        (
            TuningResult::untuned(&base),
            TuningResult { c1: plan.base.timer.median_c_sigma.c, ..TuningResult::untuned(&base) },
        )
    } else {
        (tune_widening(&gaps, &base, &plan.grid, period_ns), tune_median_c_sigma(&gaps, &base, &plan.grid, period_ns))
    };
    let timers = FoldTimers {
        tuned: AdaptiveTimerConfig { c1: tuning.c1, gamma: tuning.gamma, delta: tuning.delta, ..base.clone() },
        untuned: base,
        c_sigma: c_sigma.c1,
    };
    let info = FoldInfo {
        held_out_trial: f.held_out_trial,
        train_trials: f.train.len(),
        test_trials: f.test.len(),
        axis_maxima: maxima,
        tuning,
        median_c_sigma: c_sigma,
        predictors: Vec::new(),
    };
    (info, timers)
}

/// Suffix of the Fig. 7 row of a learned kind fed the data set's MP labels instead of its
/// fold's recognizer (`transformer_oracle_mp`): the ablation of perfect labels.
pub const ORACLE_MP_SUFFIX: &str = "_oracle_mp";

/// Fig. 7's rows of `pred` on a trial of fold `held_out`: (method, horizon source). A kind
/// without a learned model is one row; a learned kind runs only where its fold has a model,
/// and one that takes MP labels runs twice, under its own name with the fold's recognizer (as
/// live) and as `<kind>_oracle_mp` with the data set's labels. Without a recognizer for the
/// fold only the second runs.
fn fig7_rows(plan: &EvalPlan, pred: &ShortTermKind, held_out: u32) -> Vec<(String, Option<HorizonSource>)> {
    let Some(input) = pred.horizon else { return vec![(pred.name.to_string(), None)] };
    let Some(src) = plan.horizon_sources.get(&(pred.name.to_string(), held_out)) else { return Vec::new() };
    if !input.use_mp {
        return vec![(pred.name.to_string(), Some(src.clone()))];
    }
    let oracle = HorizonSource { recognizer: None, ..src.clone() };
    let mut rows = Vec::new();
    if src.recognizer.is_some() {
        rows.push((pred.name.to_string(), Some(src.clone())));
    }
    rows.push((format!("{}{ORACLE_MP_SUFFIX}", pred.name), Some(oracle)));
    rows
}

/// The predictors' tuning replays ([`crate::predictor_tuning`]) on `profiles`, with network seeds
/// of their own streams, offset by [`TUNING_SEED_OFFSET`] like the timers' tuning seeds so that
/// no test run's losses are seen: trial `i` under profile `p` draws
/// `seed · 1 000 003 + 100 (i + 1) + p + 2⁴⁰`, which no timer-tuning seed
/// (`… + 100 j + 99 + 2⁴⁰`) equals while there are fewer than 99 profiles.
pub fn tuning_setup(
    stream: StreamSpec,
    profiles: Vec<NamedProfile>,
    base: &PatientConfig,
    seed: u64,
    threads: usize,
) -> TuningSetup {
    TuningSetup {
        stream,
        profiles,
        seed_of: |seed, trial, profile| {
            network_seed(seed, trial, TUNING_SEED_STREAM + 1 + profile).wrapping_add(TUNING_SEED_OFFSET)
        },
        seed,
        t_max_ns: (base.controller.t_max_ms * 1e6) as u64,
        max_replay_s: crate::predictor_tuning::MAX_REPLAY_S,
        threads,
    }
}

/// Every predictor kind the plan runs, with its constants tuned on each fold's training trials
/// ([`crate::predictor_tuning`]; the kinds without constants, and every kind when
/// `plan.tune_predictors` is off or a fold has no training trials, keep `plan.base`'s).
/// A horizon-driven kind's fallback Kalman filter takes the fold's tuned Kalman constants.
/// Returns, per fold, the predictor configuration of each kind by name; records the choices
/// in `infos`.
fn tune_fold_predictors(
    ds: &Dataset,
    folds: &[Fold],
    plan: &EvalPlan,
    infos: &mut [FoldInfo],
) -> Vec<BTreeMap<&'static str, PredictorConfig>> {
    let mut kinds: Vec<&'static ShortTermKind> = Vec::new();
    if plan.fig7 {
        kinds.extend(plan.fig7_predictors.iter().copied());
    }
    if plan.table2 {
        kinds.extend(plan.table2_predictors.iter().copied());
    }
    if kinds.iter().any(|k| k.horizon.is_some()) {
        kinds.push(&registry::KALMAN);
    }
    // In the registry's order, so that a group two kinds share is tuned with the first.
    kinds.sort_by_key(|k| registry::SHORT_TERM_KINDS.iter().position(|r| r.name == k.name));
    kinds.dedup_by_key(|k| k.name);
    let setup = tuning_setup(plan.stream, plan.loss_profiles.clone(), &plan.base, plan.seed, plan.threads);
    let memo = ReplayMemo::default();
    let mut out = Vec::new();
    for (f, info) in folds.iter().zip(infos.iter_mut()) {
        let mut by_kind: BTreeMap<&'static str, PredictorConfig> = BTreeMap::new();
        for &kind in &kinds {
            let base = PredictorConfig { short_term: kind, ..plan.base.predictor.clone() };
            let known: Vec<TunedConstant> = info.predictors.iter().flat_map(|p| p.constants.iter().cloned()).collect();
            let tuned = plan
                .tune_predictors
                .then(|| tune_predictor(ds, &f.train, (kind, &base), &known, &setup, &memo))
                .flatten();
            if let Some((cfg, t)) = tuned {
                tracing::info!(
                    held_out = f.held_out_trial,
                    kind = kind.name,
                    objective = t.objective,
                    "predictor tuned"
                );
                info.predictors.push(t);
                by_kind.insert(kind.name, cfg);
            } else {
                by_kind.insert(kind.name, base);
            }
        }
        let kalman = by_kind.get(registry::KALMAN.name).map(|c| c.kalman.clone());
        for cfg in by_kind.values_mut().filter(|c| c.short_term.horizon.is_some()) {
            if let Some(k) = &kalman {
                cfg.kalman = k.clone();
            }
        }
        out.push(by_kind);
    }
    out
}

/// Runs the plan on the data set; `progress(done, total, trial name)` after each trial.
pub fn evaluate(ds: &Dataset, plan: &EvalPlan, progress: &(dyn Fn(usize, usize, &str) + Sync)) -> EvalResults {
    let wall = Instant::now();
    let n = ds.trials.len();
    let period_ns = plan.base.control_period_us * 1000;
    let t2_profile = table2_profile(&table2_base_profile(&plan.loss_profiles), plan.table2_in_order);

    // Phase 1: per-trial maxima and tuning gaps.
    let phase1: Vec<([[f64; COMMAND_AXES]; ARM_COUNT], Vec<GapRecord>)> = parallel(n, plan.threads, |i| {
        let stream = TrialStream::from_trial(&ds.trials[i], &plan.stream);
        let maxima = command_axis_maxima(&stream.commands);
        if !plan.table2 {
            return (maxima, Vec::new());
        }
        let mut p = t2_profile.clone();
        p.seed = network_seed(plan.seed, i, TUNING_SEED_STREAM).wrapping_add(TUNING_SEED_OFFSET);
        let d = Delivery::through(&stream, &p);
        (maxima, gap_records(&stream, &d, &monitor_for(&stream, &plan.base), period_ns))
    });

    // Phase 2: per fold, on its training trials only.
    let folds = ds.loso_folds();
    let mut fold_of_trial = vec![0usize; n];
    for (fi, f) in folds.iter().enumerate() {
        for &t in &f.test {
            fold_of_trial[t] = fi;
        }
    }
    let tuned_folds: Vec<(FoldInfo, FoldTimers)> =
        parallel(folds.len(), plan.threads, |fi| tune_fold_timers(&folds[fi], &phase1, plan, period_ns));
    let (mut fold_infos, fold_timers): (Vec<FoldInfo>, Vec<_>) = tuned_folds.into_iter().unzip();
    let fold_predictors = tune_fold_predictors(ds, &folds, plan, &mut fold_infos);

    // Phase 3: closed-loop runs.
    let done = AtomicUsize::new(0);
    type TrialOut = (
        Vec<(CellKey, Cell)>,
        Option<(BTreeMap<String, Vec<TimerTracePoint>>, Vec<(u64, f64, Option<f64>)>)>,
        Option<Vec<GapRecord>>,
    );
    let per_trial: Vec<TrialOut> = parallel(n, plan.threads, |i| {
        let stream = TrialStream::from_trial(&ds.trials[i], &plan.stream);
        let mut cells = Vec::new();
        let sample_s = plan.session.sample_period_ms as f64 / 1e3;
        let run = |cfg: &PatientConfig, delivery: &Delivery, opts: &SessionOptions, key: &CellKey| {
            let r = run_session(&stream, delivery, cfg, opts);
            if let Some((_, dir)) = plan.record_trial.as_ref().filter(|(t, _)| *t == i) {
                let protocol = plan.stream.protocol.name();
                let path = dir.join(format!("{}_{protocol}_{}_{}_{}.mcap", stream.name, key.0, key.1, key.2));
                let meta = BTreeMap::from([
                    ("trial".to_string(), stream.name.clone()),
                    ("protocol".to_string(), plan.stream.describe()),
                    ("experiment".to_string(), key.0.clone()),
                    ("network".to_string(), key.1.clone()),
                    ("method".to_string(), key.2.clone()),
                    ("seed".to_string(), plan.seed.to_string()),
                    ("virtual_time".to_string(), "true".to_string()),
                ]);
                if let Err(e) = crate::record::write_run(&path, meta, &r) {
                    tracing::error!(path = %path.display(), %e, "could not record the run");
                }
            }
            let cell = Cell {
                deviation: path_deviation(&r.samples, sample_s, ds.trials[i].labels.is_some()),
                detection: r.detection.clone(),
                cycles: r.cycles,
                trigger_deviation: r.trigger_deviation,
                horizon: r.horizon,
                mp_feed: r.mp_feed,
                runs: 1,
                simulated_s: r.simulated_s,
                wall_s: r.wall_s,
                predicted: r.counters.predicted,
                estops: r.estops as u64,
                packets: stream.packet_count() as u64,
                dropped: delivery.dropped.iter().filter(|d| **d).count() as u64,
            };
            (cell, r.timer_trace)
        };
        let fold_predictors = &fold_predictors[fold_of_trial[i]];
        let predictor_of = |kind: &'static ShortTermKind| {
            fold_predictors
                .get(kind.name)
                .cloned()
                .unwrap_or_else(|| PredictorConfig { short_term: kind, ..plan.base.predictor.clone() })
        };
        let mut paper = plan.base.clone();
        paper.controller.monitor = monitor_for(&stream, &plan.base);
        paper.timer.min_margin_ms = 0.0; // the paper's timers exactly (module docs of timer)
        if plan.fig7 {
            let mut profiles = vec![lossless()];
            profiles.extend(plan.loss_profiles.iter().cloned());
            for (pi, np) in profiles.iter().enumerate() {
                let mut p = np.profile.clone();
                p.seed = network_seed(plan.seed, i, pi);
                let delivery = Delivery::through(&stream, &p);
                for &pred in &plan.fig7_predictors {
                    let mut cfg = paper.clone();
                    cfg.timer.kind = &registry::MEDIAN_STD;
                    cfg.predictor = predictor_of(pred);
                    for (method, horizon_source) in fig7_rows(plan, pred, ds.trials[i].trial) {
                        let opts = SessionOptions { horizon_source, ..plan.session.clone() };
                        let key: CellKey = ("fig7".into(), np.name.clone(), method);
                        let (cell, _) = run(&cfg, &delivery, &opts, &key);
                        cells.push((key, cell));
                    }
                }
            }
        }
        let mut fig8 = None;
        let mut table2_gaps = None;
        if plan.table2 {
            let mut p = t2_profile.clone();
            p.seed = network_seed(plan.seed, i, TABLE2_SEED_STREAM);
            let delivery = Delivery::through(&stream, &p);
            table2_gaps = Some(gap_records(&stream, &delivery, &paper.controller.monitor, period_ns));
            let traced = i == plan.fig8_trial;
            let mut traces = BTreeMap::new();
            for (k, &pred) in plan.table2_predictors.iter().enumerate() {
                let mut opts = plan.session.clone();
                if pred.horizon.is_some() {
                    let fold_model = plan.horizon_sources.get(&(pred.name.to_string(), ds.trials[i].trial));
                    let Some(src) = fold_model else { continue };
                    opts.horizon_source = Some(src.clone());
                }
                let traced = traced && k == 0;
                if traced {
                    opts.timer_trace_s = Some(plan.fig8_window_s);
                }
                for (name, timer) in table2_timers(&paper.timer, &fold_timers[fold_of_trial[i]]) {
                    let mut cfg = paper.clone();
                    cfg.timer = timer;
                    cfg.predictor = predictor_of(pred);
                    let key: CellKey = (table2_experiment(k, pred), TABLE2_NETWORK.into(), name.into());
                    let (cell, trace) = run(&cfg, &delivery, &opts, &key);
                    if traced {
                        traces.insert(name.to_string(), trace);
                    }
                    cells.push((key, cell));
                }
            }
            if traced {
                let mut recv: Vec<Option<f64>> = vec![None; stream.len()];
                for &(t, s) in &delivery.arrivals {
                    if let Some(slot) = recv.get_mut(s as usize) {
                        slot.get_or_insert(t as f64 / 1e6);
                    }
                }
                let (a, b) = plan.fig8_window_s;
                let packets = stream
                    .packets()
                    .map(|s| (s as u64, stream.send_ns(s) as f64 / 1e6, recv[s]))
                    .filter(|p| p.1 >= a * 1e3 - 200.0 && p.1 < b * 1e3)
                    .collect();
                fig8 = Some((traces, packets));
            }
        }
        let k = done.fetch_add(1, Ordering::Relaxed) + 1;
        progress(k, n, &stream.name);
        (cells, fig8, table2_gaps)
    });

    // Phase 4: pool.
    let mut res = EvalResults { folds: fold_infos, ..Default::default() };
    let mut all_gaps: Vec<GapRecord> = Vec::new();
    for (i, (cells, fig8, gaps)) in per_trial.into_iter().enumerate() {
        all_gaps.extend(gaps.unwrap_or_default());
        for (key, c) in cells {
            res.simulated_s += c.simulated_s;
            res.cells.entry(key).or_default().add(&c);
        }
        if let Some((traces, packets)) = fig8 {
            res.fig8_traces = traces;
            res.fig8_packets = packets;
            res.fig8_trial_name = format!("{}_T{:02}", ds.trials[i].subject, ds.trials[i].trial);
        }
    }
    if plan.table2 {
        res.constant_wait = constant_wait_curve(&all_gaps, period_ns);
        res.gap_durations_ms = gap_durations_ms(&all_gaps);
    }
    res.wall_s = wall.elapsed().as_secs_f64();
    res
}
