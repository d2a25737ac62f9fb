//! Output of an evaluation under one or both protocols (`crate::protocol`): `results.md`
//! (every table, each naming its protocol, with the paper's numbers beside ours and the data
//! set named), `fig7.csv`, `table2.csv`, `fig8_timers.csv`, `fig8_packets.csv` (each row ends
//! with its `protocol` and its network's loss `semantics`), `summary.json` (data set,
//! manifest, seeds, folds, tuned constants, timings, per protocol) and, when a TrueType font
//! is found, `fig7_<protocol>.png` and `fig8_<protocol>.png`.
//!
//! Fonts: PNG text is drawn with a TTF read at run time: `TELEOP_PLOT_FONT` if set, else the
//! first of a few common system paths (DejaVu, Liberation, Arial). Without one the PNGs are
//! skipped with a warning that says what to set; tables and CSVs are always written.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use plotters::prelude::*;
use serde_json::json;
use teleop_data::dataset::Dataset;
use teleop_data::durations::{dataset_durations_s, real_label_durations_s, table1_mean_s, DurationStats};
use teleop_protocol::task::MotionPrimitive;
use thiserror::Error;

use crate::detection::DetectionCounts;
use crate::experiments::{Cell, EvalResults, TABLE2_NETWORK};
use crate::protocol::StreamSpec;

#[derive(Debug, Error)]
pub enum ReportError {
    #[error("writing {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("drawing {path}: {message}")]
    Plot { path: PathBuf, message: String },
}

/// The paper's Table II (Mean, Median, Median+Std, Adaptive): FPR, FNR, F1, latency ms, RMSE mm.
pub const PAPER_TABLE2: [(&str, [f64; 5]); 4] = [
    ("mean", [0.000, 0.33, 0.88, 131.0, 12.34]),
    ("median", [0.270, 0.02, 0.79, 85.0, 8.09]),
    ("median_std", [0.002, 0.26, 0.75, 115.0, 9.21]),
    ("adaptive", [0.008, 0.19, 0.83, 94.0, 3.62]),
];

/// What the paper reports for Fig. 7 (read from its text; the figure has no table).
pub const PAPER_FIG7: &str = "No recovery: up to ~26 mm at 50 % loss, rising monotonically with the loss rate for \
all six MPs, worst in Touch and Untouch. Kalman filter: 25–35 % lower on average, residual spikes of 6–11.7 mm. \
Transformer: worst case < 4.5 mm, < 2 mm for loss ≤ 25 %.";

/// The MPs shown in Fig. 7, in task order.
pub const FIG7_MPS: [MotionPrimitive; 6] = [
    MotionPrimitive::TouchGrasperPeg,
    MotionPrimitive::GraspGrasperPeg,
    MotionPrimitive::UntouchPegPole,
    MotionPrimitive::TouchPegPole,
    MotionPrimitive::ReleaseGrasperPeg,
    MotionPrimitive::UntouchGrasperPeg,
];

/// A row of Fig. 7's tables: one MP, the task's MPs pooled (Idle apart), every pair pooled
/// (Idle included, the row older results have).
#[derive(Clone, Copy, Debug)]
enum Fig7Row {
    Mp(MotionPrimitive),
    TaskMps,
    All,
}

impl Fig7Row {
    fn name(self) -> &'static str {
        match self {
            Fig7Row::Mp(mp) => mp.label(),
            Fig7Row::TaskMps => "task MPs",
            Fig7Row::All => "all MPs",
        }
    }

    fn errors(self, d: &crate::path::PathDeviation) -> crate::path::ErrorSums {
        match self {
            Fig7Row::Mp(mp) => d.by_mp.get(&mp).copied().unwrap_or_default(),
            Fig7Row::TaskMps => d.task_mps(),
            Fig7Row::All => d.all,
        }
    }
}

/// How the data set and run are described in every output.
#[derive(Clone, Debug)]
pub struct RunDescription {
    pub dataset_root: PathBuf,
    pub synthetic: bool,
    pub manifest: serde_json::Value,
    pub trials: usize,
    pub seed: u64,
    pub table2_predictor: String,
    pub threads: usize,
    pub command: String,
    /// Each Fig. 7 network and its loss model with the reading of eq. 7–8 it uses, e.g.
    /// `("loss-25", "markov_lomax (ours)")`.
    pub loss_models: Vec<(String, String)>,
    /// Table II's loss model, likewise.
    pub table2_loss_model: String,
    /// Each network's `semantics` column (see [`RunDescription::semantics_of`]), Table II's
    /// included.
    pub network_semantics: Vec<(String, String)>,
    /// The data set's MP durations beside Table I and the real label files ([`duration_rows`]).
    pub durations: Vec<DurationRow>,
    /// What the data set's loader counted or skipped ([`teleop_data::dataset::Dataset::load_notes`]).
    pub load_notes: Vec<String>,
}

/// One MP's durations: the data set's, the paper's Table I mean, the real label files'.
#[derive(Clone, Debug)]
pub struct DurationRow {
    pub mp: MotionPrimitive,
    pub table1_mean_s: Option<f64>,
    pub dataset: Option<DurationStats>,
    pub real: Option<DurationStats>,
}

/// [`DurationRow`]s of Fig. 7's MPs for `ds`.
pub fn duration_rows(ds: &Dataset) -> Vec<DurationRow> {
    FIG7_MPS
        .iter()
        .map(|&mp| DurationRow {
            mp,
            table1_mean_s: table1_mean_s(mp),
            dataset: DurationStats::of(&dataset_durations_s(ds, mp)),
            real: DurationStats::of(&real_label_durations_s(mp)),
        })
        .collect()
}

