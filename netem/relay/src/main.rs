//! `netem-relay`: network impairments between the surgeon console and the patient side.
//! See `netem-relay --help`.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{anyhow, Context, Result};
use clap::{Args, Parser, Subcommand};
use netem::fit::{fit, FitOptions};
use netem::profile::MarkovSemantics;
use netem::trace::{read_trace, TraceWriter};
use netem::{Pipeline, Profile};
use netem_relay::relay::{Relay, RelayConfig};
use teleop_node::cli::{init_logging, ZenohArgs};
use teleop_node::clock::MonotonicClock;
use teleop_node::net::open_session;
use teleop_protocol::keys::SessionKeys;
use zenoh::Wait;

mod bench_cmd;
mod router_cmd;

#[derive(Parser)]
#[command(
    name = "netem-relay",
    version,
    about = "Network-impairment relay and tools for teleoperation research.",
    long_about = "Network-impairment relay and tools for teleoperation research.\n\n\
    run       relay live traffic: teleop/<session>/console/cmd → impairments → teleop/<session>/patient/cmd\n\
    simulate  run a profile on N packets in virtual time and print its statistics\n\
    fit       fit the paper's Markov/Lomax chain to a target loss rate and write a profile\n\
    bench     measure release timing, pass-through latency and throughput on this machine\n\
    router    a site's Zenoh router, with the access-control list made from the keys (two-site sessions)\n\n\
    Profiles are TOML (configs/netem/; format in netem/models/src/profile.rs). Every random draw is seeded."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Relay live traffic over Zenoh.
    Run(RunArgs),
    /// Run the pipeline on N packets in virtual time and print its statistics as JSON.
    Simulate(SimulateArgs),
    /// Fit Markov/Lomax parameters to a target loss rate and write a profile.
    Fit(FitArgs),
    /// Measure release error, pass-through added latency and throughput (in-process, loopback).
    Bench(BenchArgs),
    /// A site's Zenoh router (two-site sessions, deploy/two-site.sh): zenoh in router mode from
    /// a json5 config (configs/zenoh/router-*.json5), enforcing the default-deny access-control
    /// list made from the keys module, its denials counted.
    Router(router_cmd::RouterArgs),
}

