//! `master-console`: streams the surgeon's incremental commands over Zenoh. See `--help`.

use std::collections::BTreeMap;
use std::io::BufRead;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{anyhow, Context, Result};
use clap::{Args, Parser, Subcommand};
use master_console::live_input::LiveConfig;
use master_console::patient_mode::{Observation, PatientModeTracker};
use master_console::round_trip::RoundTrips;
use master_console::source::{open_source, CommandSource, RecordedSource, SourceOptions};
use serde_json::json;
use teleop_data::console_csv::ConsoleCsvScale;
use teleop_data::interpolation::Interpolation;
use teleop_data::sampler::CommandSampler;
use teleop_node::cli::{init_logging, ZenohArgs};
use teleop_node::clock::{sleep_until, unix_time_ns, Clock, MonotonicClock};
use teleop_node::net::open_session;
use teleop_protocol::keys::SessionKeys;
use teleop_protocol::pose::BimanualDelta;
use teleop_protocol::status::CONSOLE_STATUS_PERIOD_MS;
use teleop_protocol::task::MotionPrimitive;
use teleop_protocol::wire::{flags, Message, Mode, SurgeonCommand, TransitionReason, ARM_COUNT};
use teleop_record::records::{self, CommandRecord, FeedbackRecord, ModeEventRecord, MotionPrimitiveRecord};
use teleop_record::{RecordSender, Recorder, RecorderThread};
use zenoh::Wait;

mod live_cmd;
mod surgeon_requests;
mod top_cmd;

use live_cmd::{open_live, Device, KeyRequests};

use surgeon_requests::{Acks, Requests};

#[derive(Parser)]
#[command(
    name = "master-console",
    version,
    about = "Surgeon console: streams incremental bimanual commands over Zenoh.",
    long_about = "Surgeon console of the teleoperation stack.\n\n\
    `stream` samples a source of surgeon motion at --rate-hz and publishes each frame-to-frame delta \
    (Δposition m, Δorientation unit quaternion, Δgripper rad, for both arms, with a sequence number and \
    the send time) on teleop/<session>/console/cmd. It follows the patient's feedback and mode events and \
    sends the surgeon's reset (teleop/<session>/console/reset) when asked: after E-Stop with \
    --reset-after-estop-s, at fixed times with --reset-at-s, or by typing `r` + Enter with --interactive."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Stream commands sampled from a source at a fixed rate.
    Stream(StreamArgs),
    /// Replay a recording's command stream with its original timing (scaled by --rate).
    Replay(ReplayArgs),
    /// Print what a source holds: samples, duration, rate, arms, MP counts.
    Inspect(InspectArgs),
    /// Data-set tools.
    #[command(subcommand)]
    Dataset(DatasetCommand),
    /// The session dashboard, its own process: the patient's mode, time in each mode and
    /// transitions, T_switch against the time since the last packet, the relay's loss and
    /// burst lengths, the round trip, the tracking error and the recognized MPs, in a terminal
    /// UI (or a line a second with `--plain`); `--allow-reset` lets `r` reset and `a` abort.
    Top(top_cmd::TopArgs),
}

#[derive(Subcommand)]
enum DatasetCommand {
    /// Write a synthetic peg-transfer data set in the COMPASS layout (labelled synthetic in
    /// its manifest.json).
    Generate {
        /// Number of subjects (skills in DESK's 2 : 4 : 2 novice/intermediate/expert proportions).
        #[arg(long, default_value_t = 8)]
        subjects: usize,
        /// Trials per subject.
        #[arg(long, default_value_t = 6)]
        trials: u32,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Output directory (kinematics/, motion_primitives/, outcomes/, manifest.json).
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
    },
    /// Write a SYNTHETIC recorded console session (console-CSV in the study's device units: a
    /// generated trial's path at --rate-hz with timing jitter, the clutch released 1 s in 15),
    /// to try `--source console-csv:` and `eval --data console-csv:` without real data.
    ConsoleCsv {
        #[arg(long, default_value_t = 60.0)]
        seconds: f64,
        #[arg(long, default_value_t = 493.0)]
        rate_hz: f64,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Output file; name it so that it says synthetic.
        #[arg(long, value_name = "FILE", default_value = "synthetic-console-session.csv")]
        out: PathBuf,
        /// Console configuration whose `[console_csv]` units to write in.
        #[arg(long, value_name = "FILE")]
        config: Option<PathBuf>,
    },
}