/// How the data set's MP durations compare with Table I and the real label files.
fn durations_section(run: &RunDescription) -> String {
    let mut md = String::new();
    if run.durations.iter().all(|r| r.dataset.is_none()) {
        return md;
    }
    let _ = writeln!(
        md,
        "## The data set's MP durations beside Table I and the four real DESK label files\n\n\
         Seconds per contiguous run of the MP on one arm (`teleop_data::durations`). Table I gives means \
         only (its per-grasper rows averaged); the four real label files are four trials, so their tails are \
         rough. The spread that matters for recovery is p90 / median: a long Touch is where losses pile up.\n"
    );
    let _ = writeln!(
        md,
        "| MP | Table I mean | data set mean | median | p90 | p90 / median | runs | real mean | real median | real p90 / median | real runs |"
    );
    let _ = writeln!(md, "|---|---|---|---|---|---|---|---|---|---|---|");
    let st = |s: &Option<DurationStats>| {
        s.map_or("– | – | – | – | –".to_string(), |s| {
            format!(
                "{:.2} | {:.2} | {:.2} | {:.2} | {}",
                s.mean_s,
                s.median_s,
                s.p90_s,
                s.p90_over_median(),
                s.segments
            )
        })
    };
    let real = |s: &Option<DurationStats>| {
        s.map_or("– | – | – | –".to_string(), |s| {
            format!("{:.2} | {:.2} | {:.2} | {}", s.mean_s, s.median_s, s.p90_over_median(), s.segments)
        })
    };
    for r in &run.durations {
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} |",
            r.mp.label(),
            r.table1_mean_s.map_or("–".into(), |v| format!("{v:.2}")),
            st(&r.dataset),
            real(&r.real)
        );
    }
    let _ = writeln!(md);
    md
}

fn write(path: &Path, text: &str) -> Result<(), ReportError> {
    std::fs::write(path, text).map_err(|source| ReportError::Io { path: path.into(), source })
}

fn f(v: f64, digits: usize) -> String {
    if v.is_finite() {
        format!("{v:.digits$}")
    } else {
        "–".into()
    }
}

/// A cell's JSON with its horizon counters, for the learned predictor's cells only (the
/// others stay as they were).
fn with_horizon(mut cell: serde_json::Value, c: &Cell) -> serde_json::Value {
    if let Some(map) = cell.as_object_mut() {
        if let Some(h) = &c.horizon {
            map.insert("horizon".into(), json!(h));
        }
        if let Some(m) = &c.mp_feed {
            map.insert("mp_feed".into(), json!(m));
        }
    }
    cell
}

/// How often the learned rows' MP labels were wrong (`eval::horizon_feed`): the recognizer's,
/// or the data set's labels held through the gaps (`…_oracle_mp`).
fn mp_feed_section(md: &mut String, res: &EvalResults, exp: &str, nets: &[String], methods: &[String]) {
    let fed: Vec<&String> = methods
        .iter()
        .filter(|m| nets.iter().any(|n| cell(res, exp, n, m).is_some_and(|c| c.mp_feed.is_some())))
        .collect();
    if fed.is_empty() {
        return;
    }
    let _ = writeln!(
        md,
        "\nMP labels the learned predictor was given, against the data set's label at the same time: per cent of the \
         labelled arm-frames wrong, all / in Short-Term Recovery (the gaps it fills). `transformer` reads the fold's \
         recognizer online on the measured poses, as live; `…_oracle_mp` the data set's labels, held from the newest \
         real packet through a gap.\n"
    );
    let _ = writeln!(md, "| method |{}", nets.iter().map(|n| format!(" {n} |")).collect::<String>());
    let _ = writeln!(md, "|---|{}", "---|".repeat(nets.len()));
    for m in fed {
        let mut row = format!("| {m} |");
        for n in nets {
            let text = cell(res, exp, n, m).and_then(|c| c.mp_feed).map_or("–".into(), |x| {
                format!("{} / {}", f(100.0 * x.wrong_fraction(), 1), f(100.0 * x.wrong_in_recovery_fraction(), 1))
            });
            let _ = write!(row, " {text} |");
        }
        let _ = writeln!(md, "{row}");
    }
    let _ = writeln!(md);
}

/// Networks and methods of an experiment, in first-seen order of the cell keys.
fn axes_of(res: &EvalResults, exp: &str) -> (Vec<String>, Vec<String>) {
    let mut nets = Vec::new();
    let mut methods = Vec::new();
    for (e, n, m) in res.cells.keys() {
        if e == exp {
            if !nets.contains(n) {
                nets.push(n.clone());
            }
            if !methods.contains(m) {
                methods.push(m.clone());
            }
        }
    }
    (nets, methods)
}

fn cell<'a>(res: &'a EvalResults, exp: &str, net: &str, method: &str) -> Option<&'a Cell> {
    res.cells.get(&(exp.to_string(), net.to_string(), method.to_string()))
}

/// One protocol's results.
#[derive(Debug)]
pub struct ProtocolResults {
    pub spec: StreamSpec,
    pub results: EvalResults,
}

impl RunDescription {
    /// The `semantics` column of a network: the reading of eq. 7–8 of its Markov/Lomax loss
    /// model, else its loss model's name (`none`, `bernoulli`).
    pub fn semantics_of(&self, network: &str) -> &str {
        self.network_semantics.iter().find(|(n, _)| n == network).map_or("", |(_, s)| s.as_str())
    }
}

/// The CSV files, one text each, filled protocol by protocol.
#[derive(Default)]
struct Csvs {
    fig7: String,
    table2: String,
    fig8_timers: String,
    fig8_packets: String,
}

/// Writes every output under `dir`; returns the files written.
pub fn write_all(dir: &Path, runs: &[ProtocolResults], run: &RunDescription) -> Result<Vec<PathBuf>, ReportError> {
    std::fs::create_dir_all(dir).map_err(|source| ReportError::Io { path: dir.into(), source })?;
    let mut files = Vec::new();
    let mut md = header(runs, run);
    let mut csv = Csvs {
        fig7: "network,measured_loss,method,mp,position_rmse_mm,orientation_rmse_rad,segments,pairs,predicted_commands,protocol,semantics\n".into(),
        table2: format!("{TABLE2_CSV_HEADER}\n"),
        fig8_timers: "timer,t_ms,t_switch_ms,t_expected_ms,since_last_packet_ms,triggered,protocol,semantics\n".into(),
        fig8_packets: "seq,send_ms,recv_ms,lost,protocol,semantics\n".into(),
    };
    for p in runs {
        fig7_section(&mut md, &mut csv.fig7, p, run);
        table2_section(&mut md, &mut csv.table2, p, run);
        fig8_section(&mut md, &mut csv, p, run);
    }
    let any = |exp: &str| runs.iter().any(|p| p.results.cells.keys().any(|k| k.0 == exp));
    let wanted = [
        ("fig7.csv", any("fig7"), &csv.fig7),
        ("table2.csv", any("table2"), &csv.table2),
        ("fig8_timers.csv", runs.iter().any(|p| !p.results.fig8_traces.is_empty()), &csv.fig8_timers),
        ("fig8_packets.csv", runs.iter().any(|p| !p.results.fig8_traces.is_empty()), &csv.fig8_packets),
    ];
    for (name, present, text) in wanted {
        if present {
            let p = dir.join(name);
            write(&p, text)?;
            files.push(p);
        }
    }
    files.extend(plot_all(dir, runs, run)?);
    let p = dir.join("results.md");
    write(&p, &md)?;
    files.push(p);
    let p = dir.join("summary.json");
    write(&p, &serde_json::to_string_pretty(&summary(runs, run)).unwrap_or_default())?;
    files.push(p);
    Ok(files)
}

