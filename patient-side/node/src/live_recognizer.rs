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
//! The thread runs under `SCHED_IDLE` (`make_current_thread_background`): a waking control
//! loop always preempts it. It never runs on the network's commands. A reset the controller honours empties the
//! window, and the feedback's MP is cleared until the window is full again.

use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use anyhow::{anyhow, Context, Result};
use patient_core::context::{ArmActivity, MotionContext};
use patient_learned::live::{OnlineCounters, OnlineRecognizer};
use patient_learned::recognizer::Recognizer;
use patient_stack::config::RecognizerSettings;
use patient_stack::frames::motion_context_record;
use serde::Serialize;
use teleop_node::clock::{make_current_thread_background, sleep_until, Clock, MonotonicClock};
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

/// Inference times kept for the summary (the newest ones).
const LATENCY_SAMPLES: usize = 4096;

/// What the thread reports at the end (the exit summary's `recognizer`).
#[derive(Debug, Serialize)]
pub struct RecognizerOutcome {
    pub model: String,
    pub counters: OnlineCounters,
    /// Inferences that failed (logged, at most once a second).
    pub errors: u64,
    /// Outputs that could not be published on Zenoh.
    pub publish_failed: u64,
    /// Frames skipped because the measured poses could not be read.
    pub unreadable_state: u64,
    /// Push and inference time per frame, microseconds, over the newest frames.
    pub infer_p50_us: Option<f64>,
    pub infer_p99_us: Option<f64>,
    pub infer_max_us: Option<f64>,
}

/// Starts the thread; it runs until `links.stop`.
pub fn spawn(
    mut r: LiveRecognizer,
    publisher: zenoh::pubsub::Publisher<'static>,
    clock: MonotonicClock,
    links: Links,
    recording: RecordSender,
) -> Result<std::thread::JoinHandle<RecognizerOutcome>> {
    Ok(std::thread::Builder::new().name("recognizer".into()).spawn(move || {
        // Beside the 1 kHz loop on two cores: never delay it (BENCHMARKS.md, the recognizer).
        if let Err(e) = make_current_thread_background() {
            tracing::warn!(error = %e, "could not make the recognizer a background (SCHED_IDLE) thread");
        }
        let period_ns = r.online.frame_period_ns();
        let mut out = RecognizerOutcome {
            model: r.name.clone(),
            counters: OnlineCounters::default(),
            errors: 0,
            publish_failed: 0,
            unreadable_state: 0,
            infer_p50_us: None,
            infer_p99_us: None,
            infer_max_us: None,
        };
        let mut times_us = std::collections::VecDeque::with_capacity(LATENCY_SAMPLES);
        let (mut resets_seen, mut warn) = (0u64, RateLimiter::new(1_000_000_000));
        let mut next = clock.now_ns();
        while !links.stop.load(Ordering::Relaxed) {
            next += period_ns;
            let resets = links.resets_honoured.load(Ordering::Relaxed);
            if resets != resets_seen {
                resets_seen = resets;
                r.online.reset();
                if let Ok(mut m) = links.recognized.lock() {
                    *m = [None; ARM_COUNT];
                }
            }
            let t0 = clock.now_ns();
            frame(&mut r, t0, &links, &publisher, &recording, &mut out, &mut warn);
            if times_us.len() == LATENCY_SAMPLES {
                times_us.pop_front();
            }
            times_us.push_back(clock.now_ns().saturating_sub(t0) as f64 / 1e3);
            if next < clock.now_ns() {
                next = clock.now_ns();
            }
            sleep_until(clock.instant_at(next), 0);
        }
        out.counters = r.online.counters;
        let mut sorted: Vec<f64> = times_us.into_iter().collect();
        sorted.sort_by(f64::total_cmp);
        let pick = |q: f64| sorted.get(((sorted.len() as f64 - 1.0) * q).round() as usize).copied();
        (out.infer_p50_us, out.infer_p99_us, out.infer_max_us) = (pick(0.5), pick(0.99), sorted.last().copied());
        out
    })?)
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
    let record = motion_context_record(&ctx);
    let published = serde_json::to_vec(&record)
        .map_err(anyhow::Error::from)
        .and_then(|bytes| publisher.put(bytes).wait().map_err(|e| anyhow!("{e}")));
    if published.is_err() {
        out.publish_failed += 1;
    }
    recording.send(&records::RECOGNIZED_MP, now, record);
}
