//! `patient-side eval ablation`: what each part of the predictor's training buys, over
//! training seeds, in one table.
//!
//! The models come from `train predictor` runs laid out as `DIR/seed<S>/<prefix>_T<kk>`, one
//! directory per training seed, with the four variants' prefixes ([`VARIANTS`]: the full
//! predictor and one without MP labels, without the random-walk noise, without the
//! curriculum). The folds scored are the held-out trial numbers every variant of every seed
//! has a model for; only those folds' test trials run, so the data set is cut to them.
//!
//! Each variant runs Fig. 7's closed loop on those trials (the protocol of `--protocol`, the
//! paper's by default) at 25 % and 50 % loss, and the baselines (no recovery, Kalman) run once
//! on the same losses: the network draws depend on the trial's place in the cut set, so they
//! are paired with each other but not with the draws of a whole-set `eval fig7`. Beside the
//! closed loop, the open-loop test error that `train predictor` wrote in each model's header.
//!
//! Writes `OUT/ablation.csv` (one row per variant, seed and network, and the baselines) and
//! `OUT/ablation.md` (mean ± sample standard deviation over seeds, and the difference each
//! part makes against the full predictor).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{anyhow, Context, Result};
use patient_eval::experiments::{evaluate, EvalPlan, EvalResults};
use patient_eval::horizon_feed::HorizonSource;
use patient_learned::predictor::Predictor;
use patient_stack::registry::{self, ShortTermKind};
use teleop_data::dataset::Dataset;

/// The variants: how the table names them and their model file prefix
/// (`predictor_cli::model_prefix`).
pub const VARIANTS: [(&str, &str); 4] = [
    ("full", "predictor"),
    ("without MP labels", "predictor_no_mp"),
    ("without noise", "predictor_no_noise"),
    ("without curriculum", "predictor_no_curriculum"),
];

/// The loss rates the ablation runs (Fig. 7's two highest).
const ABLATION_NETWORKS: [&str; 2] = ["loss-25", "loss-50"];

/// One variant × seed, loaded.
struct Trained {
    variant: &'static str,
    seed: u64,
    kind: &'static ShortTermKind,
    /// By held-out trial number.
    models: BTreeMap<u32, Arc<Predictor>>,
    /// Mean over the folds of the header's open-loop test horizon RMSE, mm.
    open_loop_mm: f64,
}

/// One row of `ablation.csv`.
struct Row {
    variant: String,
    seed: Option<u64>,
    network: String,
    measured_loss: f64,
    pooled_mm: f64,
    open_loop_mm: Option<f64>,
}

/// `eval ablation`: `plan` is the Fig. 7 plan `eval` built; `dir` holds `seed<S>/`.
pub fn run(ds: &Dataset, mut plan: EvalPlan, out: &Path, dir: Option<&Path>, latency_ns: u64) -> Result<()> {
    let dir = dir.ok_or_else(|| {
        anyhow!("eval ablation needs --predictor-models DIR with DIR/seed<S>/ from `train predictor [--no-mp|--no-noise|--no-curriculum] --fold K --seed S --out DIR/seed<S>`")
    })?;
    let seeds = seed_dirs(dir)?;
    let folds = common_folds(ds, &seeds)?;
    let mut trained = Vec::new();
    for (seed, d) in &seeds {
        for v in VARIANTS {
            trained.push(load_variant(v, *seed, d, &folds)?);
        }
    }
    let cut =
        Dataset { trials: ds.trials.iter().filter(|t| folds.contains(&t.trial)).cloned().collect(), ..ds.clone() };
    tracing::info!(
        folds = ?folds, trials = cut.trials.len(), seeds = seeds.len(), variants = VARIANTS.len(),
        "ablation: the test trials of the folds every variant has a model for"
    );
    plan.fig7 = true;
    plan.table2 = false;
    plan.loss_profiles.retain(|p| ABLATION_NETWORKS.contains(&p.name.as_str()));
    plan.horizon_sources.clear();
    plan.fig7_predictors = vec![&registry::HOLD, &registry::KALMAN];
    let quiet = |_: usize, _: usize, _: &str| {};
    let wall = std::time::Instant::now();
    let mut rows = pooled_rows(&evaluate(&cut, &plan, &quiet), None, None);
    for (i, t) in trained.iter().enumerate() {
        tracing::info!("[{}/{}] {} seed {}", i + 1, trained.len(), t.variant, t.seed);
        plan.fig7_predictors = vec![t.kind];
        plan.horizon_sources = t
            .models
            .iter()
            .map(|(k, m)| {
                ((t.kind.name.to_string(), *k), HorizonSource { model: m.clone(), latency_ns, recognizer: None })
            })
            .collect();
        let res = evaluate(&cut, &plan, &quiet);
        rows.extend(pooled_rows(&res, Some(t), Some(t.variant)));
    }
    let wall_s = wall.elapsed().as_secs_f64();
    let csv = out.join("ablation.csv");
    std::fs::write(&csv, csv_text(&rows)).with_context(|| format!("writing {}", csv.display()))?;
    let md = out.join("ablation.md");
    std::fs::write(&md, markdown(&rows, &folds, &cut, plan.stream.describe(), wall_s))
        .with_context(|| format!("writing {}", md.display()))?;
    println!(
        "{}",
        serde_json::json!({"out": out, "files": [csv, md], "folds": folds, "wall_s": wall_s, "synthetic": ds.manifest.synthetic})
    );
    Ok(())
}