/// The top of `results.md`: data set, command, speed, protocols.
fn header(runs: &[ProtocolResults], run: &RunDescription) -> String {
    let mut md = String::new();
    let data_kind = if run.synthetic { "SYNTHETIC" } else { "real" };
    let (simulated_s, wall_s) =
        runs.iter().fold((0.0, 0.0), |(s, w), p| (s + p.results.simulated_s, w + p.results.wall_s));
    let _ = writeln!(md, "# Evaluation results\n");
    let _ = writeln!(
        md,
        "Data set: **{data_kind}**, `{}` ({} trials); seed {}; {} worker threads.\n\
         Command: `{}`\n\n\
         Virtual time: {:.0} s simulated in {:.1} s wall, **{:.0}× real time**.\n",
        run.dataset_root.display(),
        run.trials,
        run.seed,
        run.threads,
        run.command,
        simulated_s,
        wall_s,
        simulated_s / wall_s.max(1e-9)
    );
    let _ = writeln!(md, "Manifest: `{}`\n", run.manifest);
    if run.synthetic {
        let _ = writeln!(
            md,
            "> The data set is synthetic (generated by this project); the numbers show the method's behaviour on \
             it, not on surgeons' data. The paper's numbers are from the real DESK/COMPASS data.\n"
        );
    }
    let _ = writeln!(md, "Protocols (`eval::protocol`; each table names its own):\n");
    for p in runs {
        let _ = writeln!(md, "- {}", p.spec.describe());
    }
    let _ = writeln!(md);
    let models: Vec<String> = run.loss_models.iter().map(|(n, m)| format!("`{n}` {m}")).collect();
    let _ = writeln!(md, "Loss models (semantics of eq. 7–8 in brackets): {}.\n", models.join(", "));
    md.push_str(&durations_section(run));
    md
}

/// `(protocol, semantics)` as the last two CSV fields of a row.
fn tail(p: &ProtocolResults, run: &RunDescription, net: &str) -> String {
    format!("{},{}", p.spec.protocol, run.semantics_of(net))
}

/// Fig. 7 of one protocol.
fn fig7_section(md: &mut String, csv: &mut String, p: &ProtocolResults, run: &RunDescription) {
    let res = &p.results;
    let (nets, methods) = axes_of(res, "fig7");
    if nets.is_empty() {
        return;
    }
    let _ =
        writeln!(md, "## Fig. 7, {} protocol: path deviation per MP (position RMSE after DTW, mm)\n", p.spec.protocol);
    let _ = writeln!(
        md,
        "Protocol {}. Each MP's deviation is measured relative to the pose at its start (see `eval::path`). \
         Timer: Median+Std without margin floor. Paired: every method sees the same losses.\n",
        p.spec.describe()
    );
    for m in &methods {
        let _ = writeln!(md, "### {m}\n");
        let mut header = String::from("| MP |");
        let mut rule = String::from("|---|");
        for n in &nets {
            if let Some(c) = cell(res, "fig7", n, m) {
                let _ = write!(header, " {n} ({:.1} %) |", c.measured_loss() * 100.0);
                rule.push_str("---|");
            }
        }
        let _ = writeln!(md, "{header}\n{rule}");
        // An MP no trial labels (an unlabelled data set) has no row, nor has `task MPs`; the
        // pooled `all MPs` row stays.
        let labelled = |mp: MotionPrimitive| {
            nets.iter().any(|n| cell(res, "fig7", n, m).is_some_and(|c| c.deviation.by_mp.contains_key(&mp)))
        };
        let any_label = FIG7_MPS.iter().chain([&MotionPrimitive::Idle]).any(|mp| labelled(*mp));
        let rows = FIG7_MPS.iter().map(|m| Fig7Row::Mp(*m)).chain([
            Fig7Row::TaskMps,
            Fig7Row::Mp(MotionPrimitive::Idle),
            Fig7Row::All,
        ]);
        for r in rows {
            match r {
                Fig7Row::Mp(mp) if !labelled(mp) => continue,
                Fig7Row::TaskMps if !any_label => continue,
                _ => {}
            }
            let name = r.name();
            let mut row = format!("| {name} |");
            for n in &nets {
                let Some(c) = cell(res, "fig7", n, m) else { continue };
                let e = r.errors(&c.deviation);
                let _ = write!(row, " {} |", f(e.position_rmse_mm(), 2));
                let _ = writeln!(
                    csv,
                    "{n},{:.5},{m},\"{}\",{},{},{},{},{},{}",
                    c.measured_loss(),
                    name,
                    f(e.position_rmse_mm(), 4),
                    f(e.orientation_rmse_rad(), 5),
                    e.segments,
                    e.pairs,
                    c.predicted,
                    tail(p, run, n)
                );
            }
            let _ = writeln!(md, "{row}");
        }
        let _ = writeln!(md);
    }
    let _ = writeln!(md, "Paper (real data, paper protocol): {PAPER_FIG7}\n");
    mp_feed_section(md, res, "fig7", &nets, &methods);
    tuned_predictors(md, res);
}

