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
//! MP labels ([`MpFeed`]) come from one of two places:
//! - **the fold's recognizer**, as live (`patient-side/node/src/live_recognizer.rs`): at every
//!   frame period of the recognizer it reads both arms' measured tool poses (mapped into the
//!   data set's frame), and once its window is full the MP it recognizes reaches the predictor
//!   `latency_ns` later; until then, and after a reset the controller honours (which empties
//!   the window, as live), each arm's MP is Idle. In a gap the measured poses are the
//!   predictor's own execution, so the recognizer reads what the robot does, as live;
//! - **the data set's own labels** (the `…_oracle_mp` ablation), up to the newest real packet;
//!   after it (in a gap) the last one known is held, as the surgeon's MP cannot be read from
//!   packets that did not come.
//!
//! Either way the feed counts, per arm and predictor frame, how often the MP it gave differs
//! from the data set's label at that time, overall and in Short-Term Recovery
//! ([`MpFeedCounters`]).

use std::collections::VecDeque;
use std::sync::Arc;

use patient_core::horizon::Horizon;
use patient_core::tick_inputs::{PlanRequest, TickInputs};
use patient_learned::live::{OnlinePredictor, OnlineRecognizer};
use patient_learned::predictor::Predictor;
use patient_learned::recognizer::Recognizer;
use serde::Serialize;
use teleop_protocol::pose::ArmPose;
use teleop_protocol::task::MotionPrimitive;
use teleop_protocol::wire::{Mode, ARM_COUNT};

use patient_stack::runtime::VirtualPlanner;

use crate::stream::TrialStream;

/// A trained predictor and the latency the harness gives it.
#[derive(Clone)]
pub struct HorizonSource {
    pub model: Arc<Predictor>,
    /// From the end of a window to its horizon reaching the controller, nanoseconds.
    pub latency_ns: u64,
    /// Where the MP labels come from: the fold's recognizer, as live, or (`None`) the data
    /// set's labels, the `…_oracle_mp` ablation (module docs).
    pub recognizer: Option<RecognizerSource>,
}

impl std::fmt::Debug for HorizonSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("HorizonSource")
            .field("config", &self.model.cfg)
            .field("latency_ns", &self.latency_ns)
            .field("recognizer", &self.recognizer)
            .finish()
    }
}

/// A trained recognizer, ready to run online, and the latency the harness gives it.
#[derive(Clone)]
pub struct RecognizerSource {
    online: OnlineRecognizer,
    /// From the end of a window to its MP reaching the predictor, nanoseconds.
    pub latency_ns: u64,
    /// How results name the model.
    pub name: String,
}

impl RecognizerSource {
    /// `model` online; its header must say its frame rate.
    pub fn new(model: Recognizer, latency_ns: u64, name: String) -> patient_learned::Result<Self> {
        Ok(Self { online: OnlineRecognizer::new(model)?, latency_ns, name })
    }

    /// A fresh online recognizer (empty window, zero counters) on the shared model.
    pub fn online(&self) -> OnlineRecognizer {
        self.online.clone()
    }
}

impl std::fmt::Debug for RecognizerSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RecognizerSource").field("name", &self.name).field("latency_ns", &self.latency_ns).finish()
    }
}

/// How often the MP the predictor was given differed from the data set's label, per arm and
/// predictor frame (frames without a label are not counted).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct MpFeedCounters {
    pub arm_frames: u64,
    pub wrong: u64,
    /// Of those, the frames in Short-Term Recovery: the outages the predictor fills.
    pub arm_frames_in_recovery: u64,
    pub wrong_in_recovery: u64,
    /// Recognitions that failed (their frames keep the MP known before).
    pub errors: u64,
}

impl MpFeedCounters {
    pub fn merge(&mut self, o: &Self) {
        self.arm_frames += o.arm_frames;
        self.wrong += o.wrong;
        self.arm_frames_in_recovery += o.arm_frames_in_recovery;
        self.wrong_in_recovery += o.wrong_in_recovery;
        self.errors += o.errors;
    }

    /// Fraction of the labelled arm-frames given a wrong MP (NaN with none).
    pub fn wrong_fraction(&self) -> f64 {
        self.wrong as f64 / self.arm_frames as f64
    }

    /// [`MpFeedCounters::wrong_fraction`] inside Short-Term Recovery.
    pub fn wrong_in_recovery_fraction(&self) -> f64 {
        self.wrong_in_recovery as f64 / self.arm_frames_in_recovery as f64
    }

    fn count(&mut self, given: [MotionPrimitive; ARM_COUNT], truth: [Option<MotionPrimitive>; ARM_COUNT], mode: Mode) {
        for (g, t) in given.iter().zip(truth) {
            let Some(t) = t else { continue };
            let wrong = *g != t;
            self.arm_frames += 1;
            self.wrong += wrong as u64;
            if mode == Mode::ShortTermRecovery {
                self.arm_frames_in_recovery += 1;
                self.wrong_in_recovery += wrong as u64;
            }
        }
    }
}