/// `DIR/seed<S>/`, by seed.
fn seed_dirs(dir: &Path) -> Result<Vec<(u64, PathBuf)>> {
    let mut seeds = Vec::new();
    for e in std::fs::read_dir(dir).with_context(|| format!("reading --predictor-models {}", dir.display()))? {
        let path = e.with_context(|| format!("reading {}", dir.display()))?.path();
        let seed = path.file_name().and_then(|n| n.to_str()).and_then(|n| n.strip_prefix("seed")?.parse().ok());
        if let (Some(s), true) = (seed, path.is_dir()) {
            seeds.push((s, path));
        }
    }
    seeds.sort();
    if seeds.is_empty() {
        return Err(anyhow!("--predictor-models {}: no seed<S>/ directories", dir.display()));
    }
    Ok(seeds)
}

/// The data set's trial numbers that every variant of every seed has a model for.
fn common_folds(ds: &Dataset, seeds: &[(u64, PathBuf)]) -> Result<Vec<u32>> {
    let folds: Vec<u32> = ds
        .loso_folds()
        .iter()
        .map(|f| f.held_out_trial)
        .filter(|k| {
            seeds.iter().all(|(_, d)| {
                VARIANTS.iter().all(|(_, p)| d.join(format!("{p}_T{k:02}")).with_extension("safetensors").exists())
            })
        })
        .collect();
    if folds.is_empty() {
        let want: Vec<String> = VARIANTS.iter().map(|(_, p)| format!("{p}_T<kk>")).collect();
        return Err(anyhow!("no fold has all four variants in every seed directory (want {})", want.join(", ")));
    }
    Ok(folds)
}