/// The predictors' constants per fold (`eval::predictor_tuning`).
fn tuned_predictors(md: &mut String, res: &EvalResults) {
    if res.folds.iter().all(|f| f.predictors.is_empty()) {
        let _ = writeln!(
            md,
            "Predictor constants: as configured (not tuned: `--untuned-predictors`, or no training trials).\n"
        );
        return;
    }
    let _ = writeln!(
        md,
        "Predictor constants tuned per fold on its training trials only (`eval::predictor_tuning`: an open-loop \
         replay under every loss profile above with seeds no test run uses; objective the mean error over the \
         task's MPs relative to holding still, position and orientation alike, so hold scores 1; a constant still \
         on its widened grid's edge is in bold). The transformer's fallback Kalman filter takes the fold's Kalman \
         constants.\n"
    );
    let _ = writeln!(md, "| held-out trial | kind | constants | objective (hold = 1) | candidates |");
    let _ = writeln!(md, "|---|---|---|---|---|");
    for fo in &res.folds {
        for t in &fo.predictors {
            let constants: Vec<String> = t
                .constants
                .iter()
                .map(|c| {
                    if c.on_edge {
                        format!("**{} = {}**", c.name, c.value)
                    } else {
                        format!("{} = {}", c.name, c.value)
                    }
                })
                .collect();
            let _ = writeln!(
                md,
                "| T{:02} | {} | {} | {:.3} | {} |",
                fo.held_out_trial,
                t.kind,
                constants.join(", "),
                t.objective,
                t.candidates
            );
        }
    }
    let _ = writeln!(md);
}

const TABLE2_CSV_HEADER: &str = "timer,fpr,fnr,f1,latency_ms,position_rmse_mm,orientation_rmse_rad,tp,fp,fn,tn,masked,measured_loss,paper_fpr,paper_fnr,paper_f1,paper_latency_ms,paper_rmse_mm,per_cycle_fpr,per_cycle_fnr,per_cycle_f1,fn_cycles,tn_cycles,trigger_position_rmse_mm,trigger_orientation_rmse_rad,trigger_episodes,empty_because,predictor,protocol,semantics";

/// A CSV field that is empty when `v` has no value (see the row's `empty_because`).
fn opt(v: Option<f64>, digits: usize) -> String {
    v.filter(|v| v.is_finite()).map_or(String::new(), |v| format!("{v:.digits$}"))
}

/// A Markdown cell: the value, or `–` when it has none.
fn opt_md(v: Option<f64>, digits: usize) -> String {
    f(v.unwrap_or(f64::NAN), digits)
}

/// The values of one Table II row, under both definitions.
struct Table2Row<'a> {
    c: &'a Cell,
    /// Mean detection latency, when the timer fired on a loss.
    latency_ms: Option<f64>,
    trigger_pos_mm: Option<f64>,
    trigger_ori_rad: Option<f64>,
    empty_because: &'static str,
}

impl<'a> Table2Row<'a> {
    fn new(c: &'a Cell) -> Self {
        let triggers = c.detection.tp + c.detection.fp;
        let episodes = c.trigger_deviation.pairs > 0;
        Self {
            c,
            latency_ms: (c.detection.tp > 0).then(|| c.detection.mean_latency_ms()),
            trigger_pos_mm: episodes.then(|| c.trigger_deviation.position_rmse_mm()),
            trigger_ori_rad: episodes.then(|| c.trigger_deviation.orientation_rmse_rad()),
            empty_because: match (triggers, c.detection.tp) {
                (0, _) => "no triggers: no latency and no per-trigger RMSE",
                (_, 0) => "no true positive: no latency",
                _ => "",
            },
        }
    }
}

/// Table II of one protocol: ours (per gap, whole session) and the paper's definitions (per
/// cycle, per trigger), then the tuned constants and what an elapsed-time timer could reach.
fn table2_section(md: &mut String, csv: &mut String, p: &ProtocolResults, run: &RunDescription) {
    let res = &p.results;
    if !res.cells.keys().any(|k| k.0 == "table2") {
        return;
    }
    table2_tables(md, csv, p, run, ("table2", &run.table2_predictor));
    tuned_constants(md, res);
    constant_wait_bound(md, res);
    let mut others: Vec<&str> = res.cells.keys().filter_map(|k| k.0.strip_prefix("table2:")).collect();
    others.dedup();
    for kind in others {
        table2_tables(md, csv, p, run, (&format!("table2:{kind}"), kind));
    }
}

/// Table II's two tables for the cells of experiment `exp`, whose predictor is `predictor`.
fn table2_tables(
    md: &mut String,
    csv: &mut String,
    p: &ProtocolResults,
    run: &RunDescription,
    (exp, predictor): (&str, &str),
) {
    let res = &p.results;
    let (nets, methods) = axes_of(res, exp);
    let Some(net) = nets.first() else { return };
    let _ = writeln!(
        md,
        "## Table II, {} protocol, under `{predictor}`: switching timers at 25 % loss + 50 ms mean exponential delay\n",
        p.spec.protocol
    );
    let _ = writeln!(
        md,
        "Protocol {}. Short-term predictor: `{}`. Loss model: {}. `adaptive` and `median_c_sigma` are tuned \
         per fold on the training trials with one objective (`eval::tuning`); `adaptive_untuned` uses the \
         configured constants; `never_fire` never switches (the out-of-order fill only). A `–` has no value \
         under that definition (the CSV's `empty_because` says why).\n",
        p.spec.describe(),
        predictor,
        run.table2_loss_model
    );
    let _ = writeln!(
        md,
        "**Ours**: detection per gap between arrivals (`eval::detection`); RMSE of the whole session as in Fig. 7.\n"
    );
    let _ = writeln!(
        md,
        "| Timer | FPR | FNR | F1 | Latency (ms) | RMSE (mm) | Ori. RMSE (rad) | TP | FP | FN | TN | masked |"
    );
    let _ = writeln!(md, "|---|---|---|---|---|---|---|---|---|---|---|---|");
    let rows: Vec<(&String, Table2Row)> =
        methods.iter().filter_map(|m| cell(res, exp, net, m).map(|c| (m, Table2Row::new(c)))).collect();
    for (m, r) in &rows {
        let (c, d) = (r.c, &r.c.detection);
        let _ = writeln!(
            md,
            "| {m} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
            f(d.fpr(), 4),
            f(d.fnr(), 3),
            f(d.f1(), 3),
            opt_md(r.latency_ms, 1),
            f(c.deviation.all.position_rmse_mm(), 2),
            f(c.deviation.all.orientation_rmse_rad(), 4),
            d.tp,
            d.fp,
            d.fn_,
            d.tn,
            d.masked
        );
    }
    paper_definitions(md, &rows, p.spec.protocol);
    for (m, r) in &rows {
        let (c, d, y) = (r.c, &r.c.detection, &r.c.cycles);
        let paper = PAPER_TABLE2.iter().find(|p| p.0 == m.as_str()).map(|p| p.1);
        let pp = paper.map_or(",,,,".to_string(), |p| format!("{},{},{},{},{}", p[0], p[1], p[2], p[3], p[4]));
        let _ = writeln!(
            csv,
            "{m},{:.6},{:.6},{:.6},{},{:.4},{:.5},{},{},{},{},{},{:.5},{pp},{:.6},{:.6},{:.6},{},{},{},{},{},{},{predictor},{}",
            d.fpr(),
            d.fnr(),
            d.f1(),
            opt(r.latency_ms, 3),
            c.deviation.all.position_rmse_mm(),
            c.deviation.all.orientation_rmse_rad(),
            d.tp,
            d.fp,
            d.fn_,
            d.tn,
            d.masked,
            c.measured_loss(),
            y.fpr(d),
            y.fnr(d),
            y.f1(d),
            y.fn_cycles,
            y.tn_cycles,
            opt(r.trigger_pos_mm, 4),
            opt(r.trigger_ori_rad, 5),
            c.trigger_deviation.segments / 2,
            r.empty_because,
            tail(p, run, net)
        );
    }
    mp_feed_section(md, res, exp, &nets, &methods);
}

