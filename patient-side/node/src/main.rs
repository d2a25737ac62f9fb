//! `patient-side`: the patient-side node and its tools. See `patient-side --help`.

#![allow(clippy::needless_range_loop)] // per-arm parallel arrays

mod ablation_cli;
mod eval_cli;
mod foxglove_server;
mod learn_cli;
mod library_cli;
mod live_accuracy;
mod live_predictor;
mod live_recognizer;
mod loop_timing;
mod model_thread;
mod node;
mod offline;
mod plan_worker;
mod predictor_cli;
mod report_cli;
mod resim;
mod view_cli;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::{anyhow, Context, Result};
use clap::{Args, Parser, Subcommand};
use patient_eval::metrics::{path_error, Anchor, IntendedPath, StateSample};
use patient_stack::config::PatientConfig;
use serde_json::{json, Value};
use teleop_node::cli::{init_logging, ZenohArgs};
use teleop_protocol::wire::{flags, Mode, ARM_COUNT};
use teleop_record::{read_recording_topics, records, RecordingContents};

#[derive(Parser)]
#[command(
    name = "patient-side",
    version,
    about = "Patient-side node of the teleoperation stack: network monitor, recovery controller, simulated dVRK PSMs.",
    long_about = "Patient-side node of the teleoperation stack.\n\n\
    `run` subscribes to surgeon commands (teleop/<session>/patient/cmd, or console/cmd with --direct), \
    runs the network monitor, the switching timer and the four-mode recovery controller \
    (Teleoperation, Short-Term Recovery, Long-Term Recovery, E-Stop) at 1 kHz, drives two simulated dVRK \
    PSMs with a 1 kHz joint PD loop, publishes feedback at 100 Hz and every mode change, and records \
    everything to MCAP. E-Stop is left only by a surgeon reset (teleop/<session>/console/reset).\n\n\
    `summarize` joins the console's, relay's and patient's records of a session into one summary.\n\n\
    `eval` replays data-set trials through the netem models, the controller and the simulated arms in \
    virtual time and writes Fig. 7, Table II and Fig. 8 (Markdown, CSV, PNG) under --out."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the live node.
    Run(RunArgs),
    /// Join a session's records into summary JSON (packets, modes, resets, path RMSE).
    Summarize(SummarizeArgs),
    /// Print the default configuration (TOML) and exit.
    DefaultConfig,
    /// Run the paper's experiments in virtual time (Fig. 7, Table II, Fig. 8) on a data set,
    /// or score the MP recognizer per fold (`eval recognition`).
    Eval(eval_cli::EvalArgs),
    /// Train a learned model (`train recognizer`) on a data set, seeded and reproducible.
    Train(offline::TrainArgs),
    /// Write a session folder's report: report.html with PNG figures (paths, timers, bursts,
    /// the summary table).
    Report(report_cli::ReportArgs),
    /// Replay a live session's recorded inputs through the same control loop in virtual time
    /// and check that every executed command and mode transition comes out bit for bit.
    Resim(ResimArgs),
    /// The live 3D view: serve a running session to Foxglove over its WebSocket protocol
    /// (both PSMs' /tf and tool poses, the commanded and executed paths, the mode events),
    /// on the recordings' topics, so deploy/foxglove/teleop.json shows live and recorded
    /// sessions alike. Its own node: nothing is added to the patient's loop.
    View(view_cli::ViewArgs),
}

