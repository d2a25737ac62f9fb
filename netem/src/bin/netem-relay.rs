//! `netem-relay`: subscribes to the console's command key, applies an impairment profile, and
//! publishes what survives on the patient's command key. See `netem-relay --help`.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{anyhow, Context, Result};
use clap::{Args, Parser, Subcommand};
use netem::{histogram::LatencyHistogram, scheduler::ReleaseScheduler, Pipeline, Profile, Verdict};
use teleop_shared::cli::{init_logging, ZenohArgs};
use teleop_shared::clock::{Clock, MonotonicClock};
use teleop_shared::keys::SessionKeys;
use teleop_shared::net::open_session;
use teleop_shared::protocol::{Message, MessageKind};
use teleop_shared::RateLimiter;
use zenoh::Wait;

#[derive(Parser)]
#[command(
    name = "netem-relay",
    version,
    about = "Network-impairment relay between the surgeon console and the patient side.",
    long_about = "Network-impairment relay between the surgeon console and the patient side.\n\n\
    `run` subscribes to teleop/<session>/console/cmd, passes every surgeon command through the \
    profile's impairment pipeline (scheduled outages, loss, delay; seeded) and publishes the \
    survivors on teleop/<session>/patient/cmd. Delayed packets leave from a dedicated release \
    thread. Counts are printed as JSON on exit and published on teleop/<session>/netem/stats \
    once a second.\n\n`simulate` runs the same pipeline offline in virtual time."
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
    #[arg(long, default_value_t = 100_000)]
    packets: u64,
    /// Send rate, Hz.
    #[arg(long, default_value_t = 500.0)]
    rate: f64,
    /// Override the profile's seed.
    #[arg(long)]
    seed: Option<u64>,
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

fn main() -> Result<()> {
    init_logging();
    match Cli::parse().command {
        Command::Run(args) => run(args),
        Command::Simulate(args) => {
            if !(args.rate > 0.0 && args.rate.is_finite()) {
                return Err(anyhow!("--rate must be a positive number of Hz, got {}", args.rate));
            }
            let profile = load_profile(Some(&args.profile), args.seed)?;
            let stats = netem::pipeline::simulate(&profile, args.packets, (1e9 / args.rate) as u64);
            println!("{}", serde_json::to_string_pretty(&stats)?);
            Ok(())
        }
    }
}

#[derive(Default)]
struct Counters {
    malformed: AtomicU64,
    published: AtomicU64,
    publish_errors: AtomicU64,
}