/// The second Table II: the paper's definitions, beside the paper's numbers.
fn paper_definitions(md: &mut String, rows: &[(&String, Table2Row)], protocol: crate::protocol::Protocol) {
    let _ = writeln!(
        md,
        "\n**The paper's definitions** (§IV-E2): TP and FP per trigger, FN per control cycle (1 kHz) with a loss \
         past `t_last + T_expected` and no trigger yet, TN per such cycle without one (the paper names no TN); \
         latency from the missed packet's expected arrival `t_last + T_expected` to the trigger, which is our \
         definition too; RMSE of the Short-Term Recovery episode after each trigger against the intended path, \
         both from their pose at the trigger, after DTW. The paper's numbers are beside ours only here{}.\n",
        if protocol == crate::protocol::Protocol::Paper {
            ", under the paper protocol"
        } else {
            "; they were measured under the paper protocol, not this one"
        }
    );
    let _ = writeln!(
        md,
        "| Timer | FPR | FNR | F1 | Latency (ms) | RMSE after trigger (mm) | Ori. (rad) | FN cycles | episodes | paper FPR / FNR / F1 / ms / mm |"
    );
    let _ = writeln!(md, "|---|---|---|---|---|---|---|---|---|---|");
    for (m, r) in rows {
        let (d, y) = (&r.c.detection, &r.c.cycles);
        let paper = PAPER_TABLE2.iter().find(|p| p.0 == m.as_str()).map(|p| p.1);
        let paper_md = paper.map_or("–".to_string(), |p| {
            format!("{:.3} / {:.2} / {:.2} / {:.0} / {:.2}", p[0], p[1], p[2], p[3], p[4])
        });
        let _ = writeln!(
            md,
            "| {m} | {} | {} | {} | {} | {} | {} | {} | {} | {paper_md} |",
            f(y.fpr(d), 4),
            f(y.fnr(d), 3),
            f(y.f1(d), 3),
            opt_md(r.latency_ms, 1),
            opt_md(r.trigger_pos_mm, 2),
            opt_md(r.trigger_ori_rad, 4),
            y.fn_cycles,
            r.c.trigger_deviation.segments / 2
        );
    }
}

/// The tuned constants per fold, under Table II.
fn tuned_constants(md: &mut String, res: &EvalResults) {
    let _ = writeln!(
        md,
        "\nTuned constants per fold (adaptive `c1`, `γ`, `δ`; Median + c·σ's `c`; training F1 / FPR; grid \
         widenings; a constant still on the grid's edge is flagged):\n"
    );
    let _ = writeln!(
        md,
        "| held-out trial | train trials | c1 | γ | δ | train F1 | train FPR | FPR ≤ bound | widened | c | c: train F1 | c: widened | on an edge |"
    );
    let _ = writeln!(md, "|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    for fo in &res.folds {
        let (t, m) = (&fo.tuning, &fo.median_c_sigma);
        let edges: Vec<String> = t.edges.iter().chain(&m.edges).cloned().collect();
        let _ = writeln!(
            md,
            "| T{:02} | {} | {} | {} | {} | {:.3} | {:.4} | {} | {} | {} | {:.3} | {} | {} |",
            fo.held_out_trial,
            fo.train_trials,
            t.c1,
            t.gamma,
            t.delta,
            t.train_f1,
            t.train_fpr,
            t.met_max_fpr,
            t.widenings,
            m.c1,
            m.train_f1,
            m.widenings,
            if edges.is_empty() { "no".to_string() } else { format!("**{}**", edges.join(", ")) }
        );
    }
    if res.folds.iter().any(|f| f.train_trials == 0) {
        let _ = writeln!(
            md,
            "\n**A fold with no training trials** (the data set has one trial number) keeps the configured \
             constants: nothing is tuned on its test trials, so `adaptive` equals `adaptive_untuned` there and \
             `median_c_sigma` runs `[timer.median_c_sigma] c`."
        );
    }
    let _ = writeln!(md);
}

/// The value at quantile `q` of `v` (sorted copy), or NaN for none.
fn quantile(v: &[f64], q: f64) -> f64 {
    teleop_stats::quantile::of(v, q).unwrap_or(f64::NAN)
}