#[derive(Args)]
struct ResimArgs {
    /// A recording of `patient-side run --record` (session.mcap).
    recording: PathBuf,
    /// Print the report as JSON (identical, compared, mismatches, first_mismatch, ticks, ...).
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct RunArgs {
    /// Session id (selects the key expressions teleop/<session>/...).
    #[arg(long, default_value_t = 1)]
    session: u32,
    /// Configuration (TOML; see configs/patient.toml). Defaults apply to every key not given.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Subscribe to the console's command key directly (no relay in between).
    #[arg(long)]
    direct: bool,
    /// Start latched in E-Stop (sets `controller.start_in_estop`): the arms hold until the
    /// surgeon's reset. For a restart after a crash mid-session (the systemd unit uses it).
    #[arg(long)]
    start_in_estop: bool,
    /// Record the session to this MCAP file.
    #[arg(long, value_name = "FILE")]
    record: Option<PathBuf>,
    /// Write the exit summary (JSON) to this file as well as to stdout.
    #[arg(long, value_name = "FILE")]
    summary_out: Option<PathBuf>,
    /// Stop after this many seconds (default: run until SIGINT/SIGTERM).
    #[arg(long, value_name = "SECONDS")]
    duration_s: Option<f64>,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

#[derive(Args)]
struct SummarizeArgs {
    /// The patient's recording (session.mcap).
    #[arg(long, value_name = "FILE")]
    patient_mcap: PathBuf,
    /// The patient's exit summary (JSON from `run --summary-out`). Optional: a node that
    /// crashed never wrote one, and its modes, transitions, resets and duration are then
    /// read from the recording (its controller counters are only in the summary).
    #[arg(long, value_name = "FILE")]
    patient_summary: Option<PathBuf>,
    /// The console's recording (gives the intended path, lost packets included).
    #[arg(long, value_name = "FILE")]
    console_mcap: Option<PathBuf>,
    /// The console's exit summary (JSON).
    #[arg(long, value_name = "FILE")]
    console_summary: Option<PathBuf>,
    /// The relay's exit statistics (JSON from `netem-relay run --stats-out`).
    #[arg(long, value_name = "FILE")]
    relay_stats: Option<PathBuf>,
    /// Write the summary here (also printed to stdout).
    #[arg(long, value_name = "FILE")]
    out: Option<PathBuf>,
}

/// `resim`: exits non-zero when the replay differs, so scripts can gate on it.
fn resim_command(a: ResimArgs) -> Result<()> {
    let report = resim::resim(&a.recording)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "{}: {} ({} ticks, {} outputs compared: {} executed commands, {} transitions; {} mismatches)",
            report.recording,
            if report.identical { "identical" } else { "DIFFERS" },
            report.ticks,
            report.compared,
            report.executed_commands,
            report.transitions,
            report.mismatches
        );
        if let Some(m) = &report.first_mismatch {
            println!("first mismatch: {m:#}");
        }
    }
    if report.identical {
        Ok(())
    } else {
        Err(anyhow!("resim differs from the recording ({} mismatches)", report.mismatches))
    }
}

fn main() -> std::process::ExitCode {
    teleop_node::cli::exit_code(dispatch())
}

fn dispatch() -> Result<()> {
    init_logging();
    match Cli::parse().command {
        Command::Run(a) => run(a),
        Command::Summarize(a) => summarize(a),
        Command::Eval(a) => eval_cli::run(a),
        Command::Train(a) => match a.model {
            offline::Model::Recognizer => learn_cli::train_recognizer_command(a),
            offline::Model::Predictor => predictor_cli::train_predictor_command(a),
            offline::Model::Primitives => library_cli::train_primitives_command(a),
        },
        Command::Resim(a) => resim_command(a),
        Command::Report(a) => report_cli::run(a),
        Command::View(a) => view_cli::run(a),
        Command::DefaultConfig => {
            print!("{}", toml::to_string_pretty(&PatientConfig::default())?);
            Ok(())
        }
    }
}

fn run(a: RunArgs) -> Result<()> {
    let (mut config, config_text) = match &a.config {
        Some(p) => {
            let c = PatientConfig::load(p)?;
            (c, std::fs::read_to_string(p).unwrap_or_default())
        }
        None => {
            let c = PatientConfig::default();
            let t = toml::to_string(&c)?;
            (c, t)
        }
    };
    // Recorded in config_effective_toml, so resim starts latched too.
    config.controller.start_in_estop |= a.start_in_estop;
    if let Some(d) = a.duration_s {
        if !(d > 0.0 && d.is_finite()) {
            return Err(anyhow!("--duration-s must be a positive number of seconds, got {d}"));
        }
    }
    // The learned models' matrix products on one thread: the other core is the control loop's.
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        std::env::set_var("RAYON_NUM_THREADS", "1");
    }
    let stop = Arc::new(AtomicBool::new(false));
    let handler_stop = stop.clone();
    ctrlc::set_handler(move || handler_stop.store(true, Ordering::SeqCst)).context("installing the signal handler")?;
    let summary = node::run(
        node::NodeOptions {
            session_id: a.session,
            config,
            config_text,
            zenoh: a.zenoh.options(),
            direct: a.direct,
            record: a.record,
            duration_s: a.duration_s,
        },
        stop,
    )?;
    let text = serde_json::to_string_pretty(&summary)?;
    println!("{text}");
    if let Some(p) = &a.summary_out {
        std::fs::write(p, &text).with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}