fn load_variant((variant, prefix): (&'static str, &str), seed: u64, dir: &Path, folds: &[u32]) -> Result<Trained> {
    let mut models = BTreeMap::new();
    let mut open_loop = Vec::new();
    let mut use_mp = None;
    for &k in folds {
        let stem = dir.join(format!("{prefix}_T{k:02}"));
        let (m, header) = Predictor::load(&stem).with_context(|| format!("loading {}", stem.display()))?;
        if *use_mp.get_or_insert(m.cfg.use_mp) != m.cfg.use_mp {
            return Err(anyhow!("{}: its folds disagree on use_mp", dir.display()));
        }
        open_loop.extend(header.training["test"]["horizon_position_rmse_mm"].as_f64());
        models.insert(k, Arc::new(m));
    }
    let use_mp = use_mp.unwrap_or(true);
    let kind = registry::SHORT_TERM_KINDS
        .iter()
        .copied()
        .find(|k| k.horizon.is_some_and(|h| h.use_mp == use_mp))
        .ok_or_else(|| anyhow!("no registered horizon predictor with use_mp = {use_mp}"))?;
    let open_loop_mm = open_loop.iter().sum::<f64>() / open_loop.len().max(1) as f64;
    Ok(Trained { variant, seed, kind, models, open_loop_mm })
}

/// The pooled Fig. 7 deviation of every method in `res`; a variant's rows carry its name.
fn pooled_rows(res: &EvalResults, t: Option<&Trained>, variant: Option<&str>) -> Vec<Row> {
    res.cells
        .iter()
        .filter(|((exp, net, _), _)| exp == "fig7" && ABLATION_NETWORKS.contains(&net.as_str()))
        .map(|((_, net, method), c)| Row {
            variant: variant.map_or_else(|| method.clone(), str::to_string),
            seed: t.map(|t| t.seed),
            network: net.clone(),
            measured_loss: c.measured_loss(),
            pooled_mm: c.deviation.all.position_rmse_mm(),
            open_loop_mm: t.map(|t| t.open_loop_mm),
        })
        .collect()
}

fn csv_text(rows: &[Row]) -> String {
    let mut s = String::from("variant,seed,network,measured_loss,position_rmse_mm,open_loop_horizon_rmse_mm\n");
    for r in rows {
        let seed = r.seed.map_or(String::new(), |s| s.to_string());
        let ol = r.open_loop_mm.map_or(String::new(), |v| format!("{v:.4}"));
        s.push_str(&format!("\"{}\",{seed},{},{:.5},{:.4},{ol}\n", r.variant, r.network, r.measured_loss, r.pooled_mm));
    }
    s
}

/// Mean and sample standard deviation (0 for one value).
fn mean_sd(v: &[f64]) -> (f64, f64) {
    let n = v.len().max(1) as f64;
    let m = v.iter().sum::<f64>() / n;
    let var = if v.len() > 1 { v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0) } else { 0.0 };
    (m, var.sqrt())
}

fn markdown(rows: &[Row], folds: &[u32], cut: &Dataset, protocol: String, wall_s: f64) -> String {
    let label = if cut.manifest.synthetic { "SYNTHETIC data" } else { "real data" };
    let mut md = format!(
        "# Ablation of the predictor's training ({label})\n\nFolds (held-out trial numbers) {folds:?}: \
         {} test trials. Protocol {protocol}. Fig. 7's pooled position deviation (RMSE after DTW, mm) and the \
         open-loop test horizon RMSE (mm, 1 s ahead, from each model's header), mean ± sample SD over the \
         training seeds; Δ is the variant minus the full predictor (positive: the removed part helps). \
         Evaluated in {wall_s:.0} s.\n\n",
        cut.trials.len()
    );
    let stat = |variant: &str, net: &str, f: &dyn Fn(&Row) -> Option<f64>| {
        let v: Vec<f64> = rows.iter().filter(|r| r.variant == variant && r.network == net).filter_map(f).collect();
        (!v.is_empty()).then(|| (mean_sd(&v), v.len()))
    };
    md.push_str(
        "| variant | seeds | 25 % loss | Δ | 50 % loss | Δ | open loop | Δ |\n|---|---|---|---|---|---|---|---|\n",
    );
    let full: Vec<Option<f64>> = ABLATION_NETWORKS
        .iter()
        .map(|n| stat(VARIANTS[0].0, n, &|r| Some(r.pooled_mm)).map(|((m, _), _)| m))
        .chain([stat(VARIANTS[0].0, ABLATION_NETWORKS[0], &|r| r.open_loop_mm).map(|((m, _), _)| m)])
        .collect();
    let names: Vec<&str> = VARIANTS.iter().map(|(v, _)| *v).chain(["kalman", "hold"]).collect();
    for name in names {
        let mut cells = Vec::new();
        let mut seeds = 0;
        let metric = |n: &str| stat(name, n, &|r| Some(r.pooled_mm));
        let open = stat(name, ABLATION_NETWORKS[0], &|r| r.open_loop_mm);
        let trained = VARIANTS.iter().any(|(v, _)| *v == name);
        for (i, s) in ABLATION_NETWORKS.iter().map(|n| metric(n)).chain([open]).enumerate() {
            match s {
                Some(((m, sd), n)) => {
                    seeds = n;
                    cells.push(if trained { format!("{m:.2} ± {sd:.2}") } else { format!("{m:.2}") });
                    cells.push(full[i].map_or("".into(), |f| format!("{:+.2}", m - f)));
                }
                None => cells.extend(["–".to_string(), String::new()]),
            }
        }
        let seeds = if trained { seeds.to_string() } else { "–".into() };
        md.push_str(&format!("| {name} | {seeds} | {} |\n", cells.join(" | ")));
    }
    md
}