/// What any timer that waits for a fixed time could reach on Table II's network: the F1
/// goal's feasibility, with numbers.
fn constant_wait_bound(md: &mut String, res: &EvalResults) {
    if res.constant_wait.is_empty() {
        return;
    }
    let (lost, late) = &res.gap_durations_ms;
    let best = |ok: &dyn Fn(&DetectionCounts) -> bool| {
        res.constant_wait
            .iter()
            .filter(|(_, c)| ok(c))
            .max_by(|a, b| a.1.f1().total_cmp(&b.1.f1()))
            .map(|(ms, c)| (*ms, c.clone()))
    };
    let _ = writeln!(
        md,
        "**Can a timer reach F1 ≥ 0.90 at FPR ≤ 0.01 on this network?** A switching timer sees only the time \
         since the newest packet and the monitor's statistics, which barely move on a stationary network, so a \
         gap whose next packet was lost is told from one whose next packet is merely late only by how long it \
         lasts. The yardstick is a timer that waits a fixed time, swept from 0.5 ms to 1 s on the test runs \
         (scored per gap, as ours); a statistics-driven wait differs from it mainly by the noise of its \
         estimates (compare the tuned rows above):\n"
    );
    let _ = writeln!(md, "| constant wait | wait (ms) | FPR | FNR | F1 |");
    let _ = writeln!(md, "|---|---|---|---|---|");
    let bounded: &dyn Fn(&DetectionCounts) -> bool = &|c| c.fpr() <= 0.01;
    for (name, b) in [("best with FPR ≤ 0.01", best(bounded)), ("best at any FPR", best(&|_| true))] {
        if let Some((ms, c)) = b {
            let _ = writeln!(md, "| {name} | {ms:.1} | {:.4} | {:.3} | {:.3} |", c.fpr(), c.fnr(), c.f1());
        }
    }
    let p99_late = quantile(late, 0.99);
    let beyond = lost.iter().filter(|d| **d > p99_late).count() as f64 / lost.len().max(1) as f64;
    // At FPR f with M late gaps per loss gap, F1 = 0.9 needs recall r = (0.9 / 1.1)(1 + f·M).
    let late_per_loss = late.len() as f64 / (lost.len() as f64).max(1.0);
    let needed_recall = 0.9 / 1.1 * (1.0 + 0.01 * late_per_loss);
    let need = if needed_recall > 1.0 {
        format!(
            "more than every loss ({:.2} of them), so the goal is out of reach at that FPR whatever the timer",
            needed_recall
        )
    } else {
        format!("{:.0} % of the losses", needed_recall * 100.0)
    };
    let _ = writeln!(
        md,
        "\nGap durations (ms), from the newest packet to the next one: lost next packet ({} gaps) median {:.1}, \
         p10 {:.1}, p90 {:.1}; late next packet ({} gaps) median {:.1}, p90 {:.1}, p99 {:.1}. With {:.1} late \
         gaps per loss gap, F1 ≥ 0.90 at FPR 0.01 needs a recall of {need}. A fixed wait that keeps FPR ≤ 0.01 \
         must outlast about 99 % of the late gaps, and only {:.1} % of the loss gaps outlast the late gaps' \
         99th percentile; a timer whose wait follows the statistics behaves like a fixed wait on a stationary \
         network. Reaching the goal needs information beyond arrival times: a transport that tells loss from \
         delay (sequence gaps acknowledged by the sender), or a network that keeps packets in order.\n",
        lost.len(),
        quantile(lost, 0.5),
        quantile(lost, 0.1),
        quantile(lost, 0.9),
        late.len(),
        quantile(late, 0.5),
        quantile(late, 0.9),
        p99_late,
        late_per_loss,
        beyond * 100.0,
    );
}

/// Fig. 8's data of one protocol.
fn fig8_section(md: &mut String, csv: &mut Csvs, p: &ProtocolResults, run: &RunDescription) {
    let res = &p.results;
    if res.fig8_traces.is_empty() {
        return;
    }
    let t = tail(p, run, TABLE2_NETWORK);
    for (name, tr) in &res.fig8_traces {
        for q in tr {
            let _ = writeln!(
                csv.fig8_timers,
                "{name},{:.3},{:.4},{:.4},{:.4},{},{t}",
                q.t_ns as f64 / 1e6,
                q.t_switch_ms,
                q.t_expected_ms,
                q.since_last_packet_ms,
                q.triggered as u8
            );
        }
    }
    for (s, send, recv) in &res.fig8_packets {
        let _ = writeln!(
            csv.fig8_packets,
            "{s},{send:.3},{},{},{t}",
            recv.map_or(String::new(), |r| format!("{r:.3}")),
            recv.is_none() as u8
        );
    }
    let _ = writeln!(
        md,
        "## Fig. 8, {} protocol: inter-arrival times and timers, trial {}\n\nSee `fig8_{}.png`, and the rows of \
         `fig8_timers.csv` and `fig8_packets.csv` with protocol `{}`.\n",
        p.spec.protocol, res.fig8_trial_name, p.spec.protocol, p.spec.protocol
    );
}

/// The PNG figures, per protocol (`fig7_<protocol>.png`, `fig8_<protocol>.png`).
fn plot_all(dir: &Path, runs: &[ProtocolResults], run: &RunDescription) -> Result<Vec<PathBuf>, ReportError> {
    let Some(font) = load_font() else {
        tracing::warn!(
            "no TrueType font found: PNG figures skipped; set TELEOP_PLOT_FONT=/path/to/font.ttf to draw them"
        );
        return Ok(Vec::new());
    };
    if plotters::style::register_font("sans-serif", FontStyle::Normal, font).is_err() {
        return Ok(Vec::new());
    }
    let mut files = Vec::new();
    for p in runs {
        let label = format!("{} protocol{}", p.spec.protocol, if run.synthetic { ", SYNTHETIC data" } else { "" });
        if p.results.cells.keys().any(|k| k.0 == "fig7") {
            let path = dir.join(format!("fig7_{}.png", p.spec.protocol));
            plot_fig7(&path, &p.results, &label)?;
            files.push(path);
        }
        if !p.results.fig8_traces.is_empty() {
            let path = dir.join(format!("fig8_{}.png", p.spec.protocol));
            plot_fig8(&path, &p.results, &label)?;
            files.push(path);
        }
    }
    Ok(files)
}

/// `summary.json`.
fn summary(runs: &[ProtocolResults], run: &RunDescription) -> serde_json::Value {
    let protocols: Vec<serde_json::Value> = runs
        .iter()
        .map(|p| {
            let res = &p.results;
            json!({
                "protocol": p.spec,
                "simulated_s": res.simulated_s,
                "wall_s": res.wall_s,
                "speed_vs_real_time": res.simulated_s / res.wall_s.max(1e-9),
                "folds": res.folds,
                "cells": res.cells.iter().map(|((e, n, m), c)| with_horizon(json!({
                    "experiment": e, "network": n, "method": m, "runs": c.runs,
                    "semantics": run.semantics_of(n),
                    "measured_loss": c.measured_loss(),
                    "position_rmse_mm": nan_to_null(c.deviation.all.position_rmse_mm()),
                    "orientation_rmse_rad": nan_to_null(c.deviation.all.orientation_rmse_rad()),
                    "detection": c.detection, "fpr": c.detection.fpr(), "fnr": c.detection.fnr(), "f1": c.detection.f1(),
                    "latency_ms": c.detection.mean_latency_ms(),
                    "predicted_commands": c.predicted, "estops": c.estops,
                    "simulated_s": c.simulated_s, "wall_s": c.wall_s,
                }), c)).collect::<Vec<_>>(),
            })
        })
        .collect();
    json!({
        "dataset": {"root": run.dataset_root, "synthetic": run.synthetic, "trials": run.trials, "manifest": run.manifest, "load_notes": run.load_notes},
        "seed": run.seed,
        "threads": run.threads,
        "command": run.command,
        "protocols": protocols,
    })
}