fn read_json(path: &Path) -> Result<Value> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{} is not JSON", path.display()))
}

fn mode_from_name(name: &str) -> Option<Mode> {
    Mode::ALL.into_iter().find(|m| m.name() == name)
}

/// The anchors and 100 Hz states of a patient recording; records that do not have their
/// topic's shape are counted in the last value.
fn patient_samples(rec: &RecordingContents) -> (Vec<Anchor>, Vec<StateSample>, u64) {
    let mut unreadable = 0u64;
    let to3 = |v: &[f64; 3]| nalgebra::Vector3::from(*v);
    let mut anchors = Vec::new();
    for r in rec.records(&records::ANCHOR) {
        match r {
            Ok((_, a)) if a.arms.len() == ARM_COUNT => anchors
                .push(Anchor { base_seq: a.base_seq, position_m: std::array::from_fn(|i| to3(&a.arms[i].position_m)) }),
            _ => unreadable += 1,
        }
    }
    let mut samples = Vec::new();
    for r in rec.records(&records::PATIENT_STATE) {
        let sample = r.ok().and_then(|(time_ns, st)| {
            (st.arms.len() == ARM_COUNT).then_some(())?;
            Some(StateSample {
                time_ns,
                mode: mode_from_name(&st.mode)?,
                head_seq: st.head_seq,
                measured_m: std::array::from_fn(|i| to3(&st.arms[i].measured_m)),
                reference_m: std::array::from_fn(|i| to3(&st.arms[i].reference_m)),
            })
        });
        match sample {
            Some(s) => samples.push(s),
            None => unreadable += 1,
        }
    }
    (anchors, samples, unreadable)
}

/// The console's sent commands as `(seq, Δp per arm)`, zero where the pedal was released;
/// with the number of records that were not valid commands.
/// What the exit summary would say, from the patient's recording alone: the transitions,
/// the modes visited, the final mode, the time in each mode, the resets and the duration.
fn patient_from_recording(rec: &RecordingContents) -> Result<Value> {
    let offset_ns: u64 = rec.metadata.get("time_offset_ns").and_then(|s| s.parse().ok()).unwrap_or(0);
    let start_ns = rec
        .records(&records::LOOP_START)
        .next()
        .transpose()?
        .map(|(_, r)| r.start_ns)
        .ok_or_else(|| anyhow!("the recording has no /patient/loop_start: give --patient-summary"))?;
    let end_ns = rec.messages.last().map_or(start_ns, |m| m.log_time_ns.saturating_sub(offset_ns)).max(start_ns);
    let events: Vec<records::ModeEventRecord> =
        rec.records(&records::PATIENT_MODE_EVENT).filter_map(|r| r.ok().map(|(_, e)| e)).collect();
    let mut time_in_mode = [0u64; 4];
    let (mut mode, mut since) = (Mode::Teleoperation, start_ns);
    let mut visited = vec![Mode::Teleoperation.name()];
    for e in &events {
        let Some(to) = mode_from_name(&e.to) else { continue };
        time_in_mode[mode as usize] += e.time_ns.saturating_sub(since);
        (mode, since) = (to, e.time_ns.max(since));
        if !visited.contains(&to.name()) {
            visited.push(to.name());
        }
    }
    time_in_mode[mode as usize] += end_ns.saturating_sub(since);
    Ok(json!({
        "from_recording": true,
        "duration_s": end_ns.saturating_sub(start_ns) as f64 / 1e9,
        "final_mode": mode.name(),
        "modes_visited": visited,
        "time_in_mode_s": Mode::ALL.iter().map(|m| (m.name().to_string(), json!(time_in_mode[*m as usize] as f64 / 1e9))).collect::<serde_json::Map<_, _>>(),
        "mode_transitions_total": events.len(),
        "mode_transitions": events.iter().map(|e| json!({
            "event_seq": e.event_seq, "time_s": e.time_ns.saturating_sub(start_ns) as f64 / 1e9,
            "from": e.from, "to": e.to, "reason": e.reason, "head_seq": e.head_seq,
        })).collect::<Vec<_>>(),
        "resets_received": rec.count(records::PATIENT_RESET.name),
        "malformed_packets": rec.count(records::MALFORMED.name),
    }))
}

