//! Every real command reaches a recursive predictor in sequence order, late ones included.
//!
//! A filter such as [`crate::predictor::KalmanPredictor`] is a recursion over the command
//! stream: one process step per sequence number, a measurement where the real command is
//! known. On a reordering network the real command of a slot often arrives after the slot was
//! predicted and after newer commands were executed. The controller reconciles the arm with it
//! (the handover correction); [`InSequence`] makes the predictor see it too, as if it had
//! arrived in order: it rewinds to the state before the late command's slot and replays the
//! steps since, with the late command in its slot.
//!
//! ## Cost and bounds
//!
//! - An in-order stream with no outstanding prediction costs nothing extra: no log is kept.
//! - While predictions are outstanding, each step is logged with the state before it (`seq`,
//!   the real command or "predicted", a copy of the filter). A late command marks the log
//!   dirty from its slot; the replay runs once, lazily, before the next step, from the
//!   earliest slot that changed. A control iteration that takes many late packets replays
//!   once, and the work is the number of steps since the latest-arriving slot, not the log.
//! - The log spans at most `window_packets` sequence numbers; older steps are final. A
//!   command later than that is not fed back ([`Observation::OutsideWindow`], which the
//!   controller counts). A replay therefore costs at most `window_packets` filter steps.
//! - Log entries are reused, so a filter whose `clone_from` does not allocate (all of ours)
//!   makes the steady state allocation-free.
//! - A replayed prediction is recomputed from the corrected state; it changes the filter's
//!   state only. What the arm executed was already corrected by the controller.

use std::collections::VecDeque;

use teleop_protocol::pose::BimanualDelta;

use crate::predictor::{Observation, PredictorError, SequentialPredictor, ShortTermPredictor};

/// Default `[predictor] late_window_packets`: 128 ms at 500 Hz, about 2.5 mean delays of the
/// paper's 50 ms exponential delay.
pub const DEFAULT_LATE_WINDOW_PACKETS: u64 = 64;

/// One logged step.
struct Step<P> {
    seq: u64,
    /// The real command, or `None` while the step is known only by its prediction.
    real: Option<BimanualDelta>,
    /// The filter's state before this step.
    before: P,
}

/// A [`SequentialPredictor`] fed in sequence order by rewind and replay (module docs).
pub struct InSequence<P: SequentialPredictor> {
    /// The state after every step so far (valid unless `dirty_from` is set).
    current: P,
    log: VecDeque<Step<P>>,
    /// Entries taken out of the log, kept for reuse.
    spare: Vec<Step<P>>,
    /// Steps in `log` still known only by their prediction.
    unresolved: usize,
    /// The earliest log index whose step changed since `current` was computed.
    dirty_from: Option<usize>,
    /// The newest step's sequence number.
    newest_seq: Option<u64>,
    window_packets: u64,
    /// Predictions that failed during a replay (the original run's succeeded).
    replay_faults: u64,
}

impl<P: SequentialPredictor> InSequence<P> {
    /// `window_packets`: how far back in sequence numbers a late command is still placed
    /// (0: none is; the predictor then sees only the commands that arrived in order).
    pub fn new(predictor: P, window_packets: u64) -> Self {
        Self {
            current: predictor,
            log: VecDeque::with_capacity(window_packets.min(4096) as usize),
            spare: Vec::new(),
            unresolved: 0,
            dirty_from: None,
            newest_seq: None,
            window_packets,
            replay_faults: 0,
        }
    }

    /// Predictions that failed when replayed.
    pub fn replay_faults(&self) -> u64 {
        self.replay_faults
    }

    /// Re-runs the log from the earliest changed step after late commands were placed.
    fn replay_if_dirty(&mut self) {
        let Some(from) = self.dirty_from.take() else { return };
        self.current.clone_from(&self.log[from].before);
        for j in from..self.log.len() {
            if j > from {
                self.log[j].before.clone_from(&self.current);
            }
            match self.log[j].real {
                Some(cmd) => self.current.observe(&cmd),
                None => {
                    if self.current.predict_next().is_err() {
                        self.replay_faults += 1;
                    }
                }
            }
        }
        self.trim();
    }