/// Options of a live console node (stream and replay).
#[derive(Args)]
struct NodeArgs {
    /// Session id (selects the key expressions teleop/<session>/...).
    #[arg(long, default_value_t = 1)]
    session: u32,
    /// Send a reset this many seconds after seeing the patient enter E-Stop.
    #[arg(long, value_name = "SECONDS")]
    reset_after_estop_s: Option<f64>,
    /// Send a reset at this time (seconds since streaming started; repeatable).
    #[arg(long, value_name = "SECONDS")]
    reset_at_s: Vec<f64>,
    /// Abort the autonomy this many seconds after seeing the patient enter Long-Term Recovery:
    /// the plan stops and E-Stop latches at once. Re-sent every 200 ms until the patient
    /// acknowledges it (its mode event long_term_recovery → e_stop, SurgeonAbort).
    #[arg(long, value_name = "SECONDS")]
    abort_after_long_term_s: Option<f64>,
    /// Read the keyboard: `r` + Enter sends a reset (`--source keyboard` has its own keys).
    #[arg(long)]
    interactive: bool,
    /// Wait up to this long for a subscriber (relay or patient) before streaming.
    #[arg(long, default_value_t = 10.0, value_name = "SECONDS")]
    wait_for_subscriber_s: f64,
    /// Record what is sent and received to this MCAP file.
    #[arg(long, value_name = "FILE")]
    record: Option<PathBuf>,
    /// Write the exit statistics (JSON) to this file as well as stdout.
    #[arg(long, value_name = "FILE")]
    stats_out: Option<PathBuf>,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

#[derive(Args)]
struct SourceArgs {
    /// Motion source: `scripted` (synthetic bimanual peg transfer), `synthetic[:SEED]` (a
    /// generated synthetic trial), `compass:PATH` (a COMPASS
    /// kinematics file, or the first trial in a directory), `console-csv:FILE` (a recorded
    /// console session), `mcap:FILE` (the commands of a recording), or a person live:
    /// `keyboard` (this terminal; keys below) or `gamepad` (built with `--features gamepad`).
    /// Live speeds, scale and envelope: `[live]` of configs/console.toml.
    #[arg(long, default_value = "scripted")]
    source: String,
    /// Repeat a finite source.
    #[arg(long = "loop")]
    looped: bool,
    /// Console configuration (TOML; see configs/console.toml): device-unit scales.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// How a recorded source's poses between its samples are formed: `cubic` (continuous
    /// velocity, the default) or `linear` (lerp and slerp: the velocity steps at every frame).
    /// `patient-side eval --protocol live` streams trials the same way.
    #[arg(long, default_value = "cubic", value_name = "KIND")]
    interpolation: Interpolation,
}

#[derive(Args)]
#[command(after_long_help = live_help())]
struct StreamArgs {
    #[command(flatten)]
    source: SourceArgs,
    /// Send rate, Hz.
    #[arg(long, default_value_t = 500.0)]
    rate_hz: f64,
    /// Stop after this many seconds (default: when the source ends, or SIGINT/SIGTERM).
    #[arg(long, value_name = "SECONDS")]
    duration_s: Option<f64>,
    #[command(flatten)]
    node: NodeArgs,
}

#[derive(Args)]
struct ReplayArgs {
    /// The recording (a console recording's /console/command_sent, else the patient's
    /// /patient/command_received).
    file: PathBuf,
    /// Playback speed (2 = twice as fast).
    #[arg(long, default_value_t = 1.0)]
    rate: f64,
    /// Start this many seconds into the recording.
    #[arg(long, default_value_t = 0.0, value_name = "SECONDS")]
    start: f64,
    /// Start again from --start at the end.
    #[arg(long = "loop")]
    looped: bool,
    #[command(flatten)]
    node: NodeArgs,
}

#[derive(Args)]
struct InspectArgs {
    /// The source, as for `stream --source`.
    #[arg(long)]
    source: String,
    /// Console configuration (TOML), for `console-csv:` scales.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

fn live_help() -> String {
    format!(
        "Live teleoperation, --source keyboard (the dead-man clutch must be engaged for anything to move):\n{}\n\n\
         --source gamepad:\n{}",
        master_console::live_input::KEYBOARD_HELP,
        master_console::live_input::GAMEPAD_HELP
    )
}

/// `configs/console.toml`.
#[derive(Debug, Default, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
struct ConsoleConfig {
    console_csv: ConsoleCsvScale,
    live: LiveConfig,
}

fn load_console_config(path: Option<&PathBuf>) -> Result<ConsoleConfig> {
    let Some(path) = path else { return Ok(ConsoleConfig::default()) };
    let text = std::fs::read_to_string(path).with_context(|| format!("reading console config {}", path.display()))?;
    let c: ConsoleConfig = toml::from_str(&text).with_context(|| format!("console config {}", path.display()))?;
    c.console_csv.validate().map_err(|e| anyhow!("console config {}: {e}", path.display()))?;
    c.live.validate().map_err(|e| anyhow!("console config {}: {e}", path.display()))?;
    Ok(c)
}

fn open(src: &SourceArgs, requests: &KeyRequests) -> Result<Box<dyn CommandSource>> {
    let cfg = load_console_config(src.config.as_ref())?;
    if let Some(device) = Device::from_spec(&src.source) {
        return Ok(Box::new(open_live(device, cfg.live, requests.clone())?));
    }
    Ok(open_source(
        &src.source,
        &SourceOptions { looped: src.looped, console_csv: cfg.console_csv, interpolation: src.interpolation },
    )?)
}

/// One packet to send: when (seconds after streaming starts), what, pedal state.
type Planned = (f64, BimanualDelta, bool, [Option<MotionPrimitive>; ARM_COUNT]);

/// Samples a source at a fixed rate and sends the frame-to-frame deltas.
struct Sampled {
    source: Box<dyn CommandSource>,
    sampler: CommandSampler,
    duration_s: Option<f64>,
}

impl Iterator for Sampled {
    type Item = Planned;
    fn next(&mut self) -> Option<Planned> {
        let (source, duration_s) = (&mut self.source, self.duration_s);
        let mut state = None;
        let c = self.sampler.next_command(|t_s| {
            if duration_s.is_some_and(|d| t_s > d) {
                return None;
            }
            let s = source.sample(t_s)?;
            state = Some((s.pedal_engaged, s.motion_primitive));
            Some(s.poses)
        })?;
        let (pedal, mp) = state?;
        Some((c.t_s, c.delta, pedal, mp))
    }
}

/// Replays recorded packets at their own times.
struct Replayed {
    packets: Vec<Planned>,
    i: usize,
    offset_s: f64,
    looped: bool,
}

impl Iterator for Replayed {
    type Item = Planned;
    fn next(&mut self) -> Option<Planned> {
        if self.i >= self.packets.len() {
            if !self.looped || self.packets.is_empty() {
                return None;
            }
            self.offset_s += self.packets.last().map_or(0.0, |p| p.0) + 1e-3;
            self.i = 0;
        }
        let (t, d, pedal, mp) = self.packets[self.i];
        self.i += 1;
        Some((t + self.offset_s, d, pedal, mp))
    }
}

fn main() -> std::process::ExitCode {
    teleop_node::cli::exit_code(dispatch())
}

fn dispatch() -> Result<()> {
    let cli = Cli::parse();
    // The dashboard's terminal UI owns the terminal: it sets up its own logging (--log).
    if !matches!(&cli.command, Command::Top(a) if a.owns_terminal()) {
        init_logging();
    }
    match cli.command {
        Command::Stream(a) => {
            positive("--rate-hz", a.rate_hz)?;
            if a.rate_hz > 10_000.0 {
                return Err(anyhow!("--rate-hz must be at most 10000, got {}", a.rate_hz));
            }
            if let Some(d) = a.duration_s {
                positive("--duration-s", d)?;
            }
            if a.node.interactive && Device::from_spec(&a.source.source).is_some() {
                return Err(anyhow!("--interactive reads `r` + Enter from the terminal that --source {} reads: drop it (R resets there)", a.source.source));
            }
            let requests = KeyRequests::default();
            let mut source = open(&a.source, &requests)?;
            let start = source.sample(0.0).ok_or_else(|| anyhow!("the source is empty"))?;
            let describe = format!("{} at {} Hz", source.describe(), a.rate_hz);
            let sampler = CommandSampler::new(a.rate_hz, start.poses);
            let plan = Sampled { source, sampler, duration_s: a.duration_s };
            run_node(a.node, Box::new(plan), describe, a.rate_hz, requests)
        }
        Command::Replay(a) => {
            positive("--rate", a.rate)?;
            if !(a.start >= 0.0 && a.start.is_finite()) {
                return Err(anyhow!("--start must be ≥ 0 seconds, got {}", a.start));
            }
            let rec = RecordedSource::from_mcap(&a.file, false)?;
            let samples = rec.samples();
            let mut packets = Vec::with_capacity(samples.len());
            for w in samples.windows(2) {
                if w[1].t_s < a.start {
                    continue;
                }
                let mut d = BimanualDelta::zero();
                for arm in 0..ARM_COUNT {
                    d.arms[arm] = w[0].poses[arm].delta_to(&w[1].poses[arm]);
                }
                packets.push(((w[1].t_s - a.start) / a.rate, d, w[1].pedal_engaged, w[1].motion_primitive));
            }
            if packets.is_empty() {
                return Err(anyhow!("{}: nothing to replay after --start {} s", a.file.display(), a.start));
            }
            let n = packets.len() as f64;
            let span = packets.last().map_or(0.0, |p| p.0);
            let describe = format!("replay of {} ({} packets, ×{})", a.file.display(), packets.len(), a.rate);
            run_node(
                a.node,
                Box::new(Replayed { packets, i: 0, offset_s: 0.0, looped: a.looped }),
                describe,
                if span > 0.0 { n / span } else { 0.0 },
                KeyRequests::default(),
            )
        }
        Command::Dataset(DatasetCommand::Generate { subjects, trials, seed, out }) => {
            if subjects == 0 || trials == 0 {
                return Err(anyhow!("--subjects and --trials must be at least 1"));
            }
            let started = Instant::now();
            let pb = teleop_node::progress::bar("dataset", subjects as u64 * u64::from(trials), "trials");
            let manifest =
                teleop_data::synthetic::generate_dataset_with_progress(&out, subjects, trials, seed, |done, _| {
                    pb.set_position(done)
                })
                .with_context(|| format!("writing the data set to {}", out.display()))?;
            pb.finish_and_clear();
            println!(
                "{}",
                serde_json::json!({"out": out.display().to_string(), "trials": subjects * trials as usize,
                    "synthetic": manifest.synthetic, "generator": manifest.generator, "seed": seed,
                    "seconds": started.elapsed().as_secs_f64()})
            );
            Ok(())
        }
        Command::Dataset(DatasetCommand::ConsoleCsv { seconds, rate_hz, seed, out, config }) => {
            if !(seconds > 0.0 && rate_hz > 0.0 && rate_hz <= 10_000.0) {
                return Err(anyhow!("--seconds must be > 0 and --rate-hz in (0, 10000]"));
            }
            let scale = load_console_config(config.as_ref())?.console_csv;
            let text = teleop_data::synthetic::console_session_csv(seconds, rate_hz, seed, &scale)?;
            std::fs::write(&out, &text).with_context(|| format!("writing {}", out.display()))?;
            // The CSV format has no room to say it is synthetic: the manifest beside it does, so
            // that `eval --data console-csv:` labels its results synthetic.
            let manifest = teleop_data::dataset::Manifest {
                synthetic: true,
                generator: Some(teleop_data::synthetic::GENERATOR.into()),
                seed: Some(seed),
                ..Default::default()
            };
            let manifest_path = teleop_data::dataset::console_manifest_path(&out);
            std::fs::write(&manifest_path, serde_json::to_string_pretty(&manifest)?)
                .with_context(|| format!("writing {}", manifest_path.display()))?;
            println!(
                "{}",
                serde_json::json!({"out": out.display().to_string(), "synthetic": true, "packets": text.lines().count() - 1,
                    "rate_hz": rate_hz, "seed": seed})
            );
            Ok(())
        }
        Command::Top(a) => top_cmd::run(a),
        Command::Inspect(a) => {
            let source = open(
                &SourceArgs {
                    source: a.source.clone(),
                    looped: false,
                    config: a.config.clone(),
                    interpolation: Interpolation::default(),
                },
                &KeyRequests::default(),
            )?;
            let info = source.info();
            if a.json {
                println!("{}", serde_json::to_string_pretty(&info)?);
            } else {
                println!("{}", source.describe());
                println!("{}", serde_json::to_string_pretty(&info)?);
            }
            Ok(())
        }
    }
}

fn positive(name: &str, v: f64) -> Result<()> {
    if v > 0.0 && v.is_finite() {
        Ok(())
    } else {
        Err(anyhow!("{name} must be a positive number, got {v}"))
    }
}

/// A random, non-zero stream id for this run (the standard library's per-process random
/// hash keys, mixed with the time and the process id).
fn new_stream_id() -> u64 {
    use std::hash::{BuildHasher, Hasher};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u128(std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos()));
    h.write_u32(std::process::id());
    h.finish().max(1)
}

/// The patient's 100 Hz feedback silent this long means it may be gone.
const PATIENT_SILENCE: Duration = Duration::from_secs(1);

/// Watches the patient's feedback: says when it falls silent and when it is back, forgets
/// the last mode while silent (it is not known any more), and counts the silences.
struct PatientWatch {
    last_count: u64,
    last_change: Instant,
    silent: bool,
    silences: u64,
}

impl PatientWatch {
    fn new() -> Self {
        Self { last_count: 0, last_change: Instant::now(), silent: false, silences: 0 }
    }

