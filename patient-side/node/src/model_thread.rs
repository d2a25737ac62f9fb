//! The periodic background thread the learned models run on (`live_recognizer`,
//! `live_predictor`): one frame every model frame period, under `SCHED_IDLE` so that a waking
//! control loop always preempts it, a window reset whenever the controller has honoured a new
//! surgeon reset, and the time each frame took, kept for the exit summary.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;

use anyhow::Result;
use serde::Serialize;
use teleop_node::clock::{make_current_thread_background, sleep_until, Clock, MonotonicClock};

/// Frame times kept for the summary (the newest ones).
const FRAME_TIME_SAMPLES: usize = 4096;

/// How a model thread runs.
pub struct Periodic {
    /// The thread's name (and how its warnings name it).
    pub name: &'static str,
    pub period_ns: u64,
    pub clock: MonotonicClock,
    pub stop: Arc<AtomicBool>,
    /// Resets the controller honoured so far.
    pub resets_honoured: Arc<AtomicU64>,
}

/// Time per frame, microseconds, over the newest frames (the exit summary's names).
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct FrameTimes {
    pub infer_p50_us: Option<f64>,
    pub infer_p99_us: Option<f64>,
    pub infer_max_us: Option<f64>,
}

impl FrameTimes {
    fn of(times_us: VecDeque<f64>) -> Self {
        let s = teleop_stats::quantile::Summary::of(times_us.into_iter().collect());
        Self { infer_p50_us: s.p50, infer_p99_us: s.p99, infer_max_us: s.max }
    }
}

/// Starts the thread: `frame(state, now_ns, reset)` once per period until `stop` (`reset`:
/// a new surgeon reset was honoured since the last frame), then `finish(state, times)`.
pub fn spawn<S, R>(
    p: Periodic,
    mut state: S,
    mut frame: impl FnMut(&mut S, u64, bool) + Send + 'static,
    finish: impl FnOnce(S, FrameTimes) -> R + Send + 'static,
) -> Result<std::thread::JoinHandle<R>>
where
    S: Send + 'static,
    R: Send + 'static,
{
    Ok(std::thread::Builder::new().name(p.name.into()).spawn(move || {
        if let Err(e) = make_current_thread_background() {
            tracing::warn!(error = %e, thread = p.name, "could not make a model thread a background (SCHED_IDLE) thread");
        }
        let mut times_us = VecDeque::with_capacity(FRAME_TIME_SAMPLES);
        let mut resets_seen = 0u64;
        let mut next = p.clock.now_ns();
        while !p.stop.load(Ordering::Relaxed) {
            next += p.period_ns;
            let resets = p.resets_honoured.load(Ordering::Relaxed);
            let reset = resets != resets_seen;
            resets_seen = resets;
            let t0 = p.clock.now_ns();
            frame(&mut state, t0, reset);
            if times_us.len() == FRAME_TIME_SAMPLES {
                times_us.pop_front();
            }
            times_us.push_back(p.clock.now_ns().saturating_sub(t0) as f64 / 1e3);
            if next < p.clock.now_ns() {
                next = p.clock.now_ns();
            }
            sleep_until(p.clock.instant_at(next), 0);
        }
        finish(state, FrameTimes::of(times_us))
    })?)
}
