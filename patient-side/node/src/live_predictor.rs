//! The live node's predictor thread: the learned short-term predictor
//! (`patient_learned::live::OnlinePredictor`) on the executed reference, off the 1 kHz thread,
//! for `[predictor] short_term = "transformer" | "transformer_no_mp"`.
//!
//! Each model frame (30 Hz) it reads the control loop's status: the newest command (real or
//! predicted) and both arms' reference after it, written together by the loop after each
//! tick. It maps the reference into the task frame (`[task_frame]`), pushes it with the
//! recognized MP of each arm (`Idle` until the recognizer trusts its window), and once the
//! window is full turns the forecast into a [`Horizon`] (`patient_core::horizon`). The horizon
//! goes into a slot (`Mutex<Option<_>>`) that the control loop takes with `try_lock` before its
//! next tick, so the loop never waits; a horizon not taken before the next one replaces it is
//! counted as superseded. The loop records every horizon it takes in that tick's record, so
//! resim offers the same horizons at the same ticks. This is what the harness's horizon feed
//! does in virtual time (`patient_eval::horizon_feed`), with the latency real instead of
//! modelled.
//!
//! The command period the horizon is cut into is the network monitor's median inter-arrival
//! time, which the loop publishes in its status; before the monitor has samples no horizon is
//! made (counted). The thread is a `model_thread` (`SCHED_IDLE`), as the recognizer's is. A
//! reset the controller honours empties the window.

use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64};
use std::sync::{Arc, Mutex};

use anyhow::{anyhow, Context, Result};
use patient_core::horizon::Horizon;
use patient_learned::live::{OnlinePredictor, OnlinePredictorCounters};
use patient_learned::predictor::Predictor;
use patient_stack::config::PatientConfig;
use serde::Serialize;
use teleop_node::clock::MonotonicClock;
use teleop_protocol::frame::TaskFrame;
use teleop_protocol::pose::ArmPose;
use teleop_protocol::task::MotionPrimitive;
use teleop_protocol::wire::ARM_COUNT;
use teleop_protocol::RateLimiter;

use crate::model_thread::{self, FrameTimes, Periodic};

/// A loaded predictor and the frame it reads poses in.
pub struct LivePredictor {
    online: OnlinePredictor,
    frame: TaskFrame,
    /// How the summary names the model.
    pub name: String,
}

/// The model `[predictor] horizon_model` names, loaded (a missing, corrupt or mismatched
/// file is an error now, at start); `None` when `short_term` is not horizon-driven.
pub fn load(cfg: &PatientConfig) -> Result<Option<LivePredictor>> {
    let kind = cfg.predictor.short_term;
    let Some(input) = kind.horizon else { return Ok(None) };
    let (model, name) = match cfg.predictor.horizon_model.as_str() {
        patient_stack::config::PredictorConfig::SHIPPED => {
            let (name, loaded) = patient_learned::shipped::live_predictor(input.model_prefix)
                .ok_or_else(|| anyhow!("no shipped live model for `{}`", kind.name))?;
            (loaded.with_context(|| format!("the shipped predictor {name}"))?.0, name.to_string())
        }
        path => {
            let (m, _) = Predictor::load(Path::new(path)).with_context(|| {
                format!("[predictor] horizon_model = \"{path}\": expected {path}.safetensors and {path}.json from `patient-side train predictor --fold all`, or \"shipped\"")
            })?;
            (m, path.to_string())
        }
    };
    if model.cfg.use_mp != input.use_mp {
        return Err(anyhow!(
            "[predictor] horizon_model {name}: trained with use_mp = {}, but short_term = \"{}\" needs {}",
            model.cfg.use_mp,
            kind.name,
            input.use_mp
        ));
    }
    let online = OnlinePredictor::new(Arc::new(model));
    Ok(Some(LivePredictor { online, frame: cfg.task_frame.task_frame(), name }))
}

