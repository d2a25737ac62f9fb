//! Every real command reaches a recursive predictor in sequence order, late ones included.
//!
//! A filter such as [`crate::predictor::KalmanPredictor`] is a recursion over the command
//! stream: one process step per sequence number, a measurement where the real command is
//! known. On a reordering network the real command of a slot often arrives after the slot was
//! predicted and after newer commands were executed. The controller reconciles the arm with it
//! (the handover correction); [`InSequence`] makes the predictor see it too, as if it had
//! arrived in order: it rewinds to a checkpoint taken before the oldest unresolved
//! prediction and replays the steps since, with the late command in its slot.
//!
//! ## Cost and bounds
//!
//! - An in-order stream with no outstanding prediction costs nothing extra: no log is kept.
//! - While predictions are outstanding, each step is logged (`seq`, the real command or
//!   "predicted"). A late command marks the log dirty; the replay runs once, lazily, before the
//!   next step, so a control iteration that takes many late packets replays once.
//! - The log spans at most `window_packets` sequence numbers. Older steps are folded into the
//!   checkpoint and final: a command later than that is not fed back
//!   ([`Observation::OutsideWindow`], which the controller counts). The replay therefore costs
//!   at most `window_packets` filter steps.
//! - A replayed prediction is recomputed from the corrected state; it changes the filter's
//!   state only. What the arm executed was already corrected by the controller.

use std::collections::VecDeque;

use teleop_protocol::pose::BimanualDelta;

use crate::predictor::{Observation, PredictorError, SequentialPredictor, ShortTermPredictor};

/// Default `[predictor] late_window_packets`: 128 ms at 500 Hz, about 2.5 mean delays of the
/// paper's 50 ms exponential delay.
pub const DEFAULT_LATE_WINDOW_PACKETS: u64 = 64;

/// One logged step: its sequence number and the real command, or `None` while it is known
/// only by its prediction.
type Step = (u64, Option<BimanualDelta>);

/// A [`SequentialPredictor`] fed in sequence order by rewind and replay (module docs).
pub struct InSequence<P: SequentialPredictor> {
    /// The state after every step so far (valid unless `dirty`).
    current: P,
    /// The state before `log`'s first step.
    checkpoint: P,
    log: VecDeque<Step>,
    /// Steps in `log` still known only by their prediction.
    unresolved: usize,
    /// A late command was placed in `log`; `current` must be replayed.
    dirty: bool,
    /// The newest step's sequence number.
    newest_seq: Option<u64>,
    window_packets: u64,
    /// Predictions that failed during a replay (the original run's succeeded).
    replay_faults: u64,
}

impl<P: SequentialPredictor> InSequence<P> {
    /// `window_packets` ≥ 1: how far back in sequence numbers a late command is still placed.
    pub fn new(predictor: P, window_packets: u64) -> Self {
        let window_packets = window_packets.max(1);
        Self {
            checkpoint: predictor.clone(),
            current: predictor,
            log: VecDeque::with_capacity(window_packets.min(4096) as usize),
            unresolved: 0,
            dirty: false,
            newest_seq: None,
            window_packets,
            replay_faults: 0,
        }
    }

    /// The wrapped predictor's state after every step (replayed first if needed).
    pub fn inner(&mut self) -> &P {
        self.replay_if_dirty();
        &self.current
    }

    /// Predictions that failed when replayed.
    pub fn replay_faults(&self) -> u64 {
        self.replay_faults
    }

    /// Re-runs the log from the checkpoint after a late command was placed.
    fn replay_if_dirty(&mut self) {
        if !self.dirty {
            return;
        }
        self.dirty = false;
        // Leading real steps are final: fold them into the checkpoint.
        while let Some((_, Some(_))) = self.log.front() {
            if let Some((_, Some(cmd))) = self.log.pop_front() {
                self.checkpoint.observe(&cmd);
            }
        }
        self.current.clone_from(&self.checkpoint);
        for (_, step) in &self.log {
            match step {
                Some(cmd) => self.current.observe(cmd),
                None => {
                    if self.current.predict_next().is_err() {
                        self.replay_faults += 1;
                    }
                }
            }
        }
        if self.unresolved == 0 {
            self.log.clear();
        }
    }

    /// Folds steps older than the window (from `newest`) into the checkpoint; drops the log
    /// once nothing in it is outstanding.
    fn evict(&mut self, newest: u64) {
        while self.log.front().is_some_and(|&(s, _)| newest - s >= self.window_packets) {
            match self.log.pop_front() {
                Some((_, Some(cmd))) => self.checkpoint.observe(&cmd),
                Some((_, None)) => {
                    self.unresolved -= 1;
                    if self.checkpoint.predict_next().is_err() {
                        self.replay_faults += 1;
                    }
                }
                None => {}
            }
        }
        if self.unresolved == 0 && !self.dirty {
            self.log.clear();
        }
    }

    fn is_new(&self, seq: u64) -> bool {
        self.newest_seq.is_none_or(|n| seq > n)
    }
}