    /// Drops the steps no late command can change any more: leading real steps, those older
    /// than the window from `newest`, and the whole log once nothing is outstanding.
    fn trim(&mut self) {
        if self.dirty_from.is_some() {
            return; // A replay still needs the states in the log.
        }
        let newest = self.newest_seq.unwrap_or(0);
        while let Some(front) = self.log.front() {
            let outside = newest - front.seq >= self.window_packets;
            if !(outside || front.real.is_some() || self.unresolved == 0) {
                break;
            }
            if let Some(step) = self.log.pop_front() {
                self.unresolved -= usize::from(step.real.is_none());
                self.spare.push(step);
            }
        }
    }

    /// Logs the step about to be taken from `current`.
    fn log_step(&mut self, seq: u64, real: Option<BimanualDelta>) {
        let step = match self.spare.pop() {
            Some(mut step) => {
                step.before.clone_from(&self.current);
                step.seq = seq;
                step.real = real;
                step
            }
            None => Step { seq, real, before: self.current.clone() },
        };
        self.unresolved += usize::from(real.is_none());
        self.log.push_back(step);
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
            if !self.log.is_empty() {
                self.log_step(seq, Some(*command));
            }
            self.current.observe(command);
            self.newest_seq = Some(seq);
            self.trim();
            return Observation::Placed;
        }
        match self.log.binary_search_by_key(&seq, |s| s.seq) {
            Ok(i) if self.log[i].real.is_none() => {
                self.log[i].real = Some(*command);
                self.unresolved -= 1;
                self.dirty_from = Some(self.dirty_from.map_or(i, |d| d.min(i)));
                Observation::Placed
            }
            _ => Observation::OutsideWindow,
        }
    }

    /// `seq` must be newer than every step so far; an older one is taken as the next number,
    /// so the log stays in sequence order.
    fn predict(&mut self, seq: u64) -> Result<BimanualDelta, PredictorError> {
        self.replay_if_dirty();
        let seq = if self.is_new(seq) { seq } else { self.newest_seq.map_or(seq, |n| n + 1) };
        let logged = self.window_packets > 0;
        if logged {
            self.log_step(seq, None);
        }
        match self.current.predict_next() {
            Ok(predicted) => {
                self.newest_seq = Some(seq);
                self.trim();
                Ok(predicted)
            }
            Err(e) => {
                if logged {
                    // The step did not happen: restore the state before it and forget it.
                    if let Some(step) = self.log.pop_back() {
                        self.current.clone_from(&step.before);
                        self.unresolved -= 1;
                        self.spare.push(step);
                    }
                }
                Err(e)
            }
        }
    }

    fn reset(&mut self) {
        self.current.reset();
        self.spare.extend(self.log.drain(..));
        self.unresolved = 0;
        self.dirty_from = None;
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

    /// 12 lost for good, 13 late: the replay starts at 13's slot, after the still-predicted
    /// 12, and gives the state of the stream where 13 arrived in time.
    fn lost_then_late_against_in_time<P: SequentialPredictor>(make: impl Fn() -> P) {
        let mut in_time: Vec<(u64, bool)> = (1..=11).map(|s| (s, true)).collect();
        in_time.extend([(12, false), (13, true), (14, true), (15, true), (16, true)]);
        let mut late: Vec<(u64, bool)> = (1..=11).map(|s| (s, true)).collect();
        late.extend([(12, false), (13, false), (14, true), (15, true), (13, true), (16, true)]);
        assert_eq!(run(make(), &in_time), run(make(), &late));
    }

    #[test]
    fn late_commands_give_the_in_order_state_kalman() {
        late_against_in_order(|| KalmanPredictor::new(KalmanConfig::default()));
        lost_then_late_against_in_time(|| KalmanPredictor::new(KalmanConfig::default()));
    }

    #[test]
    fn late_commands_give_the_in_order_state_ukf() {
        late_against_in_order(|| UkfPredictor::new(UkfConfig::default(), KalmanConfig::default()));
        lost_then_late_against_in_time(|| UkfPredictor::new(UkfConfig::default(), KalmanConfig::default()));
    }

    #[test]
    fn late_commands_give_the_in_order_state_constant_velocity() {
        late_against_in_order(|| ConstantVelocity::new(5));
        lost_then_late_against_in_time(|| ConstantVelocity::new(5));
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
    fn window_zero_feeds_nothing_late_back() {
        let mut w = InSequence::new(KalmanPredictor::new(KalmanConfig::default()), 0);
        w.observe(1, &cmd(1));
        w.predict(2).unwrap();
        assert!(w.log.is_empty());
        assert_eq!(w.observe(2, &cmd(2)), Observation::OutsideWindow);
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
