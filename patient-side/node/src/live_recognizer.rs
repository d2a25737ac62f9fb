//! The live node's recognizer thread: the MP recognizer (`patient_learned::live`) on the
//! measured tool poses, in the task frame, at the model's frame rate, off the 1 kHz thread.
//!
//! Each frame it reads the arms' forward kinematics, maps them into the task frame
//! (`[task_frame]`), and once the window is full hands the recognized MP per arm on:
//! - to the controller's `MotionContext` slot (a `Mutex<Option<_>>` the control loop takes
//!   with `try_lock`, so it never waits);
//! - to the robot feedback (its `motion_primitive` field);
//! - to Zenoh, `teleop/<s>/patient/mp` (the record as JSON), and the recording,
//!   `/patient/recognized_mp`.
//!
//! The thread is a `model_thread`, under `SCHED_IDLE`: a waking control
//! loop always preempts it. It never runs on the network's commands. A reset the controller honours empties the
//! window, and the feedback's MP is cleared until the window is full again.

use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64};
use std::sync::{Arc, Mutex};

use anyhow::{anyhow, Context, Result};
use patient_core::context::{ArmActivity, MotionContext};
use patient_learned::live::{OnlineCounters, OnlineRecognizer};
use patient_learned::recognizer::Recognizer;
use patient_stack::config::RecognizerSettings;

use crate::model_thread::{self, FrameTimes, Periodic};
use serde::Serialize;
use teleop_node::clock::MonotonicClock;
use teleop_protocol::frame::TaskFrame;
use teleop_protocol::pose::ArmPose;
use teleop_protocol::task::MotionPrimitive;
use teleop_protocol::wire::ARM_COUNT;
use teleop_protocol::RateLimiter;
use teleop_record::records;
use teleop_record::RecordSender;
use zenoh::Wait;

/// A loaded recognizer and the frame it reads poses in.
pub struct LiveRecognizer {
    online: OnlineRecognizer,
    frame: TaskFrame,
    /// How the summary names the model.
    pub name: String,
}

/// The recognizer `settings` name, loaded (a missing, corrupt or mismatched file is an error
/// now, at start); `None` when it is off.
pub fn load(settings: &RecognizerSettings, frame: TaskFrame) -> Result<Option<LiveRecognizer>> {
    let (model, name) = match settings.model.as_str() {
        RecognizerSettings::OFF => return Ok(None),
        RecognizerSettings::SHIPPED => {
            let (m, _) = patient_learned::shipped::live_recognizer().context("the shipped recognizer")?;
            (m, patient_learned::shipped::LIVE_RECOGNIZER_NAME.to_string())
        }
        path => {
            let (m, _) = Recognizer::load(Path::new(path)).with_context(|| {
                format!("[recognizer] model = \"{path}\": expected {path}.safetensors and {path}.json from `patient-side train recognizer`, or \"shipped\" / \"off\"")
            })?;
            (m, path.to_string())
        }
    };
    let online = OnlineRecognizer::new(model).map_err(|e| anyhow!("recognizer {name}: {e}"))?;
    Ok(Some(LiveRecognizer { online, frame, name }))
}

/// What the recognizer thread shares with the others.
pub struct Links {
    pub stop: Arc<AtomicBool>,
    /// Both arms' measured tool poses (base frames), `None` if unreadable.
    pub measured: Box<dyn Fn() -> Option<[ArmPose; ARM_COUNT]> + Send>,
    pub context_slot: Arc<Mutex<Option<MotionContext>>>,
    pub recognized: Arc<Mutex<[Option<MotionPrimitive>; ARM_COUNT]>>,
    pub resets_honoured: Arc<AtomicU64>,
}

/// What the thread reports at the end (the exit summary's `recognizer`).
#[derive(Debug, Default, Serialize)]
pub struct RecognizerOutcome {
    pub model: String,
    pub counters: OnlineCounters,
    /// Inferences that failed (logged, at most once a second).
    pub errors: u64,
    /// Outputs that could not be published on Zenoh.
    pub publish_failed: u64,
    /// Frames skipped because the measured poses could not be read.
    pub unreadable_state: u64,
    /// Push and inference time per frame, over the newest frames.
    #[serde(flatten)]
    pub times: FrameTimes,
}

/// Starts the thread; it runs until `links.stop`.
pub fn spawn(
    r: LiveRecognizer,
    publisher: zenoh::pubsub::Publisher<'static>,
    clock: MonotonicClock,
    links: Links,
    recording: RecordSender,
) -> Result<std::thread::JoinHandle<RecognizerOutcome>> {
    let periodic = Periodic {
        name: "recognizer",
        period_ns: r.online.frame_period_ns(),
        clock,
        stop: links.stop.clone(),
        resets_honoured: links.resets_honoured.clone(),
    };
    let out = RecognizerOutcome { model: r.name.clone(), ..Default::default() };
    let state = (r, out, RateLimiter::new(1_000_000_000));
    model_thread::spawn(
        periodic,
        state,
        move |(r, out, warn), now, reset| {
            if reset {
                r.online.reset();
                if let Ok(mut m) = links.recognized.lock() {
                    *m = [None; ARM_COUNT];
                }
            }
            frame(r, now, &links, &publisher, &recording, out, warn);
        },
        |(r, mut out, _), times| {
            out.counters = r.online.counters;
            out.times = times;
            out
        },
    )
}

/// One frame: measured poses → task frame → window → (when full) the MP per arm, handed on.
fn frame(
    r: &mut LiveRecognizer,
    now: u64,
    links: &Links,
    publisher: &zenoh::pubsub::Publisher<'static>,
    recording: &RecordSender,
    out: &mut RecognizerOutcome,
    warn: &mut RateLimiter,
) {
    let Some(measured) = (links.measured)() else {
        out.unreadable_state += 1;
        return;
    };
    let recognized = match r.online.push(now, r.frame.to_task(&measured)) {
        Ok(Some(o)) => o,
        Ok(None) => return,
        Err(e) => {
            out.errors += 1;
            if let Some(suppressed) = warn.allow(now) {
                tracing::warn!(error = %e, suppressed, "the recognizer failed on a window");
            }
            return;
        }
    };
    let arms = recognized.arms.map(|a| ArmActivity { mp: a.mp, confidence: a.confidence });
    let ctx = MotionContext { time_ns: recognized.time_ns, arms };
    if let Ok(mut slot) = links.context_slot.lock() {
        *slot = Some(ctx);
    }
    if let Ok(mut m) = links.recognized.lock() {
        *m = arms.map(|a| Some(a.mp));
    }
    let record = teleop_record::records::RecognizedMpRecord::from(&ctx);
    let published = serde_json::to_vec(&record)
        .map_err(anyhow::Error::from)
        .and_then(|bytes| publisher.put(bytes).wait().map_err(|e| anyhow!("{e}")));
    if published.is_err() {
        out.publish_failed += 1;
    }
    recording.send(&records::RECOGNIZED_MP, now, record);
}
