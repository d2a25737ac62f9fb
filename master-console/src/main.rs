//! `master-console`: streams the surgeon's incremental commands over Zenoh. See `--help`.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{anyhow, Context, Result};
use clap::{Args, Parser, Subcommand};
use master_console::live_input::LiveConfig;
use master_console::sender::Planned;
use master_console::source::{open_source, packets_at_recorded_times, CommandSource, RecordedSource, SourceOptions};
use teleop_data::console_csv::ConsoleCsvScale;
use teleop_data::interpolation::Interpolation;
use teleop_data::sampler::CommandSampler;
use teleop_node::cli::init_logging;

mod console_node;
mod live_cmd;
mod surgeon_requests;
mod top_cmd;

use console_node::{new_stream_id, run_node, NodeArgs, Plan};
use live_cmd::{open_live, Device, KeyRequests};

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

#[derive(Args)]
struct SourceArgs {
    /// Motion source: `scripted` (synthetic bimanual peg transfer), `synthetic[:SEED]` (a
    /// generated synthetic trial), `compass:PATH` (a COMPASS
    /// kinematics file, or the first trial in a directory), `console-csv:FILE` (a recorded
    /// console session), `netfi-log:FILE` (the same, as the study's network emulator logged
    /// it: LZ4 packet log), `mcap:FILE` (the commands of a recording), or a person live:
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

/// `stream --timing`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
enum StreamTiming {
    /// The source sampled at --rate-hz.
    Rate,
    /// One packet per recorded sample, at its own time.
    Recorded,
}

#[derive(Args)]
#[command(after_long_help = live_help())]
struct StreamArgs {
    #[command(flatten)]
    source: SourceArgs,
    /// Send rate, Hz (with `--timing rate`).
    #[arg(long, default_value_t = 500.0)]
    rate_hz: f64,
    /// When packets are sent: `rate`, the source sampled at --rate-hz (interpolated between
    /// its samples); `recorded`, one packet per recorded sample at its own time, the
    /// recording's cadence, jitter and bunching as they were (a recorded source only:
    /// console-csv:, netfi-log: with its receive times, compass:, mcap:, synthetic:).
    #[arg(long, value_enum, default_value = "rate", value_name = "TIMING")]
    timing: StreamTiming,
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
    /// Console configuration (TOML), for the `console-csv:` and `netfi-log:` scales.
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
        let (pedal_engaged, motion_primitive) = state?;
        Some(Planned { t_s: c.t_s, delta: c.delta, pedal_engaged, motion_primitive })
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
            self.offset_s += self.packets.last().map_or(0.0, |p| p.t_s) + 1e-3;
            self.i = 0;
        }
        let p = self.packets[self.i];
        self.i += 1;
        Some(Planned { t_s: p.t_s + self.offset_s, ..p })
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
        Command::Stream(a) => stream(a),
        Command::Replay(a) => replay(a),
        Command::Dataset(DatasetCommand::Generate { subjects, trials, seed, out }) => {
            generate_dataset(subjects, trials, seed, &out)
        }
        Command::Dataset(DatasetCommand::ConsoleCsv { seconds, rate_hz, seed, out, config }) => {
            write_console_csv(seconds, rate_hz, seed, &out, config.as_ref())
        }
        Command::Top(a) => top_cmd::run(a),
        Command::Inspect(a) => inspect(a),
    }
}

/// `stream`: samples the source at `--rate-hz` and streams the deltas.
fn stream(a: StreamArgs) -> Result<()> {
    positive("--rate-hz", a.rate_hz)?;
    if a.rate_hz > 10_000.0 {
        return Err(anyhow!("--rate-hz must be at most 10000, got {}", a.rate_hz));
    }
    if let Some(d) = a.duration_s {
        positive("--duration-s", d)?;
    }
    if a.node.interactive && Device::from_spec(&a.source.source).is_some() {
        return Err(anyhow!(
            "--interactive reads `r` + Enter from the terminal that --source {} reads: drop it (R resets there)",
            a.source.source
        ));
    }
    let requests = KeyRequests::default();
    let mut source = open(&a.source, &requests)?;
    if a.timing == StreamTiming::Recorded {
        let plan = recorded_plan(source.as_ref(), &a)?;
        return run_node(a.node, plan, requests);
    }
    let start = source.sample(0.0).ok_or_else(|| anyhow!("the source is empty"))?;
    let describe = format!("{} at {} Hz", source.describe(), a.rate_hz);
    let sampler = CommandSampler::new(a.rate_hz, start.poses);
    let packets = Box::new(Sampled { source, sampler, duration_s: a.duration_s });
    run_node(a.node, Plan { packets, describe, rate_hz: a.rate_hz }, requests)
}

