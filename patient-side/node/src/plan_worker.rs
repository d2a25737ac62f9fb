//! The planner thread: makes the long-term plans the control loop asks for at `T_max`
//! (`patient_core::tick_inputs::PlanRequest`), so that the 1 kHz thread never runs a plan
//! (tens of milliseconds with the chosen models, BENCHMARKS.md). The loop hands a request
//! over a channel and keeps driving the arms (the planner decelerates them meanwhile); the
//! finished plan waits in a slot that the loop takes, without waiting, before a later tick,
//! and the tick record says which tick took it, so resim makes the same plan and hands it
//! over at the same tick.
//!
//! The thread runs at normal priority, not `SCHED_IDLE` as the model threads do: while it
//! plans, the robot is on its decelerating bridge, and the plan should come soon.

use std::sync::mpsc::{self, Sender};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use anyhow::{anyhow, Result};
use patient_core::tick_inputs::{PlanDelivery, PlanRequest};
use serde::Serialize;

/// What the planner thread did, for the exit summary.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct PlanWorkerOutcome {
    /// Plans made.
    pub plans: u64,
    /// The longest and the last time to make one, milliseconds.
    pub make_max_ms: Option<f64>,
    pub make_last_ms: Option<f64>,
    /// Plans finished after a newer one was asked for (the older was dropped: never taken).
    pub superseded: u64,
}

/// The planner thread and its two ends.
pub struct PlanWorker {
    tx: Option<Sender<PlanRequest>>,
    ready: Arc<Mutex<Option<PlanDelivery>>>,
    handle: Option<std::thread::JoinHandle<PlanWorkerOutcome>>,
    /// Requests the thread could not take (it had ended), counted.
    pub undelivered: u64,
}

impl PlanWorker {
    pub fn spawn() -> Result<Self> {
        let (tx, rx) = mpsc::channel::<PlanRequest>();
        let ready: Arc<Mutex<Option<PlanDelivery>>> = Arc::new(Mutex::new(None));
        let slot = Arc::clone(&ready);
        let handle = std::thread::Builder::new().name("planner".into()).spawn(move || {
            let mut outcome = PlanWorkerOutcome::default();
            for request in rx {
                let (job_id, t0) = (request.job_id, Instant::now());
                let delivery = request.make();
                let ms = t0.elapsed().as_secs_f64() * 1e3;
                outcome.plans += 1;
                outcome.make_last_ms = Some(ms);
                outcome.make_max_ms = Some(outcome.make_max_ms.map_or(ms, |m| m.max(ms)));
                tracing::info!(job_id, make_ms = ms, "long-term recovery: plan made off the control thread");
                match slot.lock() {
                    Ok(mut s) => {
                        if s.replace(delivery).is_some() {
                            outcome.superseded += 1;
                        }
                    }
                    Err(_) => tracing::error!(job_id, "the plan slot is poisoned: the plan is lost"),
                }
            }
            outcome
        })?;
        Ok(Self { tx: Some(tx), ready, handle: Some(handle), undelivered: 0 })
    }

    /// A worker without a thread (it could not be started): every request is counted as
    /// undelivered, and Long-Term Recovery gives its plan up after `plan_timeout_ms`.
    pub fn unstarted() -> Self {
        Self { tx: None, ready: Arc::new(Mutex::new(None)), handle: None, undelivered: 0 }
    }

    /// Hands a request to the thread (counted when the thread has gone).
    pub fn submit(&mut self, request: PlanRequest) {
        let sent = self.tx.as_ref().is_some_and(|tx| tx.send(request).is_ok());
        if !sent {
            self.undelivered += 1;
            tracing::error!("the planner thread has ended: Long-Term Recovery will give up its plan and stop");
        }
    }

    /// The finished plan, if one is waiting and the slot is free now (never waits).
    pub fn take_ready(&self) -> Option<PlanDelivery> {
        self.ready.try_lock().ok().and_then(|mut s| s.take())
    }

    /// Ends the thread after the plan it is making, if any.
    pub fn finish(mut self) -> Result<PlanWorkerOutcome> {
        drop(self.tx.take());
        match self.handle.take() {
            Some(h) => h.join().map_err(|_| anyhow!("the planner thread panicked")),
            None => Ok(PlanWorkerOutcome::default()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use patient_core::predictor::{PlanJob, PlanOutcome};

    struct Slow(u64);
    impl PlanJob for Slow {
        fn run(self: Box<Self>) -> PlanOutcome {
            std::thread::sleep(std::time::Duration::from_millis(20));
            Box::new(self.0)
        }
    }

    #[test]
    fn a_plan_is_made_on_the_thread_and_waits_in_the_slot() {
        let mut w = PlanWorker::spawn().unwrap();
        let t0 = Instant::now();
        w.submit(PlanRequest { job_id: 4, requested_ns: 0, job: Box::new(Slow(99)) });
        assert!(t0.elapsed().as_millis() < 15, "submit does not wait for the plan");
        let mut got = None;
        while got.is_none() && t0.elapsed().as_secs() < 5 {
            got = w.take_ready();
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
        let mut d = got.expect("the plan came");
        assert_eq!(d.job_id, 4);
        assert_eq!(d.take_outcome().and_then(|o| o.downcast::<u64>().ok()).map(|b| *b), Some(99));
        let outcome = w.finish().unwrap();
        assert_eq!(outcome.plans, 1);
        assert!(outcome.make_max_ms.is_some_and(|m| m >= 20.0));
    }
}
