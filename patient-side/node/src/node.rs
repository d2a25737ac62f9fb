//! The live patient node: the thin shell around the sans-IO core.
//!
//! Threads:
//! - Zenoh callbacks decode packets and hand them, time-stamped, to the control thread;
//! - **control** (1 kHz): recovery controller → Cartesian reference and envelope → setpoint;
//! - **robot** (1 kHz): IK + joint PD + joint dynamics of both simulated PSMs;
//! - **feedback** (100 Hz): publishes robot feedback (with the latched mode), records poses
//!   and state;
//! - **mode-events**: publishes every mode transition reliably (congestion control Block
//!   here, never in the control loop); a failed put is counted;
//! - **recognizer** and **predictor** (30 Hz, `SCHED_IDLE`): the learned models, off the
//!   control thread (`live_recognizer`, `live_predictor`); their outputs reach the loop
//!   through slots it takes without waiting, and it records what it took, for resim;
//! - **recorder**: the only thread that touches the MCAP file (no disk I/O in the loops).
//!
//! [`run`] is these phases in order: recording, Zenoh inputs (`inputs`), the robot, feedback
//! and mode threads (`robot_threads`), the control loop (`control`), then the join and the
//! summary (`summary`). The four modules share this file's imports (`use super::*`): they
//! are one shell, split by thread.

use std::collections::BTreeMap;
use std::ops::ControlFlow;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver};
use std::sync::{Arc, Mutex};

use anyhow::{anyhow, Context, Result};
use patient_core::context::MotionContext;
use patient_core::controller::{CommandOrigin, ModeTransition, ReceivedCommand, RecoveryController};
use patient_core::horizon::Horizon;
use patient_core::tick_inputs::{
    PlanRequest, RequestKind, SurgeonRequest, TickInputs, PATIENT_TICK, TICK_FORMAT_KEY, TICK_FORMAT_VERSION,
};
use patient_robot::arm::SimulatedArm;
use patient_stack::config::PatientConfig;
use patient_stack::frames::{mode_event_record, world_from_base, ARM_FRAMES, TOOL_FRAMES};
use patient_stack::runtime::{self, LoopIo};
use patient_stack::tick::{PatientLoop, TickOutput};

use crate::loop_timing::LoopTiming;
use crate::plan_worker::{PlanWorker, PlanWorkerOutcome};
use crate::{live_predictor, live_recognizer};
use serde_json::{json, Value};
use teleop_node::clock::{sleep_until, unix_time_ns, Clock, MonotonicClock};
use teleop_node::ingress::{Ingress, Refused};
use teleop_node::net::{open_session, ZenohOptions};
use teleop_protocol::keys::SessionKeys;
use teleop_protocol::pose::ArmPose;
use teleop_protocol::task::MotionPrimitive;
use teleop_protocol::wire::{Message, Mode, ModeEvent, RobotFeedback, ARM_COUNT};
use teleop_protocol::RateLimiter;
use teleop_record::records::{
    self, AnchorArm, AnchorRecord, ArmStateRecord, CommandRecord, ExecutedRecord, LoopStartRecord, MalformedRecord,
    MonitorRecord, PatientStateRecord, ResetRecord,
};
use teleop_record::{frame_transform, pose_in_frame, RecordSender, Recorder, RecorderThread};
use zenoh::Wait;

mod control;
mod inputs;
mod robot_threads;
mod summary;

use control::*;
use inputs::*;
use robot_threads::*;
use summary::*;

/// What the node needs to run.
pub struct NodeOptions {
    pub session_id: u32,
    pub config: PatientConfig,
    /// The configuration as text, embedded in the recording.
    pub config_text: String,
    pub zenoh: ZenohOptions,
    /// Subscribe to the console's key instead of the relay's.
    pub direct: bool,
    pub record: Option<PathBuf>,
    pub duration_s: Option<f64>,
}

/// The patient's recording: typed records (`teleop_record::records`), turned into JSON in
/// the recorder thread.
type Recording = RecordSender;