    fn check(&mut self, observed: &Observed) {
        let count = observed.feedback.load(Ordering::Relaxed);
        if count != self.last_count {
            if self.silent {
                tracing::info!("the patient's feedback is back");
            }
            (self.last_count, self.last_change, self.silent) = (count, Instant::now(), false);
        } else if !self.silent && count > 0 && self.last_change.elapsed() >= PATIENT_SILENCE {
            self.silent = true;
            self.silences += 1;
            if let Ok(mut m) = observed.mode.lock() {
                m.forget();
            }
            tracing::warn!(
                silent_s = PATIENT_SILENCE.as_secs_f64(),
                "no feedback from the patient: it may be gone; its mode is unknown"
            );
        }
    }
}

#[derive(Default)]
struct Observed {
    feedback: AtomicU64,
    mode_events: AtomicU64,
    estop_entries: AtomicU64,
    /// The patient's mode from its mode events and its feedback (`patient_mode`).
    mode: Mutex<PatientModeTracker>,
    estop_seen_at: Mutex<Option<Instant>>,
    /// When the patient last entered Long-Term Recovery.
    long_term_seen_at: Mutex<Option<Instant>>,
    /// Mode events that acknowledge a reset (reason SurgeonReset) or an abort.
    resets_acknowledged: AtomicU64,
    aborts_acknowledged: AtomicU64,
}

impl Observed {
    /// The patient's mode as last known.
    fn last_mode(&self) -> Option<Mode> {
        self.mode.lock().ok().and_then(|m| m.mode())
    }