fn nan_to_null(v: f64) -> serde_json::Value {
    if v.is_finite() {
        json!(v)
    } else {
        serde_json::Value::Null
    }
}

pub(crate) fn load_font() -> Option<&'static [u8]> {
    let mut candidates: Vec<PathBuf> = std::env::var_os("TELEOP_PLOT_FONT").map(PathBuf::from).into_iter().collect();
    candidates.extend(
        [
            "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
            "/usr/share/fonts/TTF/DejaVuSans.ttf",
            "/usr/share/fonts/dejavu/DejaVuSans.ttf",
            "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
            "/Library/Fonts/Arial.ttf",
            "/System/Library/Fonts/Supplemental/Arial.ttf",
            "C:\\Windows\\Fonts\\arial.ttf",
        ]
        .iter()
        .map(PathBuf::from),
    );
    candidates.iter().find_map(|p| std::fs::read(p).ok()).map(|b| &*Box::leak(b.into_boxed_slice()))
}

pub(crate) fn plot_err(path: &Path, e: impl std::fmt::Display) -> ReportError {
    ReportError::Plot { path: path.into(), message: e.to_string() }
}

pub(crate) const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

/// Fig. 7: one panel per method; per MP a group of bars, one per loss rate.
fn plot_fig7(path: &Path, res: &EvalResults, label: &str) -> Result<(), ReportError> {
    let (nets, methods) = axes_of(res, "fig7");
    let nets: Vec<String> = nets.into_iter().filter(|n| n != "loss-00").collect();
    let methods: Vec<String> =
        methods.into_iter().filter(|m| nets.iter().any(|n| cell(res, "fig7", n, m).is_some())).collect();
    let value = |n: &str, m: &str, mp: MotionPrimitive| {
        cell(res, "fig7", n, m).and_then(|c| c.deviation.by_mp.get(&mp)).map_or(0.0, |e| e.position_rmse_mm()).max(0.0)
    };
    let mut y_max: f64 = 1.0;
    for n in &nets {
        for m in &methods {
            for mp in FIG7_MPS {
                let v = value(n, m, mp);
                if v.is_finite() {
                    y_max = y_max.max(v);
                }
            }
        }
    }
    let cols = methods.len().clamp(1, 2);
    let rows = methods.len().div_ceil(cols).max(1);
    let root = BitMapBackend::new(path, (760 * cols as u32, 40 + 420 * rows as u32)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| plot_err(path, e))?;
    let title = format!("Path deviation per MP and loss rate ({label})");
    let root = root.titled(&title, ("sans-serif", 22)).map_err(|e| plot_err(path, e))?;
    let panels = root.split_evenly((rows, cols));
    let groups = FIG7_MPS.len();
    let bars = nets.len().max(1);
    for (panel, m) in panels.iter().zip(&methods) {
        let mut chart = ChartBuilder::on(panel)
            .caption(m, ("sans-serif", 18))
            .margin(8)
            .x_label_area_size(70)
            .y_label_area_size(50)
            .build_cartesian_2d(0.0..groups as f64, 0.0..y_max * 1.1)
            .map_err(|e| plot_err(path, e))?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(4 * groups + 1)
            .x_label_formatter(&|x| {
                // Label only the group centres (x = i + 0.5).
                if (x - x.floor() - 0.5).abs() > 0.01 {
                    return String::new();
                }
                FIG7_MPS.get(x.floor() as usize).map_or(String::new(), |m| {
                    m.label().replace("(Grasper, Peg)", "(G,Pg)").replace("(Peg, Pole)", "(Pg,Po)")
                })
            })
            .x_label_style(("sans-serif", 11))
            .y_desc("position RMSE (mm)")
            .draw()
            .map_err(|e| plot_err(path, e))?;
        for (bi, n) in nets.iter().enumerate() {
            let color = PALETTE[bi % PALETTE.len()];
            let rects = FIG7_MPS.iter().enumerate().map(|(gi, mp)| {
                let x0 = gi as f64 + 0.1 + 0.8 * bi as f64 / bars as f64;
                let x1 = x0 + 0.8 / bars as f64 * 0.9;
                Rectangle::new([(x0, 0.0), (x1, value(n, m, *mp))], color.filled())
            });
            chart
                .draw_series(rects)
                .map_err(|e| plot_err(path, e))?
                .label(n.as_str())
                .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 12, y + 5)], color.filled()));
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .position(SeriesLabelPosition::UpperRight)
            .label_font(("sans-serif", 13))
            .draw()
            .map_err(|e| plot_err(path, e))?;
    }
    root.present().map_err(|e| plot_err(path, e))
}

/// A training run's loss per epoch: `(epoch, training loss, validation loss)`, as a PNG.
/// Without a font (see the module docs) nothing is drawn and a warning says so.
pub fn plot_loss_curve(path: &Path, title: &str, points: &[(f64, f64, f64)]) -> Result<(), ReportError> {
    let Some(font) = load_font() else {
        tracing::warn!("no TrueType font found: {} skipped; set TELEOP_PLOT_FONT", path.display());
        return Ok(());
    };
    if plotters::style::register_font("sans-serif", FontStyle::Normal, font).is_err() || points.is_empty() {
        return Ok(());
    }
    let root = BitMapBackend::new(path, (720, 420)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| plot_err(path, e))?;
    let x1 = points.iter().map(|p| p.0).fold(1.0f64, f64::max);
    let y1 = points.iter().map(|p| p.1.max(p.2)).filter(|v| v.is_finite()).fold(0.1f64, f64::max) * 1.1;
    let mut c = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 18))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(55)
        .build_cartesian_2d(1.0..x1.max(2.0), 0.0..y1)
        .map_err(|e| plot_err(path, e))?;
    c.configure_mesh().x_desc("epoch").y_desc("cross-entropy").draw().map_err(|e| plot_err(path, e))?;
    for (name, color, pick) in [("training", PALETTE[0], 1usize), ("validation", PALETTE[1], 2usize)] {
        let series = points.iter().map(move |p| (p.0, if pick == 1 { p.1 } else { p.2 }));
        c.draw_series(LineSeries::new(series, color.stroke_width(2)))
            .map_err(|e| plot_err(path, e))?
            .label(name)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], color));
    }
    c.configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(|e| plot_err(path, e))?;
    root.present().map_err(|e| plot_err(path, e))
}