fn run(args: RunArgs) -> Result<()> {
    let profile = load_profile(args.profile.as_ref(), args.seed)?;
    if let Some(d) = args.duration_s {
        if !(d > 0.0 && d.is_finite()) {
            return Err(anyhow!("--duration-s must be a positive number of seconds, got {d}"));
        }
    }
    let keys = SessionKeys::new(args.session);
    let session = open_session(&args.zenoh.options())?;
    let publisher = Arc::new(
        session
            .declare_publisher(keys.patient_cmd.clone())
            .express(true)
            .wait()
            .map_err(|e| anyhow!("declaring publisher {}: {e}", keys.patient_cmd))?,
    );
    let stats_pub = session
        .declare_publisher(keys.netem_stats.clone())
        .wait()
        .map_err(|e| anyhow!("declaring publisher {}: {e}", keys.netem_stats))?;

    let clock = MonotonicClock::new();
    let counters = Arc::new(Counters::default());
    let pipeline = Arc::new(Mutex::new(Pipeline::new(&profile)));
    let release_error = Arc::new(Mutex::new(LatencyHistogram::new()));

    let sched_pub = publisher.clone();
    let sched_counters = counters.clone();
    let sched_err = release_error.clone();
    let scheduler =
        Arc::new(Mutex::new(Some(ReleaseScheduler::spawn(clock, move |bytes: Vec<u8>, intended, actual| {
            if let Ok(mut h) = sched_err.lock() {
                h.record_ns(actual.saturating_sub(intended));
            }
            match sched_pub.put(bytes).wait() {
                Ok(()) => sched_counters.published.fetch_add(1, Ordering::Relaxed),
                Err(_) => sched_counters.publish_errors.fetch_add(1, Ordering::Relaxed),
            };
        })?)));

    let sub_pipeline = pipeline.clone();
    let sub_sched = scheduler.clone();
    let sub_counters = counters.clone();
    let sub_pub = publisher.clone();
    let warn_limit = Mutex::new(RateLimiter::new(1_000_000_000));
    let _subscriber = session
        .declare_subscriber(keys.console_cmd.clone())
        .callback(move |sample| {
            let now = clock.now_ns();
            let bytes = sample.payload().to_bytes();
            if let Err(e) = Message::decode_kind(&bytes, MessageKind::SurgeonCommand) {
                sub_counters.malformed.fetch_add(1, Ordering::Relaxed);
                if let Some(suppressed) = warn_limit.lock().ok().and_then(|mut l| l.allow(now)) {
                    tracing::warn!(%e, suppressed, "dropping malformed packet on the command key");
                }
                return;
            }
            let verdict = match sub_pipeline.lock() {
                Ok(mut p) => p.process(now),
                Err(_) => return,
            };
            if let Verdict::Deliver { release_at_ns } = verdict {
                if release_at_ns <= now {
                    match sub_pub.put(bytes.into_owned()).wait() {
                        Ok(()) => sub_counters.published.fetch_add(1, Ordering::Relaxed),
                        Err(_) => sub_counters.publish_errors.fetch_add(1, Ordering::Relaxed),
                    };
                } else if let Ok(mut s) = sub_sched.lock() {
                    if let Some(s) = s.as_mut() {
                        s.schedule(release_at_ns, bytes.into_owned());
                    }
                }
            }
        })
        .wait()
        .map_err(|e| anyhow!("declaring subscriber {}: {e}", keys.console_cmd))?;

    let stop = Arc::new(AtomicBool::new(false));
    let stop_handler = stop.clone();
    ctrlc::set_handler(move || stop_handler.store(true, Ordering::SeqCst)).context("installing the signal handler")?;
    tracing::info!(session = args.session, input = %keys.console_cmd, output = %keys.patient_cmd, seed = profile.seed, "relay running");

    let started = Instant::now();
    let mut last_stats = Instant::now();
    let report = |pipeline: &Mutex<Pipeline>| -> serde_json::Value {
        let p = pipeline.lock().map(|p| p.stats().clone()).unwrap_or_default();
        let mut v = serde_json::to_value(&p).unwrap_or_default();
        if let Some(o) = v.as_object_mut() {
            o.insert("malformed".into(), counters.malformed.load(Ordering::Relaxed).into());
            o.insert("published".into(), counters.published.load(Ordering::Relaxed).into());
            o.insert("publish_errors".into(), counters.publish_errors.load(Ordering::Relaxed).into());
            let release = release_error.lock().map(|h| h.percentiles()).unwrap_or_default();
            o.insert("release_error_us".into(), serde_json::to_value(release).unwrap_or_default());
            o.insert("seed".into(), profile.seed.into());
        }
        v
    };
    while !stop.load(Ordering::SeqCst) {
        if args.duration_s.is_some_and(|d| started.elapsed().as_secs_f64() >= d) {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
        if last_stats.elapsed() >= Duration::from_secs(1) {
            last_stats = Instant::now();
            let _ = stats_pub.put(report(&pipeline).to_string()).wait();
        }
    }
    drop(_subscriber);
    // Release what is still queued, then report.
    if let Ok(mut s) = scheduler.lock() {
        if let Some(s) = s.take() {
            s.stop();
        }
    }
    let final_report = report(&pipeline);
    let text = serde_json::to_string_pretty(&final_report)?;
    println!("{text}");
    if let Some(path) = &args.stats_out {
        std::fs::write(path, &text).with_context(|| format!("writing {}", path.display()))?;
    }
    let _ = stats_pub.put(final_report.to_string()).wait();
    session.close().wait().map_err(|e| anyhow!("closing the zenoh session: {e}"))?;
    Ok(())
}