/// What the control loop publishes for the predictor after each tick.
#[derive(Clone, Copy, Debug)]
pub struct LoopView {
    /// The newest command, real or predicted (0 before the first).
    pub head_seq: u64,
    /// Both arms' reference after it, base frames.
    pub reference: [ArmPose; ARM_COUNT],
    /// The network monitor's median inter-arrival time, if it has samples.
    pub command_period_ns: Option<u64>,
}

/// What the predictor thread shares with the others.
pub struct Links {
    pub stop: Arc<AtomicBool>,
    /// The loop's newest view, `None` if unreadable.
    pub view: Box<dyn Fn() -> Option<LoopView> + Send>,
    /// The recognizer's newest MP per arm.
    pub recognized: Arc<Mutex<[Option<MotionPrimitive>; ARM_COUNT]>>,
    pub horizon_slot: Arc<Mutex<Option<Horizon>>>,
    pub resets_honoured: Arc<AtomicU64>,
}

/// What the thread reports at the end (the exit summary's `horizon_predictor`).
#[derive(Debug, Default, Serialize)]
pub struct PredictorOutcome {
    pub model: String,
    pub counters: OnlinePredictorCounters,
    /// Inferences that failed (logged, at most once a second).
    pub errors: u64,
    /// Horizons replaced in the slot before the control loop took them.
    pub superseded: u64,
    /// Frames skipped: the loop's status could not be read, or the monitor had no
    /// inter-arrival samples yet.
    pub unreadable_state: u64,
    pub no_command_period: u64,
    /// Push and inference time per frame, over the newest frames.
    #[serde(flatten)]
    pub times: FrameTimes,
}

/// Starts the thread; it runs until `links.stop`.
pub fn spawn(
    p: LivePredictor,
    clock: MonotonicClock,
    links: Links,
) -> Result<std::thread::JoinHandle<PredictorOutcome>> {
    let periodic = Periodic {
        name: "predictor",
        period_ns: p.online.frame_period_ns(),
        clock,
        stop: links.stop.clone(),
        resets_honoured: links.resets_honoured.clone(),
    };
    let out = PredictorOutcome { model: p.name.clone(), ..Default::default() };
    let state = (p, out, RateLimiter::new(1_000_000_000));
    model_thread::spawn(
        periodic,
        state,
        move |(p, out, warn), now, reset| {
            if reset {
                p.online.reset();
            }
            frame(p, now, &links, out, warn);
        },
        |(p, mut out, _), times| {
            out.counters = p.online.counters;
            out.times = times;
            out
        },
    )
}

/// One frame: the loop's reference → task frame → window → (when full) a horizon in the slot.
fn frame(p: &mut LivePredictor, now: u64, links: &Links, out: &mut PredictorOutcome, warn: &mut RateLimiter) {
    let Some(view) = (links.view)() else {
        out.unreadable_state += 1;
        return;
    };
    let Some(command_period_ns) = view.command_period_ns.filter(|c| *c > 0) else {
        out.no_command_period += 1;
        return;
    };
    let mp = links.recognized.lock().map(|m| m.map(|a| a.unwrap_or(MotionPrimitive::Idle))).unwrap_or_else(|_| {
        out.unreadable_state += 1;
        [MotionPrimitive::Idle; ARM_COUNT]
    });
    let executed = p.frame.to_task(&view.reference);
    let future = match p.online.push(executed, mp) {
        Ok(Some(f)) => f,
        Ok(None) => return,
        Err(e) => {
            out.errors += 1;
            if let Some(suppressed) = warn.allow(now) {
                tracing::warn!(error = %e, suppressed, "the predictor failed on a window");
            }
            return;
        }
    };
    let h = Horizon::of_forecast(view.head_seq, executed, future, p.online.frame_period_ns(), command_period_ns);
    match links.horizon_slot.lock() {
        Ok(mut slot) => {
            if slot.replace(h).is_some() {
                out.superseded += 1;
            }
        }
        Err(_) => out.unreadable_state += 1,
    }
}