/// Starts the recorder thread when `--record` was given.
fn start_recording(opts: &NodeOptions, time_offset_ns: u64) -> Result<(Recording, Option<RecorderThread>)> {
    let Some(path) = &opts.record else { return Ok((Recording::disabled(), None)) };
    let mut meta = BTreeMap::new();
    meta.insert("node".into(), "patient-side".into());
    meta.insert("session_id".into(), opts.session_id.to_string());
    meta.insert("config_toml".into(), opts.config_text.clone());
    // Every key with the value it ran with (resim reads this; a file may leave keys out).
    meta.insert("config_effective_toml".into(), toml::to_string(&opts.config).unwrap_or_default());
    meta.insert("timer".into(), format!("{:?}", opts.config.timer.kind));
    meta.insert(TICK_FORMAT_KEY.into(), TICK_FORMAT_VERSION.to_string());
    let mut rec = Recorder::create(path, time_offset_ns, meta)?;
    rec.add_topics(&[
        records::COMMAND_RECEIVED.channel(),
        records::COMMAND_EXECUTED.channel(),
        records::PATIENT_MODE_EVENT.channel(),
        PATIENT_TICK.channel(),
        records::LOOP_START.channel(),
        records::PATIENT_RESET.channel(),
        records::PATIENT_STATE.channel(),
        records::ANCHOR.channel(),
        records::MONITOR.channel(),
        records::MALFORMED.channel(),
        records::RECOGNIZED_MP.channel(),
        records::LONG_TERM.channel(),
        records::TOOL_POSE[0].channel(),
        records::TOOL_POSE[1].channel(),
        records::TF.channel(),
    ])?;
    let (sender, thread) = RecorderThread::spawn(rec)?;
    Ok((sender, Some(thread)))
}

/// Runs the node until `stop` is set (or `duration_s` passes); returns the exit summary.
pub fn run(opts: NodeOptions, stop: Arc<AtomicBool>) -> Result<Value> {
    let keys = SessionKeys::new(opts.session_id);
    let clock = MonotonicClock::new();
    let time_offset_ns = unix_time_ns();
    let (recording, recorder) = start_recording(&opts, time_offset_ns)?;

    let recognizer = live_recognizer::load(&opts.config.recognizer, opts.config.task_frame.task_frame())?;
    let predictor = live_predictor::load(&opts.config)?;
    let session = open_session(&opts.zenoh)?;
    let cmd_key = if opts.direct { keys.console_cmd.clone() } else { keys.patient_cmd.clone() };
    // Feedback is periodic and superseded by the next one: Zenoh's default (drop under
    // congestion, counted). Mode events must arrive: they block, in their own thread.
    let feedback_pub = session
        .declare_publisher(keys.feedback.clone())
        .wait()
        .map_err(|e| anyhow!("publisher {}: {e}", keys.feedback))?;
    let mode_pub = session
        .declare_publisher(keys.mode.clone())
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .map_err(|e| anyhow!("publisher {}: {e}", keys.mode))?;
    let (mode_tx, mode_thread) = spawn_mode_publisher(mode_pub)?;
    let inputs = subscribe_inputs(&session, [&cmd_key, &keys.reset, &keys.abort], opts.session_id, clock, &recording)?;

    let arm0 = SimulatedArm::new(opts.config.robot.clone());
    let home = arm0.measured();
    let sh = Shared::at_home(&stop, &arm0);
    let robot = spawn_robot(&opts.config, home, clock, sh.clone())?;
    let status_pub = session
        .declare_publisher(keys.patient_status.clone())
        .wait()
        .map_err(|e| anyhow!("publisher {}: {e}", keys.patient_status))?;
    let fo = FeedbackOptions {
        session_id: opts.session_id,
        period_ns: (1e9 / opts.config.feedback_rate_hz) as u64,
        time_offset_ns,
        status_pub,
        status_every: ((teleop_protocol::status::PATIENT_STATUS_PERIOD_MS as f64 * 1e-3 * opts.config.feedback_rate_hz)
            .round() as u64)
            .max(1),
    };
    let feedback = spawn_feedback(feedback_pub, fo, clock, sh.clone(), recording.clone())?;
    let recognizer_thread = match recognizer {
        Some(r) => Some(start_recognizer(r, &session, &keys, clock, &sh, &recording)?),
        None => None,
    };
    let predictor_thread = predictor.map(|p| start_predictor(p, clock, &sh)).transpose()?;
    tracing::info!(session = opts.session_id, command_key = %cmd_key, timer = ?opts.config.timer.kind, "patient side running");
    let outcome = control_loop(&opts, &inputs, clock, home, &sh, &recording, &mode_tx);
    stop.store(true, Ordering::SeqCst);
    drop(mode_tx);
    let threads =
        Threads { robot, feedback, recognizer: recognizer_thread, predictor: predictor_thread, mode: mode_thread };
    let (counters, robot_timing) = join_threads(threads, inputs, session)?;
    let mut summary = summary_json(&opts, &outcome, &counters, &sh, &recording);
    summary["loop_timing"] = json!({
        "control": outcome.tally.timing.summary(),
        "control_long_term_first_s": outcome.tally.long_term_first_s.summary(),
        "robot_pd": robot_timing.summary(),
    });
    summary["planner_thread"] = json!({"outcome": outcome.planner, "requests_undelivered": outcome.plans_undelivered});
    finish_recording(recording, recorder)?;
    Ok(summary)
}