/// `stream --timing recorded`: one packet per recorded sample at its own time, up to
/// `--duration-s`, repeated with `--loop`.
fn recorded_plan(source: &dyn CommandSource, a: &StreamArgs) -> Result<Plan> {
    let samples = source.recorded_samples().ok_or_else(|| {
        anyhow!("--timing recorded needs a recorded source (console-csv:, netfi-log:, compass:, mcap:, synthetic:); {} is not one", a.source.source)
    })?;
    let mut packets = packets_at_recorded_times(samples, samples.first().map_or(0.0, |s| s.t_s), 1.0);
    if let Some(d) = a.duration_s {
        packets.retain(|p| p.t_s <= d);
    }
    let span_s = packets.last().map_or(0.0, |p| p.t_s);
    if packets.is_empty() || span_s <= 0.0 {
        return Err(anyhow!("{}: fewer than two recorded samples to send", a.source.source));
    }
    let rate_hz = packets.len() as f64 / span_s;
    let describe =
        format!("{} at its recorded times ({} packets, mean {rate_hz:.1} Hz)", source.describe(), packets.len());
    let packets = Box::new(Replayed { packets, i: 0, offset_s: 0.0, looped: a.source.looped });
    Ok(Plan { packets, describe, rate_hz })
}

/// `replay`: a recording's commands at their own times (scaled by `--rate`).
fn replay(a: ReplayArgs) -> Result<()> {
    positive("--rate", a.rate)?;
    if !(a.start >= 0.0 && a.start.is_finite()) {
        return Err(anyhow!("--start must be ≥ 0 seconds, got {}", a.start));
    }
    let rec = RecordedSource::from_mcap(&a.file, false)?;
    let packets = packets_at_recorded_times(rec.samples(), a.start, a.rate);
    if packets.is_empty() {
        return Err(anyhow!("{}: nothing to replay after --start {} s", a.file.display(), a.start));
    }
    let n = packets.len() as f64;
    let span = packets.last().map_or(0.0, |p| p.t_s);
    let describe = format!("replay of {} ({} packets, ×{})", a.file.display(), packets.len(), a.rate);
    let rate_hz = if span > 0.0 { n / span } else { 0.0 };
    let packets = Box::new(Replayed { packets, i: 0, offset_s: 0.0, looped: a.looped });
    run_node(a.node, Plan { packets, describe, rate_hz }, KeyRequests::default())
}

/// `dataset generate`.
fn generate_dataset(subjects: usize, trials: u32, seed: u64, out: &std::path::Path) -> Result<()> {
    if subjects == 0 || trials == 0 {
        return Err(anyhow!("--subjects and --trials must be at least 1"));
    }
    let started = Instant::now();
    let pb = teleop_node::progress::bar("dataset", subjects as u64 * u64::from(trials), "trials");
    let manifest = teleop_data::synthetic::generate_dataset_with_progress(out, subjects, trials, seed, |done, _| {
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

/// `dataset console-csv`: a synthetic recorded console session and the manifest that says so.
fn write_console_csv(
    seconds: f64,
    rate_hz: f64,
    seed: u64,
    out: &std::path::Path,
    config: Option<&PathBuf>,
) -> Result<()> {
    if !(seconds > 0.0 && rate_hz > 0.0 && rate_hz <= 10_000.0) {
        return Err(anyhow!("--seconds must be > 0 and --rate-hz in (0, 10000]"));
    }
    let scale = load_console_config(config)?.console_csv;
    let text = teleop_data::synthetic::console_session_csv(seconds, rate_hz, seed, &scale)?;
    std::fs::write(out, &text).with_context(|| format!("writing {}", out.display()))?;
    // The CSV format has no room to say it is synthetic: the manifest beside it does, so
    // that `eval --data console-csv:` labels its results synthetic.
    let manifest = teleop_data::dataset::Manifest {
        synthetic: true,
        generator: Some(teleop_data::synthetic::GENERATOR.into()),
        seed: Some(seed),
        ..Default::default()
    };
    let manifest_path = teleop_data::dataset::console_manifest_path(out);
    std::fs::write(&manifest_path, serde_json::to_string_pretty(&manifest)?)
        .with_context(|| format!("writing {}", manifest_path.display()))?;
    println!(
        "{}",
        serde_json::json!({"out": out.display().to_string(), "synthetic": true, "packets": text.lines().count() - 1,
            "rate_hz": rate_hz, "seed": seed})
    );
    Ok(())
}

/// `inspect`: what a source holds.
fn inspect(a: InspectArgs) -> Result<()> {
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
    if !a.json {
        println!("{}", source.describe());
    }
    println!("{}", serde_json::to_string_pretty(&info)?);
    Ok(())
}

fn positive(name: &str, v: f64) -> Result<()> {
    if v > 0.0 && v.is_finite() {
        Ok(())
    } else {
        Err(anyhow!("{name} must be a positive number, got {v}"))
    }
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