    /// Feeds one observation of the patient's mode to the tracker; an entry into E-Stop
    /// (said by an event or, when its event was lost, by the feedback) starts the reset clock.
    fn observe_mode(&self, observe: impl FnOnce(&mut PatientModeTracker) -> Observation) {
        let Ok(mut tracker) = self.mode.lock() else { return };
        if observe(&mut tracker) == Observation::EnteredEStop {
            self.estop_entries.fetch_add(1, Ordering::Relaxed);
            if let Ok(mut t) = self.estop_seen_at.lock() {
                *t = Some(Instant::now());
            }
            tracing::warn!("patient is in E-STOP: a surgeon reset is needed to resume");
        }
    }
}

/// `--abort-after-long-term-s`: whether to ask for the abort now, once per Long-Term
/// Recovery episode (`episode` is the entry already asked for).
fn abort_due(a: &NodeArgs, observed: &Observed, mode: Option<Mode>, episode: &mut Option<Instant>) -> bool {
    let (Some(after), Ok(seen)) = (a.abort_after_long_term_s, observed.long_term_seen_at.lock()) else {
        return false;
    };
    let Some(seen) = *seen else { return false };
    if mode != Some(Mode::LongTermRecovery) || *episode == Some(seen) || seen.elapsed().as_secs_f64() < after {
        return false;
    }
    *episode = Some(seen);
    true
}

fn run_node(
    a: NodeArgs,
    plan: Box<dyn Iterator<Item = Planned>>,
    describe: String,
    rate_hz: f64,
    keys_asked: KeyRequests,
) -> Result<()> {
    if let Some(d) = a.reset_after_estop_s {
        if !(d >= 0.0 && d.is_finite()) {
            return Err(anyhow!("--reset-after-estop-s must be ≥ 0 seconds, got {d}"));
        }
    }
    if let Some(d) = a.abort_after_long_term_s {
        if !(d >= 0.0 && d.is_finite()) {
            return Err(anyhow!("--abort-after-long-term-s must be ≥ 0 seconds, got {d}"));
        }
    }
    tracing::info!(source = %describe, "console starting");
    let keys = SessionKeys::new(a.session);
    let session = open_session(&a.zenoh.options())?;
    // Block, not Zenoh's default drop: the only losses in an experiment are the modelled ones.
    let cmd_pub = session
        .declare_publisher(keys.console_cmd.clone())
        .express(true)
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .map_err(|e| anyhow!("publisher {}: {e}", keys.console_cmd))?;
    let reset_pub =
        session.declare_publisher(keys.reset.clone()).wait().map_err(|e| anyhow!("publisher {}: {e}", keys.reset))?;
    let abort_pub =
        session.declare_publisher(keys.abort.clone()).wait().map_err(|e| anyhow!("publisher {}: {e}", keys.abort))?;
    // The dashboards' status: the round trips (teleop_protocol::status::ConsoleStatus).
    let status_pub = session
        .declare_publisher(keys.console_status.clone())
        .wait()
        .map_err(|e| anyhow!("publisher {}: {e}", keys.console_status))?;

    let clock = MonotonicClock::new();
    let time_offset_ns = unix_time_ns();
    // The recorder thread writes the file; the send loop and the callbacks only hand it
    // records (no disk I/O or lock in the send loop).
    let (record_tx, recorder) = match &a.record {
        Some(path) => {
            let mut meta = BTreeMap::new();
            meta.insert("node".into(), "master-console".into());
            meta.insert("session_id".into(), a.session.to_string());
            meta.insert("source".into(), describe.clone());
            meta.insert("software_version".into(), env!("CARGO_PKG_VERSION").into());
            meta.insert("rate_hz".into(), rate_hz.to_string());
            let mut r = Recorder::create(path, time_offset_ns, meta)?;
            r.add_topics(&[
                records::COMMAND_SENT.channel(),
                records::RESET_SENT.channel(),
                records::CONSOLE_MODE_EVENT.channel(),
                records::CONSOLE_FEEDBACK.channel(),
                records::MOTION_PRIMITIVE.channel(),
            ])?;
            let (tx, thread) = RecorderThread::spawn(r)?;
            (tx, Some(thread))
        }
        None => (RecordSender::disabled(), None),
    };

    let observed = Arc::new(Observed::default());
    let obs = observed.clone();
    let rec_mode = record_tx.clone();
    let _mode_sub = session
        .declare_subscriber(keys.mode.clone())
        .callback(move |s| {
            if let Ok(Message::ModeEvent(e)) = Message::decode(&s.payload().to_bytes()) {
                obs.mode_events.fetch_add(1, Ordering::Relaxed);
                let excursion = Mode::is_short_term_excursion(e.from, e.to);
                if excursion {
                    tracing::debug!(from = e.from.name(), to = e.to.name(), reason = ?e.reason, "patient mode change");
                } else {
                    tracing::info!(from = e.from.name(), to = e.to.name(), reason = ?e.reason, "patient mode change");
                }
                obs.observe_mode(|m| m.on_event(e.time_ns, e.to));
                if e.to == Mode::LongTermRecovery {
                    if let Ok(mut t) = obs.long_term_seen_at.lock() {
                        *t = Some(Instant::now());
                    }
                }
                if e.reason == TransitionReason::SurgeonAbort {
                    obs.aborts_acknowledged.fetch_add(1, Ordering::SeqCst);
                    tracing::warn!("the patient acknowledged the abort: the autonomy stopped");
                }
                if e.reason == TransitionReason::SurgeonReset {
                    obs.resets_acknowledged.fetch_add(1, Ordering::SeqCst);
                }
                let record = ModeEventRecord::from(&e);
                rec_mode.send(&records::CONSOLE_MODE_EVENT, clock.now_ns(), record);
            }
        })
        .wait()
        .map_err(|e| anyhow!("subscriber {}: {e}", keys.mode))?;
    let obs = observed.clone();
    let rec_fb = record_tx.clone();
    let round_trips = Arc::new(Mutex::new(RoundTrips::default()));
    let rt = round_trips.clone();
    let _fb_sub = session
        .declare_subscriber(keys.feedback.clone())
        .callback(move |s| {
            if let Ok(Message::RobotFeedback(f)) = Message::decode(&s.payload().to_bytes()) {
                if let Ok(mut rt) = rt.lock() {
                    rt.on_feedback(clock.now_ns(), f.mode, f.head_seq);
                }
                obs.observe_mode(|m| m.on_feedback(f.robot_time_ns, f.mode));
                let n = obs.feedback.fetch_add(1, Ordering::Relaxed);
                if n % 10 == 0 {
                    let record = FeedbackRecord {
                        feedback_seq: f.feedback_seq,
                        mode: f.mode.name().into(),
                        head_seq: f.head_seq,
                        measured_m: f.measured.iter().map(|m| m.position_m.into()).collect(),
                    };
                    rec_fb.send(&records::CONSOLE_FEEDBACK, clock.now_ns(), record);
                }
            }
        })
        .wait()
        .map_err(|e| anyhow!("subscriber {}: {e}", keys.feedback))?;

    let stop = Arc::new(AtomicBool::new(false));
    let handler_stop = stop.clone();
    ctrlc::set_handler(move || handler_stop.store(true, Ordering::SeqCst)).context("installing the signal handler")?;
    if a.interactive {
        let key_reset = keys_asked.reset.clone();
        std::thread::Builder::new().name("keyboard".into()).spawn(move || {
            eprintln!("console: type `r` + Enter to send a reset");
            for line in std::io::stdin().lock().lines().map_while(Result::ok) {
                if line.trim().eq_ignore_ascii_case("r") {
                    key_reset.store(true, Ordering::SeqCst);
                }
            }
        })?;
    }

    // A put with no subscriber succeeds and the command is gone: watch for the relay (or a
    // direct patient), say when it goes and comes back, and count what nobody took.
    let cmd_key = keys.console_cmd.clone();
    let cmd_presence = teleop_node::net::SubscriberPresence::watch(&cmd_pub, move |present| {
        if present {
            tracing::info!(key = %cmd_key, "a subscriber takes the commands again");
        } else {
            tracing::warn!(key = %cmd_key, "nobody subscribes to the commands (relay or patient gone): they are lost and counted");
        }
    })?;
    let mut sent_without_subscriber = 0u64;
    // This run's stream: a restarted console is a new stream to the patient, not a replay of
    // sequence numbers it has already seen.
    let stream_id = new_stream_id();
    tracing::info!(stream_id = format!("{stream_id:016x}"), "console stream");
    let mut patient_watch = PatientWatch::new();

    // Wait for the relay (or a direct patient) to subscribe, so the session starts complete.
    let wait_until = Instant::now() + Duration::from_secs_f64(a.wait_for_subscriber_s.max(0.0));
    loop {
        let matching = cmd_pub.matching_status().wait().map(|m| m.matching()).unwrap_or(false);
        if matching || Instant::now() >= wait_until || stop.load(Ordering::SeqCst) {
            if !matching {
                tracing::warn!(key = %keys.console_cmd, "no subscriber yet; streaming anyway");
            }
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }

    let start_ns = clock.now_ns();
    let mut seq: u64 = 0;
    let mut pending_reset_at: Vec<f64> = a.reset_at_s.clone();
    pending_reset_at.sort_by(|x, y| x.total_cmp(y));
    let mut estop_handled_at: Option<Instant> = None;
    let mut requests = Requests::new(new_stream_id());
    let mut abort_episode: Option<Instant> = None;
    let mut send_errors = 0u64;
    let (mut next_status_ns, mut status_publish_errors) = (0u64, 0u64);
    let mut buf = Vec::with_capacity(128);
    let mut last_mp: [Option<MotionPrimitive>; ARM_COUNT] = [None; ARM_COUNT];
    for (t_s, delta, pedal, mp) in plan {
        if stop.load(Ordering::SeqCst) {
            break;
        }
        sleep_until(clock.instant_at(start_ns + (t_s * 1e9) as u64), 100_000);
        seq += 1;
        let cmd = SurgeonCommand {
            session_id: a.session,
            stream_id,
            seq,
            sent_ns: unix_time_ns(),
            flags: if pedal { flags::PEDAL_ENGAGED } else { 0 },
            delta,
        };
        buf.clear();
        let msg = Message::SurgeonCommand(cmd);
        msg.encode_into(&mut buf);
        if !cmd_presence.present() {
            sent_without_subscriber += 1;
        }
        let sent_at_ns = clock.now_ns();
        if cmd_pub.put(buf.clone()).wait().is_err() {
            send_errors += 1;
        }
        if let Ok(mut rt) = round_trips.lock() {
            rt.on_sent(seq, sent_at_ns);
            if sent_at_ns >= next_status_ns {
                next_status_ns = sent_at_ns + CONSOLE_STATUS_PERIOD_MS * 1_000_000;
                let status = serde_json::to_string(&rt.status(seq)).unwrap_or_default();
                if status_pub.put(status).wait().is_err() {
                    status_publish_errors += 1;
                }
            }
        }
        if let Message::SurgeonCommand(c) = &msg {
            record_tx.send(&records::COMMAND_SENT, clock.now_ns(), CommandRecord::new(c, None));
        }
        // The source's ground-truth motion primitives, when they change.
        if mp != last_mp {
            last_mp = mp;
            let arms = mp.iter().map(|m| m.map(|m| m.label().to_string())).collect();
            record_tx.send(&records::MOTION_PRIMITIVE, clock.now_ns(), MotionPrimitiveRecord { seq, arms });
        }

        patient_watch.check(&observed);

        // Resets: asked for by a key, at fixed times, or after E-Stop; sent until acknowledged.
        let mut reset_now = keys_asked.reset.swap(false, Ordering::SeqCst);
        while pending_reset_at.first().is_some_and(|t| *t <= t_s) {
            pending_reset_at.remove(0);
            reset_now = true;
        }
        if let (Some(after), Ok(seen)) = (a.reset_after_estop_s, observed.estop_seen_at.lock()) {
            if let Some(seen) = *seen {
                if estop_handled_at != Some(seen) && seen.elapsed().as_secs_f64() >= after {
                    estop_handled_at = Some(seen);
                    reset_now = true;
                }
            }
        }
        if reset_now {
            requests.reset.request();
        }
        let mode = observed.last_mode();
        if abort_due(&a, &observed, mode, &mut abort_episode) | keys_asked.abort.swap(false, Ordering::SeqCst) {
            requests.abort.request();
        }
        let acks = Acks {
            resets: observed.resets_acknowledged.load(Ordering::SeqCst),
            aborts: observed.aborts_acknowledged.load(Ordering::SeqCst),
        };
        requests.poll(a.session, clock.now_ns(), (mode, acks), [&reset_pub, &abort_pub], Some(&record_tx));
    }
    let elapsed_s = (clock.now_ns() - start_ns) as f64 / 1e9;
    // Let the last feedback and mode events arrive before closing.
    std::thread::sleep(Duration::from_millis(200));
    drop(_mode_sub);
    drop(_fb_sub);
    let stats = json!({
        "session_id": a.session,
        "source": describe,
        "rate_hz": rate_hz,
        "sent": seq,
        "send_errors": send_errors,
        "status_publish_errors": status_publish_errors,
        // Command sent -> the first feedback echoing it, on this console's clock (round_trip).
        "round_trip_ms": round_trips.lock().ok().map(|r| r.summary()),
        "sent_without_subscriber": sent_without_subscriber,
        "patient_silences": patient_watch.silences,
        "duration_s": elapsed_s,
        "request_send_errors": requests.send_errors,
        // Requests made, sends (first attempts and retries), acknowledged, dropped as moot.
        "resets_sent": requests.reset.requested,
        "reset_attempts": requests.reset.attempts,
        "resets_acknowledged": requests.reset.acknowledged,
        "resets_moot": requests.reset.moot,
        "resets_pending_at_exit": requests.reset.is_pending(),
        "aborts_sent": requests.abort.requested,
        "abort_attempts": requests.abort.attempts,
        "aborts_acknowledged": requests.abort.acknowledged,
        "feedback_received": observed.feedback.load(Ordering::Relaxed),
        "mode_events_received": observed.mode_events.load(Ordering::Relaxed),
        "estop_entries_seen": observed.estop_entries.load(Ordering::Relaxed),
        "live_keys_ignored_while_released": keys_asked.ignored_while_released.load(Ordering::Relaxed),
        "last_mode": observed.last_mode().map(|m| m.name()),
        "mode_learned_from_feedback": observed.mode.lock().map(|m| m.feedback_overrides()).unwrap_or(0),
    });
    // Close the session first: its callbacks hold recording senders, and the recorder
    // finishes once every sender is gone.
    if let Err(e) = session.close().wait() {
        tracing::warn!(error = %e, "closing the zenoh session");
    }
    let mut stats = stats;
    stats["records_dropped"] = json!(record_tx.dropped());
    drop(record_tx);
    if let Some(thread) = recorder {
        let written = thread.finish().context("recording")?;
        tracing::info!(messages = written, "recording closed");
    }
    let text = serde_json::to_string_pretty(&stats)?;
    println!("{text}");
    if let Some(p) = &a.stats_out {
        std::fs::write(p, &text).with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_console_config_documents_the_defaults() {
        let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../configs/console.toml");
        let c = load_console_config(Some(&path)).unwrap();
        assert_eq!(c.console_csv, ConsoleCsvScale::default());
        assert_eq!(c.live, LiveConfig::default());
    }

    #[test]
    fn a_bad_axis_mapping_is_refused_with_the_key() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.toml");
        std::fs::write(&path, "[console_csv]\nrotation_axis_from = [0, 0, 2]\n").unwrap();
        let e = load_console_config(Some(&path)).unwrap_err().to_string();
        assert!(e.contains("rotation_axis_from") && e.contains("c.toml"), "{e}");
    }
}