/// From the recording's mode events: whether E-Stop was left by a surgeon reset, whether
/// only by one, and how many event records were unreadable.
fn estop_exits(rec: &RecordingContents) -> (bool, bool, u64) {
    let (mut by_reset, mut only_by_reset, mut unreadable) = (false, true, 0u64);
    for r in rec.records(&records::PATIENT_MODE_EVENT) {
        match r {
            Ok((_, e)) if e.from == Mode::EStop.name() => {
                if e.reason == "SurgeonReset" {
                    by_reset = true;
                } else {
                    only_by_reset = false;
                }
            }
            Ok(_) => {}
            Err(_) => unreadable += 1,
        }
    }
    (by_reset, only_by_reset, unreadable)
}

type SentMotion = (u64, [nalgebra::Vector3<f64>; ARM_COUNT]);

fn sent_motion(rec: &RecordingContents) -> (Vec<SentMotion>, u64) {
    let mut unreadable = 0u64;
    let mut out = Vec::new();
    for r in rec.records(&records::COMMAND_SENT) {
        match r.ok().and_then(|(_, c)| Some((c.seq, c.flags, records::delta_of(&c.arms)?))) {
            Some((seq, f, d)) => out.push((
                seq,
                d.arms.map(|a| if flags::drives_robot(f) { a.delta_position_m } else { nalgebra::Vector3::zeros() }),
            )),
            None => unreadable += 1,
        }
    }
    (out, unreadable)
}

/// `long_term` of the session summary, from the recording's `/patient/long_term` records (so
/// it survives a crash): the episodes, and the last one's safe state (each criterion), plan
/// and time to the safe state; `safe_state_reached` is null while no episode ended.
fn long_term_from_recording(rec: &teleop_record::RecordingContents, patient: &Value) -> Value {
    let events: Vec<Value> = rec.records(&records::LONG_TERM).filter_map(|r| r.ok().map(|(_, v)| v)).collect();
    let episodes = events.iter().filter(|e| e["event"] == "plan").count();
    let last_end = events.iter().rev().find(|e| e["event"] == "end");
    let last_plan = events.iter().rev().find(|e| e["event"] == "plan");
    json!({
        "kind": patient.get("long_term").and_then(|l| l.get("kind")).cloned().unwrap_or(Value::Null),
        "episodes": episodes,
        "safe_state_reached": last_end.map(|e| e["safe_state_reached"].clone()),
        "safe_state": last_end.map(|e| e["safe_state"].clone()),
        "failed": last_end.map(|e| e["failed"].clone()),
        "time_to_safe_state_s": last_end.map(|e| e["time_to_safe_state_s"].clone()),
        "plan": last_end.or(last_plan).map(|e| e["plan"].clone()),
    })
}

/// The patient topics `summarize` reads; the others (the 1 kHz ticks, executed commands,
/// poses, monitor) are only counted.
const SUMMARIZED_PATIENT_TOPICS: [&str; 7] = [
    records::ANCHOR.name,
    records::LONG_TERM.name,
    records::LOOP_START.name,
    records::PATIENT_MODE_EVENT.name,
    records::PATIENT_RESET.name,
    records::PATIENT_STATE.name,
    records::RECOGNIZED_MP.name,
];