impl<P: SequentialPredictor> ShortTermPredictor for InSequence<P> {
    fn name(&self) -> &'static str {
        self.current.name()
    }

    fn observe(&mut self, seq: u64, command: &BimanualDelta) -> Observation {
        if self.is_new(seq) {
            self.replay_if_dirty();
            self.current.observe(command);
            self.newest_seq = Some(seq);
            if !self.log.is_empty() {
                self.log.push_back((seq, Some(*command)));
                self.evict(seq);
            }
            return Observation::Placed;
        }
        match self.log.binary_search_by_key(&seq, |s| s.0) {
            Ok(i) if self.log[i].1.is_none() => {
                self.log[i].1 = Some(*command);
                self.unresolved -= 1;
                self.dirty = true;
                Observation::Placed
            }
            _ => Observation::OutsideWindow,
        }
    }

    fn predict(&mut self, seq: u64) -> Result<BimanualDelta, PredictorError> {
        self.replay_if_dirty();
        let seq = if self.is_new(seq) { seq } else { self.newest_seq.map_or(seq, |n| n + 1) };
        if self.log.is_empty() {
            self.checkpoint.clone_from(&self.current);
        }
        let predicted = self.current.predict_next()?;
        self.newest_seq = Some(seq);
        self.log.push_back((seq, None));
        self.unresolved += 1;
        self.evict(seq);
        Ok(predicted)
    }

    fn reset(&mut self) {
        self.current.reset();
        self.checkpoint.reset();
        self.log.clear();
        self.unresolved = 0;
        self.dirty = false;
        self.newest_seq = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::predictor::{ConstantVelocity, KalmanConfig, KalmanPredictor};
    use crate::ukf::{UkfConfig, UkfPredictor};
    use nalgebra::UnitQuaternion;

    /// A command with some motion on every axis that varies with `seq`.
    fn cmd(seq: u64) -> BimanualDelta {
        let mut d = BimanualDelta::zero();
        let s = seq as f64;
        for (a, arm) in d.arms.iter_mut().enumerate() {
            arm.delta_position_m.x = 1e-5 + 1e-7 * s * (a as f64 + 1.0);
            arm.delta_position_m.y = -2e-6 * (s * 0.1).sin();
            arm.delta_gripper_rad = 1e-4 * (s * 0.05).cos();
            arm.delta_orientation = UnitQuaternion::from_euler_angles(1e-4, -2e-5 * s.sqrt(), 3e-5);
        }
        d
    }

    /// Runs `script` (`Some(seq)` observes `cmd(seq)`, `None` predicts the next number) and
    /// returns the next five predictions.
    fn run<P: SequentialPredictor>(p: P, script: &[(u64, bool)]) -> Vec<BimanualDelta> {
        let mut w = InSequence::new(p, 16);
        for &(seq, real) in script {
            if real {
                assert_eq!(w.observe(seq, &cmd(seq)), Observation::Placed, "seq {seq}");
            } else {
                w.predict(seq).unwrap();
            }
        }
        let next = script.iter().map(|s| s.0).max().unwrap_or(0) + 1;
        (next..next + 5).map(|s| w.predict(s).unwrap()).collect()
    }

    /// 1..=17 in order against the same stream where 12 and 13 were predicted, 14 and 15
    /// arrived, then 13 and 12 arrived late, out of order.
    fn late_against_in_order<P: SequentialPredictor>(make: impl Fn() -> P) {
        let in_order: Vec<(u64, bool)> = (1..=17).map(|s| (s, true)).collect();
        let mut late: Vec<(u64, bool)> = (1..=11).map(|s| (s, true)).collect();
        late.extend([(12, false), (13, false), (14, true), (15, true), (13, true), (12, true)]);
        late.extend((16..=17).map(|s| (s, true)));
        let a = run(make(), &in_order);
        let b = run(make(), &late);
        // The same floating-point operations in the same order: bitwise equal.
        assert_eq!(a, b);
        // And the late commands mattered: without them the predictions differ.
        let mut lost = late.clone();
        lost.retain(|&(s, real)| !(real && (s == 12 || s == 13)));
        assert_ne!(run(make(), &lost), a);
    }

    #[test]
    fn late_commands_give_the_in_order_state_kalman() {
        late_against_in_order(|| KalmanPredictor::new(KalmanConfig::default()));
    }

    #[test]
    fn late_commands_give_the_in_order_state_ukf() {
        late_against_in_order(|| UkfPredictor::new(UkfConfig::default(), KalmanConfig::default()));
    }

    #[test]
    fn late_commands_give_the_in_order_state_constant_velocity() {
        late_against_in_order(|| ConstantVelocity::new(5));
    }

    #[test]
    fn a_command_older_than_the_window_is_refused_and_the_log_stays_bounded() {
        let mut w = InSequence::new(KalmanPredictor::new(KalmanConfig::default()), 8);
        w.observe(1, &cmd(1));
        w.predict(2).unwrap(); // never arrives
        for s in 3..=40 {
            w.observe(s, &cmd(s));
        }
        assert!(w.log.len() <= 8, "log {}", w.log.len());
        assert!(w.log.is_empty(), "nothing outstanding once 2 left the window");
        assert_eq!(w.observe(2, &cmd(2)), Observation::OutsideWindow);
        // A duplicate of an executed command, or of one never predicted, is not placed either.
        assert_eq!(w.observe(39, &cmd(39)), Observation::OutsideWindow);
    }

    #[test]
    fn in_order_streaming_keeps_no_log_and_matches_the_bare_filter() {
        let mut bare = KalmanPredictor::new(KalmanConfig::default());
        let mut w = InSequence::new(bare.clone(), 64);
        for s in 1..=100 {
            bare.observe(&cmd(s));
            w.observe(s, &cmd(s));
            assert!(w.log.is_empty());
        }
        for s in 101..=110 {
            assert_eq!(w.predict(s).unwrap(), bare.predict_next().unwrap());
        }
        assert_eq!(w.log.len(), 10);
        w.reset();
        assert!(w.log.is_empty() && w.newest_seq.is_none());
    }
}