/// Where the predictor's MP labels come from (module docs).
enum MpFeed {
    /// The data set's labels up to the newest real packet, held through a gap.
    Labels,
    /// The fold's recognizer on the measured poses, as live.
    Recognized(Box<VirtualRecognizer>),
}

/// The live node's recognizer thread in virtual time (module docs).
struct VirtualRecognizer {
    online: OnlineRecognizer,
    latency_ns: u64,
    frame_period_ns: u64,
    next_frame_ns: u64,
    /// Recognitions not yet delivered: (ready at, MP per arm).
    pending: VecDeque<(u64, [MotionPrimitive; ARM_COUNT])>,
    /// What the predictor is given now.
    current: [MotionPrimitive; ARM_COUNT],
    resets_honoured: u64,
}

impl VirtualRecognizer {
    fn new(src: &RecognizerSource) -> Self {
        Self {
            frame_period_ns: src.online.frame_period_ns(),
            online: src.online.clone(),
            latency_ns: src.latency_ns,
            next_frame_ns: 0,
            pending: VecDeque::new(),
            current: [MotionPrimitive::Idle; ARM_COUNT],
            resets_honoured: 0,
        }
    }

    /// After the tick at `now_ns`: a reset honoured since the last call empties the window;
    /// at a frame boundary the window takes `measured`, and what it recognizes is ready a
    /// latency later. Returns the MP per arm delivered by `now_ns`.
    fn after_tick(
        &mut self,
        now_ns: u64,
        resets_honoured: u64,
        measured: impl FnOnce() -> [ArmPose; ARM_COUNT],
        errors: &mut u64,
    ) -> [MotionPrimitive; ARM_COUNT] {
        if resets_honoured != self.resets_honoured {
            self.resets_honoured = resets_honoured;
            self.online.reset();
            self.pending.clear();
            self.current = [MotionPrimitive::Idle; ARM_COUNT];
        }
        if now_ns >= self.next_frame_ns {
            // Frames on a fixed schedule (k · period), as the live thread keeps its period.
            let period_ns = self.frame_period_ns.max(1);
            self.next_frame_ns = (now_ns / period_ns + 1) * period_ns;
            match self.online.push(now_ns, measured()) {
                Ok(Some(out)) => self.pending.push_back((now_ns + self.latency_ns, out.arms.map(|r| r.mp))),
                Ok(None) => {}
                Err(e) => {
                    *errors += 1;
                    tracing::warn!(error = %e, "the recognizer failed on a window");
                }
            }
        }
        while let Some(&(ready_ns, mp)) = self.pending.front() {
            if ready_ns > now_ns {
                break;
            }
            self.current = mp;
            self.pending.pop_front();
        }
        self.current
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
    /// horizon, ready at `now_ns + latency`. Whether it sampled a frame.
    pub fn after_tick(
        &mut self,
        now_ns: u64,
        head_seq: u64,
        executed: [ArmPose; ARM_COUNT],
        mp: [MotionPrimitive; ARM_COUNT],
    ) -> bool {
        if now_ns < self.next_frame_ns {
            return false;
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
        true
    }
}
/// The loop's state after a tick, as the workers read it.
#[derive(Clone, Copy)]
pub struct AfterTick<'a> {
    pub now_ns: u64,
    /// The newest command executed (real or predicted).
    pub head_seq: u64,
    /// The newest real packet's sequence number.
    pub s_last: Option<u64>,
    pub mode: Mode,
    /// Resets the controller has honoured so far.
    pub resets_honoured: u64,
    pub stream: &'a TrialStream,
}

/// The virtual-time stand-ins of the live node's worker threads, shared by the harness
/// session and `eval interruptions`: the predictor thread (a [`HorizonFeed`], when the
/// short-term predictor is horizon-driven) with its MP labels ([`MpFeed`]: the recognizer
/// thread, or the data set's labels), and the planner thread ([`VirtualPlanner`]).
pub struct VirtualWorkers {
    feed: Option<HorizonFeed>,
    mp: MpFeed,
    mp_counters: MpFeedCounters,
    planner: VirtualPlanner,
}

impl VirtualWorkers {
    /// The workers: a feed if `horizon` names a learned predictor (its horizons cut into
    /// commands of `command_period_ns`), plans delivered `plan_latency_ns` late.
    pub fn new(horizon: Option<&HorizonSource>, command_period_ns: u64, plan_latency_ns: u64) -> Self {
        let mp = match horizon.and_then(|h| h.recognizer.as_ref()) {
            Some(r) => MpFeed::Recognized(Box::new(VirtualRecognizer::new(r))),
            None => MpFeed::Labels,
        };
        Self {
            feed: horizon.map(|src| HorizonFeed::new(src.clone(), command_period_ns)),
            mp,
            mp_counters: MpFeedCounters::default(),
            planner: VirtualPlanner::new(plan_latency_ns),
        }
    }

