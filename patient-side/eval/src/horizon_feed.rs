//! The learned predictor in virtual time: what the live node's background thread does, with
//! its latency modelled so that virtual time does not flatter it.
//!
//! At every frame period of the model (30 Hz) the feed samples the executed reference of both
//! arms (real and predicted commands alike, mapped back into the data set's frame) and the MP
//! labels, and once it holds a full window it computes the horizon of that window. The
//! horizon is offered to the controller `latency_ns` later (the bench's measured inference
//! time), before that tick's step. During a gap the window fills with the predictor's own
//! executed predictions, so past its first second the horizon rolls out on them.
//!
//! MP labels: the data set's own labels, up to the newest real packet; after it (in a gap)
//! the last one known is held, as the surgeon's MP cannot be read from packets that did not
//! come. (Live, the recognizer gives them from the measured state.)

use std::collections::VecDeque;
use std::sync::Arc;

use patient_core::horizon::Horizon;
use patient_core::tick_inputs::{PlanRequest, TickInputs};
use patient_learned::live::OnlinePredictor;
use patient_learned::predictor::Predictor;
use teleop_protocol::pose::ArmPose;
use teleop_protocol::task::MotionPrimitive;
use teleop_protocol::wire::ARM_COUNT;

use patient_stack::runtime::VirtualPlanner;

use crate::stream::TrialStream;

/// A trained predictor and the latency the harness gives it.
#[derive(Clone)]
pub struct HorizonSource {
    pub model: Arc<Predictor>,
    /// From the end of a window to its horizon reaching the controller, nanoseconds.
    pub latency_ns: u64,
}

impl std::fmt::Debug for HorizonSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("HorizonSource").field("config", &self.model.cfg).field("latency_ns", &self.latency_ns).finish()
    }
}

/// One session's feed (module docs).
pub struct HorizonFeed {
    online: OnlinePredictor,
    latency_ns: u64,
    frame_period_ns: u64,
    command_period_ns: u64,
    next_frame_ns: u64,
    pending: VecDeque<(u64, Horizon)>,
    /// Horizons computed, and those whose inference failed.
    pub inferences: u64,
    pub errors: u64,
}

impl HorizonFeed {
    pub fn new(src: HorizonSource, command_period_ns: u64) -> Self {
        let online = OnlinePredictor::new(src.model);
        Self {
            frame_period_ns: online.frame_period_ns(),
            online,
            latency_ns: src.latency_ns,
            command_period_ns,
            next_frame_ns: 0,
            pending: VecDeque::new(),
            inferences: 0,
            errors: 0,
        }
    }

    /// The horizons whose latency has passed at `now_ns`, oldest first.
    pub fn ready(&mut self, now_ns: u64) -> Vec<Horizon> {
        let mut out = Vec::new();
        while self.pending.front().is_some_and(|(t, _)| *t <= now_ns) {
            if let Some((_, h)) = self.pending.pop_front() {
                out.push(h);
            }
        }
        out
    }

    /// After the tick at `now_ns`: at a frame boundary, samples `executed` (both arms in the
    /// data set's frame, after command `head_seq`) with the MP `mp`, and computes the window's
    /// horizon, ready at `now_ns + latency`.
    pub fn after_tick(
        &mut self,
        now_ns: u64,
        head_seq: u64,
        executed: [ArmPose; ARM_COUNT],
        mp: [MotionPrimitive; ARM_COUNT],
    ) {
        if now_ns < self.next_frame_ns {
            return;
        }
        self.next_frame_ns = now_ns + self.frame_period_ns;
        match self.online.push(executed, mp) {
            Ok(Some(future)) => {
                self.inferences += 1;
                let h = Horizon::of_forecast(head_seq, executed, future, self.frame_period_ns, self.command_period_ns);
                self.pending.push_back((now_ns + self.latency_ns, h));
            }
            Ok(None) => {}
            Err(e) => {
                self.errors += 1;
                tracing::warn!(error = %e, "the predictor failed on a window");
            }
        }
    }
}
/// The virtual-time stand-ins of the live node's two worker threads, shared by the harness
/// session and `eval interruptions`: the predictor thread (a [`HorizonFeed`], when the
/// short-term predictor is horizon-driven) and the planner thread ([`VirtualPlanner`]).
pub struct VirtualWorkers {
    feed: Option<HorizonFeed>,
    planner: VirtualPlanner,
}

impl VirtualWorkers {
    /// The workers: `feed` if a predictor is learned, plans delivered `plan_latency_ns` late.
    pub fn new(feed: Option<HorizonFeed>, plan_latency_ns: u64) -> Self {
        Self { feed, planner: VirtualPlanner::new(plan_latency_ns) }
    }

    /// Hands the tick at `inputs.now_ns` what is ready for it: the horizons, the plan.
    pub fn gather(&mut self, inputs: &mut TickInputs) {
        if let Some(f) = self.feed.as_mut() {
            inputs.horizons.extend(f.ready(inputs.now_ns));
        }
        inputs.plan = self.planner.take_ready(inputs.now_ns);
    }

    /// The plan the tick asked for, made now and delivered after the latency.
    pub fn submit_plan(&mut self, request: PlanRequest) {
        self.planner.submit(request);
    }

    /// After the tick at `now_ns`: the predictor's window samples the executed poses (made by
    /// `executed` only when a predictor is fed) after command `head_seq`, with the stream's
    /// MP labels up to the newest real packet `s_last` (held through a gap).
    pub fn after_tick(
        &mut self,
        (now_ns, head_seq): (u64, u64),
        executed: impl FnOnce() -> [ArmPose; ARM_COUNT],
        stream: &TrialStream,
        s_last: Option<u64>,
    ) {
        let Some(f) = self.feed.as_mut() else { return };
        let known = stream.mp.get(s_last.unwrap_or(0) as usize);
        let mp = known.map_or([MotionPrimitive::Idle; ARM_COUNT], |m| m.map(|x| x.unwrap_or(MotionPrimitive::Idle)));
        f.after_tick(now_ns, head_seq, executed(), mp);
    }
}