/// The node's threads besides the control loop, to join at the end.
struct Threads {
    robot: std::thread::JoinHandle<LoopTiming>,
    feedback: std::thread::JoinHandle<u64>,
    recognizer: Option<std::thread::JoinHandle<live_recognizer::RecognizerOutcome>>,
    predictor: Option<std::thread::JoinHandle<live_predictor::PredictorOutcome>>,
    mode: std::thread::JoinHandle<u64>,
}

/// Joins the threads once `stop` is set, closes the inputs and the Zenoh session; the
/// threads' counters and the robot loop's timing.
fn join_threads(t: Threads, inputs: Inputs, session: zenoh::Session) -> Result<(ThreadCounters, LoopTiming)> {
    let robot_result = t.robot.join();
    let feedback = t.feedback;
    let recognizer_thread = t.recognizer;
    let predictor_thread = t.predictor;
    let mode_thread = t.mode;
    let feedback_failed = feedback.join().map_err(|_| anyhow!("the feedback thread panicked"));
    let recognizer_outcome =
        recognizer_thread.map(|h| h.join().map_err(|_| anyhow!("the recognizer thread panicked"))).transpose()?;
    let predictor_outcome =
        predictor_thread.map(|h| h.join().map_err(|_| anyhow!("the predictor thread panicked"))).transpose()?;
    let mode_failed = mode_thread.join().map_err(|_| anyhow!("the mode-event thread panicked"));
    let counters = ThreadCounters {
        malformed: inputs.malformed.load(Ordering::Relaxed),
        requests_refused: inputs.requests_refused.load(Ordering::Relaxed),
        inputs_undelivered: inputs.undelivered.load(Ordering::Relaxed),
        feedback_failed: feedback_failed?,
        mode_events_failed: mode_failed?,
        recognizer: recognizer_outcome,
        predictor: predictor_outcome,
    };
    drop(inputs);
    if let Err(e) = session.close().wait() {
        tracing::warn!(error = %e, "closing the zenoh session");
    }
    let robot_timing =
        robot_result.map_err(|_| anyhow!("the robot PD thread panicked: the arms were not driven to the end"))?;
    Ok((counters, robot_timing))
}

/// Starts the recognizer thread on the measured poses, publishing on the session's MP key.
fn start_recognizer(
    r: live_recognizer::LiveRecognizer,
    session: &zenoh::Session,
    keys: &SessionKeys,
    clock: MonotonicClock,
    sh: &Shared,
    recording: &Recording,
) -> Result<std::thread::JoinHandle<live_recognizer::RecognizerOutcome>> {
    tracing::info!(model = %r.name, "MP recognizer running on the measured poses");
    let publisher = session
        .declare_publisher(keys.recognized_mp.clone())
        .wait()
        .map_err(|e| anyhow!("publisher {}: {e}", keys.recognized_mp))?;
    let state = sh.robot_state.clone();
    let links = live_recognizer::Links {
        stop: sh.stop.clone(),
        measured: Box::new(move || state.lock().map(|s| s.measured).ok()),
        context_slot: sh.context_slot.clone(),
        recognized: sh.recognized.clone(),
        resets_honoured: sh.resets_honoured.clone(),
    };
    live_recognizer::spawn(r, publisher, clock, links, recording.clone())
}

/// Starts the predictor thread on the loop's executed reference.
fn start_predictor(
    p: live_predictor::LivePredictor,
    clock: MonotonicClock,
    sh: &Shared,
) -> Result<std::thread::JoinHandle<live_predictor::PredictorOutcome>> {
    tracing::info!(model = %p.name, "learned short-term predictor running on the executed reference");
    let status = sh.status.clone();
    let links = live_predictor::Links {
        stop: sh.stop.clone(),
        view: Box::new(move || {
            let st = status.lock().ok()?;
            Some(live_predictor::LoopView {
                head_seq: st.head_seq,
                reference: st.reference,
                command_period_ns: st.command_period_ns,
            })
        }),
        recognized: sh.recognized.clone(),
        horizon_slot: sh.horizon_slot.clone(),
        resets_honoured: sh.resets_honoured.clone(),
    };
    live_predictor::spawn(p, clock, links)
}

/// Closes the recording: the recorder thread drains its channel, finishes the file.
fn finish_recording(recording: Recording, recorder: Option<RecorderThread>) -> Result<()> {
    let dropped = recording.dropped();
    drop(recording);
    if let Some(h) = recorder {
        let written = h.finish().context("recording")?;
        tracing::info!(messages = written, dropped, "recording closed");
    }
    Ok(())
}