    /// What the MP labels fed to the predictor counted (`None` without a predictor fed, or
    /// for one that takes no labels).
    pub fn mp_counters(&self) -> Option<MpFeedCounters> {
        self.feed.as_ref().filter(|f| f.online.model().cfg.use_mp).map(|_| self.mp_counters)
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

    /// After the tick `at`: the predictor's window samples the executed poses (made by
    /// `executed` only when a predictor is fed) with the MP of each arm: the recognizer's on
    /// the `measured` poses (both in the data set's frame), or the stream's labels up to the
    /// newest real packet (held through a gap).
    pub fn after_tick(
        &mut self,
        at: &AfterTick,
        executed: impl FnOnce() -> [ArmPose; ARM_COUNT],
        measured: impl FnOnce() -> [ArmPose; ARM_COUNT],
    ) {
        let Some(f) = self.feed.as_mut() else { return };
        let mp = match &mut self.mp {
            MpFeed::Labels => {
                let known = at.stream.mp.get(at.s_last.unwrap_or(0) as usize);
                known.map_or([MotionPrimitive::Idle; ARM_COUNT], |m| m.map(|x| x.unwrap_or(MotionPrimitive::Idle)))
            }
            MpFeed::Recognized(r) => {
                r.after_tick(at.now_ns, at.resets_honoured, measured, &mut self.mp_counters.errors)
            }
        };
        if f.after_tick(at.now_ns, at.head_seq, executed(), mp) {
            let truth = at.stream.mp.get(at.stream.seq_sent_by(at.now_ns)).copied().unwrap_or([None; ARM_COUNT]);
            self.mp_counters.count(mp, truth, at.mode);
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use patient_learned::recognizer::RecognizerConfig;
    use patient_learned::windows::{Normalizer, FEATURES};

    /// An untrained recognizer of a 4-frame window at 30 Hz (its MPs are arbitrary, but fixed).
    pub(crate) fn tiny_recognizer() -> Recognizer {
        let cfg = RecognizerConfig { window: 4, d_model: 8, heads: 2, layers: 1, ffn: 8, dropout: 0.0 };
        let norm = Normalizer { mean: [0.0; FEATURES], std: [1.0; FEATURES] };
        let mut r = Recognizer::new(cfg, norm, 7).unwrap();
        r.frame_rate_hz = Some(30.0);
        r
    }

    pub(crate) fn pose(k: u64) -> [ArmPose; ARM_COUNT] {
        let mut p = ArmPose::identity();
        p.position_m.x = k as f64 * 1e-3;
        p.position_m.y = (k as f64 * 0.3).sin() * 1e-2;
        [p; ARM_COUNT]
    }

    /// The virtual recognizer gives Idle until its window is full and the latency has passed,
    /// then what the online recognizer gives on the same frames; a reset the controller
    /// honours empties the window again.
    #[test]
    fn the_recognized_mp_arrives_a_latency_after_a_full_window_and_a_reset_empties_it() {
        let period_ns = 33_333_333;
        let src = RecognizerSource::new(tiny_recognizer(), 5_000_000, "tiny".into()).unwrap();
        let mut reference = OnlineRecognizer::new(tiny_recognizer()).unwrap();
        let mut v = VirtualRecognizer::new(&src);
        let mut errors = 0;
        let idle = [MotionPrimitive::Idle; ARM_COUNT];
        let mut expected = Vec::new();
        // Ticks every millisecond for 10 frames; frame k is pushed at the first tick ≥ k·period.
        let mut frames_pushed = 0u64;
        for now_ns in (0..10 * period_ns).step_by(1_000_000) {
            let pushed_before = frames_pushed;
            let given = v.after_tick(now_ns, 0, || pose(pushed_before), &mut errors);
            if now_ns >= frames_pushed * period_ns {
                if let Some(out) = reference.push(now_ns, pose(frames_pushed)).unwrap() {
                    expected.push((now_ns + 5_000_000, out.arms.map(|r| r.mp)));
                }
                frames_pushed += 1;
            }
            let due = expected.iter().rev().find(|(t, _)| *t <= now_ns).map_or(idle, |(_, mp)| *mp);
            assert_eq!(given, due, "at {now_ns} ns");
        }
        assert!(expected.len() >= 6, "{} recognitions", expected.len());
        assert_eq!(errors, 0);
        // A reset: Idle again until the window refills (4 frames) and the latency passes.
        let t0 = 10 * period_ns;
        assert_eq!(v.after_tick(t0, 1, || pose(10), &mut errors), idle);
        assert_eq!(v.after_tick(t0 + 3 * period_ns + 6_000_000, 1, || pose(11), &mut errors), idle);
        assert_eq!(v.online.counters.resets, 1);
    }

    #[test]
    fn the_counters_score_only_labelled_arm_frames_and_recovery_apart() {
        let mut c = MpFeedCounters::default();
        let grasp = MotionPrimitive::from_label("Grasp(Grasper, Peg)").unwrap();
        let idle = MotionPrimitive::Idle;
        c.count([grasp, idle], [Some(grasp), Some(grasp)], Mode::Teleoperation);
        c.count([idle, idle], [Some(grasp), None], Mode::ShortTermRecovery);
        assert_eq!((c.arm_frames, c.wrong, c.arm_frames_in_recovery, c.wrong_in_recovery), (3, 2, 1, 1));
        assert!((c.wrong_fraction() - 2.0 / 3.0).abs() < 1e-12);
        assert!(MpFeedCounters::default().wrong_fraction().is_nan());
    }
}