/// Fig. 8: inter-arrival times (lost packets marked), each timer's `T_switch`, and triggers.
fn plot_fig8(path: &Path, res: &EvalResults, label: &str) -> Result<(), ReportError> {
    let root = BitMapBackend::new(path, (1200, 900)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| plot_err(path, e))?;
    let title = format!("Trial {}: 25 % loss + 50 ms exponential delay ({label})", res.fig8_trial_name);
    let root = root.titled(&title, ("sans-serif", 20)).map_err(|e| plot_err(path, e))?;
    let rows = root.split_evenly((3, 1));
    let traces: Vec<(&String, &Vec<_>)> = res.fig8_traces.iter().collect();
    let (t0, t1) = traces
        .iter()
        .flat_map(|(_, t)| t.iter().map(|p| p.t_ns as f64 / 1e6))
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), t| (a.min(t), b.max(t)));
    if !t0.is_finite() {
        return Ok(());
    }
    // 1. Inter-arrival times of received packets, lost packets at their send time.
    let mut arrivals: Vec<(f64, u64)> = res.fig8_packets.iter().filter_map(|p| p.2.map(|r| (r, p.0))).collect();
    arrivals.sort_by(|a, b| a.0.total_cmp(&b.0));
    let inter: Vec<(f64, f64)> =
        arrivals.windows(2).map(|w| (w[1].0, w[1].0 - w[0].0)).filter(|p| p.0 >= t0 && p.0 <= t1).collect();
    let lost: Vec<f64> =
        res.fig8_packets.iter().filter(|p| p.2.is_none() && p.1 >= t0 && p.1 <= t1).map(|p| p.1).collect();
    let y1 = inter.iter().map(|p| p.1).fold(5.0f64, f64::max) * 1.1;
    let mut c = ChartBuilder::on(&rows[0])
        .margin(8)
        .x_label_area_size(30)
        .y_label_area_size(60)
        .build_cartesian_2d(t0..t1, 0.0..y1)
        .map_err(|e| plot_err(path, e))?;
    c.configure_mesh().y_desc("inter-arrival (ms)").draw().map_err(|e| plot_err(path, e))?;
    c.draw_series(inter.iter().map(|p| Circle::new(*p, 2, PALETTE[0].filled())))
        .map_err(|e| plot_err(path, e))?
        .label("received")
        .legend(|(x, y)| Circle::new((x + 6, y), 3, PALETTE[0].filled()));
    c.draw_series(lost.iter().map(|t| Cross::new((*t, 0.0), 3, RED.stroke_width(1))))
        .map_err(|e| plot_err(path, e))?
        .label("lost (at send time)")
        .legend(|(x, y)| Cross::new((x + 6, y), 3, RED));
    c.configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(|e| plot_err(path, e))?;
    // 2. T_switch of each timer and the time since the last packet.
    let y2 = traces
        .iter()
        .flat_map(|(_, t)| {
            t.iter().map(|p| p.since_last_packet_ms.max(if p.t_switch_ms.is_finite() { p.t_switch_ms } else { 0.0 }))
        })
        .fold(5.0f64, f64::max)
        .min(500.0)
        * 1.05;
    let mut c = ChartBuilder::on(&rows[1])
        .margin(8)
        .x_label_area_size(30)
        .y_label_area_size(60)
        .build_cartesian_2d(t0..t1, 0.0..y2)
        .map_err(|e| plot_err(path, e))?;
    c.configure_mesh().y_desc("ms").draw().map_err(|e| plot_err(path, e))?;
    if let Some((_, tr)) = traces.first() {
        c.draw_series(LineSeries::new(
            tr.iter().map(|p| (p.t_ns as f64 / 1e6, p.since_last_packet_ms)),
            BLACK.mix(0.4),
        ))
        .map_err(|e| plot_err(path, e))?
        .label("time since last packet")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], BLACK.mix(0.4)));
    }
    for (i, (name, tr)) in traces.iter().enumerate() {
        let color = PALETTE[(i + 1) % PALETTE.len()];
        if tr.iter().all(|p| !p.t_switch_ms.is_finite()) {
            continue; // never_fire: T_switch = ∞ has no line
        }
        c.draw_series(LineSeries::new(tr.iter().map(|p| (p.t_ns as f64 / 1e6, p.t_switch_ms.min(y2))), color))
            .map_err(|e| plot_err(path, e))?
            .label(format!("T_switch {name}"))
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], color));
    }
    c.configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(|e| plot_err(path, e))?;
    // 3. Triggers per timer (one row each) and the lost packets.
    let n = traces.len() as f64;
    let mut c = ChartBuilder::on(&rows[2])
        .margin(8)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(t0..t1, -1.5..n - 0.5)
        .map_err(|e| plot_err(path, e))?;
    c.configure_mesh()
        .disable_y_mesh()
        .y_labels(4 * (traces.len() + 1) + 1)
        .y_label_formatter(&|y| {
            // Label only the rows (integer y).
            if (y - y.round()).abs() > 0.01 {
                return String::new();
            }
            let i = y.round() as i64;
            if i < 0 {
                "lost".into()
            } else {
                traces.get(i as usize).map_or(String::new(), |t| t.0.clone())
            }
        })
        .x_desc("time (ms)")
        .draw()
        .map_err(|e| plot_err(path, e))?;
    c.draw_series(lost.iter().map(|t| Cross::new((*t, -1.0), 3, RED))).map_err(|e| plot_err(path, e))?;
    for (i, (_, tr)) in traces.iter().enumerate() {
        let color = PALETTE[(i + 1) % PALETTE.len()];
        c.draw_series(
            tr.iter()
                .filter(|p| p.triggered)
                .map(|p| TriangleMarker::new((p.t_ns as f64 / 1e6, i as f64), 5, color.filled())),
        )
        .map_err(|e| plot_err(path, e))?;
    }
    root.present().map_err(|e| plot_err(path, e))
}