fn summarize(a: SummarizeArgs) -> Result<()> {
    let patient_rec = read_recording_topics(&a.patient_mcap, |t| SUMMARIZED_PATIENT_TOPICS.contains(&t))?;
    let patient = match &a.patient_summary {
        Some(p) => read_json(p)?,
        None => patient_from_recording(&patient_rec)?,
    };
    let relay = a.relay_stats.as_deref().map(read_json).transpose()?;
    let console = a.console_summary.as_deref().map(read_json).transpose()?;
    let console_rec = a
        .console_mcap
        .as_deref()
        .map(|p| {
            read_recording_topics(p, |t| [records::COMMAND_SENT.name, records::MOTION_PRIMITIVE.name].contains(&t))
        })
        .transpose()?;

    let (anchors, samples, unreadable_patient) = patient_samples(&patient_rec);
    let sent_commands = console_rec.as_ref().map(sent_motion);
    let path_report = sent_commands.as_ref().map(|(sent, _)| {
        let path = IntendedPath::from_commands(sent.iter().copied());
        path_error(&path, &anchors, &samples)
    });

    let transitions = patient.get("mode_transitions").cloned().unwrap_or(json!([]));
    // Was E-Stop left only by a reset? Every transition is in the recording (the exit
    // summary lists only the newest).
    let (estop_left_by_reset, estop_left_only_by_reset, unreadable_events) = estop_exits(&patient_rec);
    let g = |v: &Option<Value>, k: &str| v.as_ref().and_then(|v| v.get(k)).cloned().unwrap_or(Value::Null);
    let sent = console_rec.as_ref().map(|c| c.count(records::COMMAND_SENT.name));
    let summary = json!({
        "packets": {
            "sent": sent.map(Value::from).unwrap_or_else(|| g(&console, "sent")),
            "relay_received": g(&relay, "received"),
            "dropped": g(&relay, "dropped"),
            "dropped_loss": relay.as_ref().map(|r| r["drops_by_cause"]["loss"].clone()).unwrap_or(Value::Null),
            "dropped_outage": relay.as_ref().map(|r| r["drops_by_cause"]["outage"].clone()).unwrap_or(Value::Null),
            "drops_by_cause": g(&relay, "drops_by_cause"),
            "relay_release_error_us": g(&relay, "release_error_us"),
            "delivered": g(&relay, "delivered"),
            "relay_loss_rate": g(&relay, "loss_rate"),
            "relay_mean_burst_length": g(&relay, "mean_burst_length"),
            "patient_received": patient_rec.count(records::COMMAND_RECEIVED.name),
            "patient_malformed": patient.get("malformed_packets").cloned().unwrap_or(Value::Null),
        },
        "modes_visited": patient.get("modes_visited").cloned().unwrap_or(Value::Null),
        "time_in_mode_s": patient.get("time_in_mode_s").cloned().unwrap_or(Value::Null),
        "mode_transitions": transitions,
        "final_mode": patient.get("final_mode").cloned().unwrap_or(Value::Null),
        "reset": {
            "resets_sent": g(&console, "resets_sent"),
            "resets_received": patient.get("resets_received").cloned().unwrap_or(Value::Null),
            "estop_left_by_reset": estop_left_by_reset,
            "estop_left_only_by_reset": estop_left_only_by_reset,
        },
        "position_rmse_mm": path_report.as_ref().and_then(|r| r.position_rmse_mm),
        "recognition": console_rec.as_ref().and_then(|c| live_accuracy::live_accuracy(&patient_rec, c)),
        "long_term": long_term_from_recording(&patient_rec, &patient),
        "path_error": path_report,
        "controller": patient.get("controller").cloned().unwrap_or(Value::Null),
        // Switches to Short-Term Recovery whose awaited packet then arrived (late, not lost).
        "false_triggers": patient.get("controller").and_then(|c| c.get("false_triggers")).cloned().unwrap_or(Value::Null),
        "recordings": {
            "patient": a.patient_mcap.display().to_string(),
            "patient_truncated": patient_rec.truncated,
            "patient_unreadable_records": unreadable_patient + unreadable_events,
            "console_unreadable_records": sent_commands.as_ref().map(|(_, n)| *n),
            "console": a.console_mcap.as_ref().map(|p| p.display().to_string()),
        },
        "duration_s": patient.get("duration_s").cloned().unwrap_or(Value::Null),
    });
    let text = serde_json::to_string_pretty(&summary)?;
    println!("{text}");
    if let Some(p) = &a.out {
        std::fs::write(p, &text).with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}