#[derive(Args)]
struct RunArgs {
    /// Session id (selects the key expressions teleop/<session>/...).
    #[arg(long, default_value_t = 1)]
    session: u32,
    /// Impairment profile (TOML, see configs/netem/). Without one the relay passes everything.
    #[arg(long, value_name = "FILE")]
    profile: Option<PathBuf>,
    /// Override the profile's seed.
    #[arg(long)]
    seed: Option<u64>,
    /// Write every packet's verdict to this CSV trace.
    #[arg(long, value_name = "FILE")]
    record_trace: Option<PathBuf>,
    /// Record verdicts and once-a-second statistics to this MCAP file (profile and seed in
    /// its metadata).
    #[arg(long, value_name = "FILE")]
    record: Option<PathBuf>,
    /// Replay a recorded trace instead of the profile's models.
    #[arg(long, value_name = "FILE", conflicts_with = "profile")]
    replay_trace: Option<PathBuf>,
    /// Let Zenoh batch output packets (higher throughput, a little more latency) instead of
    /// sending each at once.
    #[arg(long)]
    batch: bool,
    /// Run the release thread under SCHED_FIFO at this priority (1–99; needs root or
    /// CAP_SYS_NICE, otherwise a warning and normal priority).
    #[arg(long, value_name = "PRIORITY")]
    realtime: Option<i32>,
    /// Give this CPU to the release thread alone: every other thread of the relay (Zenoh's
    /// runtime included) runs on the remaining CPUs. On a 2-core machine, `1`.
    #[arg(long, value_name = "CPU")]
    release_cpu: Option<usize>,
    /// Most packets waiting for release at once; beyond it packets drop as `queue_full`.
    #[arg(long, default_value_t = 65_536)]
    queue_capacity: usize,
    /// Stop after this many seconds (default: run until SIGINT/SIGTERM).
    #[arg(long, value_name = "SECONDS")]
    duration_s: Option<f64>,
    /// Also write the exit statistics (JSON) to this file.
    #[arg(long, value_name = "FILE")]
    stats_out: Option<PathBuf>,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

#[derive(Args)]
struct SimulateArgs {
    /// Impairment profile (TOML).
    #[arg(long, value_name = "FILE")]
    profile: PathBuf,
    /// Number of packets.
    #[arg(long, default_value_t = 1_000_000)]
    packets: u64,
    /// Send rate, Hz.
    #[arg(long, default_value_t = 500.0)]
    rate: f64,
    /// Override the profile's seed.
    #[arg(long)]
    seed: Option<u64>,
    /// Write every packet's verdict to this CSV trace.
    #[arg(long, value_name = "FILE")]
    record_trace: Option<PathBuf>,
    /// Print JSON (the default output is JSON too; the flag is accepted for scripts).
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct FitArgs {
    /// Target loss rate, a fraction (0.25 = 25 %).
    #[arg(long)]
    target_loss: f64,
    /// Target mean burst length, packets.
    #[arg(long)]
    mean_burst: Option<f64>,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Where to write the fitted profile.
    #[arg(long, value_name = "FILE")]
    out: PathBuf,
    /// Packets simulated per candidate.
    #[arg(long, default_value_t = 200_000)]
    packets_per_eval: u64,
    /// The reading of eq. 7–8 to fit under (written as `[loss] semantics`): ours (the chain
    /// steps between bursts), netfi (NetFI's GE_Pareto_BLL: one pass after every burst) or
    /// paper_code (the paper's emulator: per-state burst start, Pareto I lengths).
    #[arg(long, value_enum, default_value_t = SemanticsArg::Ours)]
    semantics: SemanticsArg,
    /// paper_code: the burst-start probability per state (one value for all four states, or
    /// four: Good, Bad, Intermediate1, Intermediate2), held fixed while the lengths are fitted.
    #[arg(long, value_delimiter = ',', num_args = 1..=4)]
    burst_start_probability: Vec<f64>,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum SemanticsArg {
    Ours,
    Netfi,
    PaperCode,
}

impl SemanticsArg {
    fn semantics(self) -> MarkovSemantics {
        match self {
            Self::Ours => MarkovSemantics::Ours,
            Self::Netfi => MarkovSemantics::Netfi,
            Self::PaperCode => MarkovSemantics::PaperCode,
        }
    }
}

/// `--burst-start-probability`: one value or four, only with paper_code.
fn burst_start(a: &FitArgs) -> Result<Option<[f64; 4]>> {
    match (a.semantics, a.burst_start_probability.as_slice()) {
        (SemanticsArg::PaperCode, [p]) => Ok(Some([*p; 4])),
        (SemanticsArg::PaperCode, [a0, a1, a2, a3]) => Ok(Some([*a0, *a1, *a2, *a3])),
        (SemanticsArg::PaperCode, _) => {
            Err(anyhow!("--semantics paper-code needs --burst-start-probability P (one value or four)"))
        }
        (_, []) => Ok(None),
        (_, _) => Err(anyhow!("--burst-start-probability is for --semantics paper-code only")),
    }
}

#[derive(Args)]
pub(crate) struct BenchArgs {
    /// Packet rate of the timing phases, Hz.
    #[arg(long, default_value_t = 1000.0)]
    pub rate: f64,
    /// Constant delay of the release-timing phase, ms.
    #[arg(long, default_value_t = 1.0)]
    pub delay_ms: f64,
    /// Run the release-timing phase through this profile instead of the constant
    /// --delay-ms (e.g. configs/netem/bunched-5g.toml: how close the releases come to the
    /// slots' times).
    #[arg(long, value_name = "FILE")]
    pub profile: Option<PathBuf>,
    /// Length of each timing phase, seconds.
    #[arg(long, default_value_t = 5.0)]
    pub seconds: f64,
    /// Messages for the throughput phase.
    #[arg(long, default_value_t = 300_000)]
    pub throughput_messages: u64,
    /// Release thread under SCHED_FIFO at this priority (as `run --realtime`).
    #[arg(long, value_name = "PRIORITY")]
    pub realtime: Option<i32>,
    /// Give this CPU to the release thread alone (as `run --release-cpu`); the sender and
    /// receiver sessions of the bench then share the other CPUs with the relay's Zenoh.
    #[arg(long, value_name = "CPU")]
    pub release_cpu: Option<usize>,
    /// Print JSON only.
    #[arg(long)]
    pub json: bool,
}

fn load_profile(path: Option<&PathBuf>, seed: Option<u64>) -> Result<Profile> {
    let mut p = match path {
        Some(path) => Profile::load(path)?,
        None => Profile::default(),
    };
    if let Some(s) = seed {
        p.seed = s;
    }
    Ok(p)
}

pub(crate) fn positive(name: &str, v: f64) -> Result<()> {
    if v > 0.0 && v.is_finite() {
        Ok(())
    } else {
        Err(anyhow!("{name} must be a positive number, got {v}"))
    }
}

fn main() -> std::process::ExitCode {
    teleop_node::cli::exit_code(dispatch())
}

fn dispatch() -> Result<()> {
    let command = Cli::parse().command;
    // The router sets up its own logging, which counts the access-control list's denials.
    if !matches!(command, Command::Router(_)) {
        init_logging();
    }
    match command {
        Command::Router(a) => router_cmd::run(a),
        Command::Run(a) => run(a),
        Command::Simulate(a) => simulate(a),
        Command::Fit(a) => fit_cmd(a),
        Command::Bench(a) => bench_cmd::bench(a),
    }
}

fn simulate(a: SimulateArgs) -> Result<()> {
    positive("--rate", a.rate)?;
    let profile = load_profile(Some(&a.profile), a.seed)?;
    let period_ns = (1e9 / a.rate) as u64;
    let mut p = Pipeline::new(&profile);
    let mut writer = match &a.record_trace {
        Some(path) => Some(TraceWriter::new(std::io::BufWriter::new(
            std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?,
        ))?),
        None => None,
    };
    for i in 0..a.packets {
        let (_, rec) = p.process_traced(i * period_ns);
        if let Some(w) = writer.as_mut() {
            w.write(&rec)?;
        }
    }
    if let Some(w) = writer {
        w.finish()?;
    }
    let mut report = serde_json::to_value(p.report())?;
    report["loss_model"] = profile.loss.model_name().into();
    report["semantics"] = profile.loss.semantics().map(|s| s.name()).into();
    // `--json` is accepted for scripts: the output is JSON either way.
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}

fn fit_cmd(a: FitArgs) -> Result<()> {
    let mut o = FitOptions::new(a.target_loss, a.mean_burst, a.seed);
    o.packets_per_eval = a.packets_per_eval.max(1000);
    o.semantics = a.semantics.semantics();
    o.burst_start_probability = burst_start(&a)?;
    let started = Instant::now();
    let pb = teleop_node::progress::bar("fit", o.max_generations as u64, "generations");
    let outcome = fit(&o, |generation, best| {
        pb.set_position(generation as u64);
        pb.set_message(format!("best loss {best:.4} (target {:.4})", a.target_loss));
    })?;
    pb.finish_and_clear();
    let mut profile = outcome.profile.clone();
    let semantics_flags = match (o.semantics, o.burst_start_probability) {
        (MarkovSemantics::Ours, _) => String::new(),
        (s, None) => format!(" --semantics {}", s.name().replace('_', "-")),
        (s, Some(p)) => format!(
            " --semantics {} --burst-start-probability {}",
            s.name().replace('_', "-"),
            p.iter().map(|v| v.to_string()).collect::<Vec<_>>().join(",")
        ),
    };
    let command = format!(
        "netem-relay fit --target-loss {}{}{} --seed {} --out {}",
        a.target_loss,
        a.mean_burst.map(|b| format!(" --mean-burst {b}")).unwrap_or_default(),
        semantics_flags,
        a.seed,
        a.out.display()
    );
    profile.meta.insert("command".into(), toml::Value::String(command.clone()));
    profile.meta.insert("target_loss".into(), toml::Value::Float(a.target_loss));
    if let Some(b) = a.mean_burst {
        profile.meta.insert("target_mean_burst".into(), toml::Value::Float(b));
    }
    profile.meta.insert("measured_loss".into(), toml::Value::Float((outcome.measured_loss * 1e5).round() / 1e5));
    profile
        .meta
        .insert("measured_mean_burst".into(), toml::Value::Float((outcome.measured_mean_burst * 1e3).round() / 1e3));
    profile.meta.insert("measured_on_packets".into(), toml::Value::Integer(o.verify_packets as i64));
    let header = format!(
        "# Markov/Lomax loss profile ({} semantics) fitted to {:.1} % loss{}.\n# Made by: {}\n# Measured on {} packets (seed + 1): loss {:.3} %, mean burst {:.2} packets.\n# {} generations, {} evaluations, {:.1} s. Transition matrix: netem::fit::default_transition().\n\n",
        o.semantics.name(),
        a.target_loss * 100.0,
        a.mean_burst.map(|b| format!(", mean burst {b} packets")).unwrap_or_default(),
        command,
        o.verify_packets,
        outcome.measured_loss * 100.0,
        outcome.measured_mean_burst,
        outcome.generations,
        outcome.evaluations,
        started.elapsed().as_secs_f64(),
    );
    let text = format!("{header}{}", profile.to_toml()?);
    // What we write must load back.
    Profile::parse(&text).context("the fitted profile does not parse back (bug)")?;
    std::fs::write(&a.out, &text).with_context(|| format!("writing {}", a.out.display()))?;
    println!(
        "{}",
        serde_json::json!({"out": a.out.display().to_string(), "semantics": o.semantics.name(),
            "measured_loss": outcome.measured_loss, "measured_mean_burst": outcome.measured_mean_burst,
            "generations": outcome.generations})
    );
    Ok(())
}

fn run(a: RunArgs) -> Result<()> {
    if let Some(d) = a.duration_s {
        positive("--duration-s", d)?;
    }
    let mut meta = std::collections::BTreeMap::new();
    meta.insert("node".to_string(), "netem-relay".to_string());
    meta.insert("session_id".to_string(), a.session.to_string());
    let (pipeline, seed) = match &a.replay_trace {
        Some(t) => {
            meta.insert("replay_trace".into(), t.display().to_string());
            (Pipeline::replay(read_trace(t)?), None)
        }
        None => {
            let profile = load_profile(a.profile.as_ref(), a.seed)?;
            meta.insert("profile_toml".into(), profile.to_toml()?);
            meta.insert("seed".into(), profile.seed.to_string());
            (Pipeline::new(&profile), Some(profile.seed))
        }
    };
    let keys = SessionKeys::new(a.session);
    if let Some(cpu) = a.release_cpu {
        reserve_release_cpu(cpu)?;
    }
    let session = open_session(&a.zenoh.options())?;
    let relay = Relay::start(
        &session,
        RelayConfig {
            input_key: keys.console_cmd.clone(),
            output_key: keys.patient_cmd.clone(),
            stats_key: Some(keys.netem_stats.clone()),
            queue_capacity: a.queue_capacity,
            trace_out: a.record_trace.clone(),
            express: !a.batch,
            realtime_priority: a.realtime,
            release_cpu: a.release_cpu,
            record_mcap: a.record.clone().map(|p| (p, meta)),
        },
        pipeline,
        MonotonicClock::new(),
    )?;
    let stop = Arc::new(AtomicBool::new(false));
    let handler_stop = stop.clone();
    ctrlc::set_handler(move || handler_stop.store(true, Ordering::SeqCst)).context("installing the signal handler")?;
    tracing::info!(session = a.session, input = %keys.console_cmd, output = %keys.patient_cmd, ?seed, "relay running");
    let started = Instant::now();
    while !stop.load(Ordering::SeqCst) && !a.duration_s.is_some_and(|d| started.elapsed().as_secs_f64() >= d) {
        std::thread::sleep(Duration::from_millis(20));
    }
    let report = relay.stop()?;
    let mut v = serde_json::to_value(&report)?;
    if let (Some(o), Some(s)) = (v.as_object_mut(), seed) {
        o.insert("seed".into(), s.into());
    }
    let text = serde_json::to_string_pretty(&v)?;
    println!("{text}");
    if let Some(path) = &a.stats_out {
        std::fs::write(path, &text).with_context(|| format!("writing {}", path.display()))?;
    }
    if let Err(e) = session.close().wait() {
        tracing::warn!(error = %e, "closing the zenoh session");
    }
    Ok(())
}

/// Reserves `cpu` for the release thread before any Zenoh thread exists (they inherit the
/// main thread's CPU mask).
pub(crate) fn reserve_release_cpu(cpu: usize) -> Result<()> {
    netem_relay::scheduler::reserve_cpu_for_release(cpu)
        .map_err(|e| anyhow!("--release-cpu {cpu}: {e}; choose a CPU below the number online"))
}
