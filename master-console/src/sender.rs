//! The console's send loop, sans-IO: what to send for each planned packet.
//!
//! [`ConsoleSender::step`] takes one packet of the plan (its time, the frame-to-frame delta,
//! the pedal, the source's motion primitives), the clocks and what the console has seen of
//! the patient, and returns the [`SurgeonCommand`] to publish (the next sequence number), the
//! motion primitives when they changed, and the surgeon's requests due now: a reset asked for
//! by a key, at a `--reset-at-s` time or `--reset-after-estop-s` after an entry into E-Stop
//! (once per entry), an abort by a key or `--abort-after-long-term-s` into a Long-Term
//! Recovery episode (once per episode), each re-sent until acknowledged ([`SurgeonRequests`]).
//! The `master-console` binary is the shell: it sleeps until each packet's time, puts what
//! this returns on Zenoh and records it.

use std::collections::VecDeque;

use teleop_protocol::pose::BimanualDelta;
use teleop_protocol::task::MotionPrimitive;
use teleop_protocol::wire::{flags, Mode, SurgeonCommand, ARM_COUNT};
use thiserror::Error;

use crate::requests::{Acks, RequestSend, SurgeonRequests};

/// The source's motion primitives, one per arm.
pub type ArmPrimitives = [Option<MotionPrimitive>; ARM_COUNT];

/// One packet to send: when (seconds after streaming starts), what, the pedal, and the
/// source's ground-truth motion primitives.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Planned {
    pub t_s: f64,
    pub delta: BimanualDelta,
    pub pedal_engaged: bool,
    pub motion_primitive: ArmPrimitives,
}

/// When the console asks for the surgeon's requests by itself (the command line's options).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RequestSchedule {
    /// Resets at these times, seconds since streaming started (any order).
    pub reset_at_s: Vec<f64>,
    /// A reset this long after each entry into E-Stop seen, seconds.
    pub reset_after_estop_s: Option<f64>,
    /// An abort this long into each Long-Term Recovery episode seen, seconds.
    pub abort_after_long_term_s: Option<f64>,
}

/// A schedule that cannot be followed.
#[derive(Debug, Error, PartialEq)]
pub enum ScheduleError {
    #[error("{name} must be ≥ 0 seconds, got {value}")]
    Negative { name: &'static str, value: f64 },
}

impl RequestSchedule {
    /// Every time is finite and ≥ 0 (named as its option).
    pub fn validate(&self) -> Result<(), ScheduleError> {
        let check = |name: &'static str, value: f64| {
            if value >= 0.0 && value.is_finite() {
                Ok(())
            } else {
                Err(ScheduleError::Negative { name, value })
            }
        };
        self.reset_at_s.iter().try_for_each(|t| check("--reset-at-s", *t))?;
        self.reset_after_estop_s.map_or(Ok(()), |d| check("--reset-after-estop-s", d))?;
        self.abort_after_long_term_s.map_or(Ok(()), |d| check("--abort-after-long-term-s", d))
    }
}

/// What the console has seen of the patient and of the surgeon's keys, at a packet. Times
/// are on the console's monotonic clock, ns.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Seen {
    /// The patient's mode as last known (None: not known, or its feedback fell silent).
    pub mode: Option<Mode>,
    /// When the patient was last seen entering E-Stop.
    pub estop_entered_ns: Option<u64>,
    /// When the patient was last seen entering Long-Term Recovery.
    pub long_term_entered_ns: Option<u64>,
    /// Mode events acknowledging a reset or an abort, so far.
    pub acks: Acks,
    /// A key asked for a reset / an abort since the last packet.
    pub key_reset: bool,
    pub key_abort: bool,
}

/// The clocks at a packet: the console's monotonic clock (ns) and Unix time (ns, the wire's
/// send times).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Clocks {
    pub now_ns: u64,
    pub wall_ns: u64,
}

/// What to send for one packet.
#[derive(Clone, Debug, PartialEq)]
pub struct Step {
    pub command: SurgeonCommand,
    /// The source's motion primitives, when they changed at this packet (to record).
    pub motion_primitive_changed: Option<ArmPrimitives>,
    /// Requests to put, after the command.
    pub requests: Vec<RequestSend>,
}

/// The console's send loop state: sequence numbers, the request schedule, the retried
/// requests.
#[derive(Debug)]
pub struct ConsoleSender {
    session_id: u32,
    stream_id: u64,
    seq: u64,
    schedule: RequestSchedule,
    /// `--reset-at-s` times not reached yet, in order.
    resets_due_at_s: VecDeque<f64>,
    /// The E-Stop entry already answered with a reset, the episode already aborted.
    estop_answered_ns: Option<u64>,
    long_term_aborted_ns: Option<u64>,
    last_motion_primitive: ArmPrimitives,
    pub requests: SurgeonRequests,
}

impl ConsoleSender {
    /// A sender for `stream_id` (random per run, non-zero) whose request ids start from
    /// `request_base` (random per run).
    pub fn new(
        session_id: u32,
        stream_id: u64,
        request_base: u64,
        schedule: RequestSchedule,
    ) -> Result<Self, ScheduleError> {
        schedule.validate()?;
        let mut due = schedule.reset_at_s.clone();
        due.sort_by(f64::total_cmp);
        Ok(Self {
            session_id,
            stream_id,
            seq: 0,
            schedule,
            resets_due_at_s: due.into(),
            estop_answered_ns: None,
            long_term_aborted_ns: None,
            last_motion_primitive: [None; ARM_COUNT],
            requests: SurgeonRequests::new(request_base),
        })
    }

    /// Commands made so far (the last sequence number).
    pub fn sent(&self) -> u64 {
        self.seq
    }

    /// The command, the motion primitives if they changed, and the requests due for `packet`.
    pub fn step(&mut self, packet: &Planned, clocks: Clocks, seen: &Seen) -> Step {
        self.seq += 1;
        let command = SurgeonCommand {
            session_id: self.session_id,
            stream_id: self.stream_id,
            seq: self.seq,
            sent_ns: clocks.wall_ns,
            flags: if packet.pedal_engaged { flags::PEDAL_ENGAGED } else { 0 },
            delta: packet.delta,
        };
        let changed = packet.motion_primitive != self.last_motion_primitive;
        self.last_motion_primitive = packet.motion_primitive;
        if self.reset_due(packet.t_s, clocks.now_ns, seen) {
            self.requests.reset.request();
        }
        if self.abort_due(clocks.now_ns, seen) {
            self.requests.abort.request();
        }
        let requests = self.requests.poll((clocks.now_ns, clocks.wall_ns), seen.mode, seen.acks);
        Step { command, motion_primitive_changed: changed.then_some(packet.motion_primitive), requests }
    }

    /// A reset asked for now: by a key, a `--reset-at-s` time reached, or
    /// `--reset-after-estop-s` after an E-Stop entry not answered yet.
    fn reset_due(&mut self, t_s: f64, now_ns: u64, seen: &Seen) -> bool {
        let mut due = seen.key_reset;
        while self.resets_due_at_s.front().is_some_and(|t| *t <= t_s) {
            self.resets_due_at_s.pop_front();
            due = true;
        }
        if let (Some(after_s), Some(entered)) = (self.schedule.reset_after_estop_s, seen.estop_entered_ns) {
            if self.estop_answered_ns != Some(entered) && elapsed_s(now_ns, entered) >= after_s {
                self.estop_answered_ns = Some(entered);
                due = true;
            }
        }
        due
    }

    /// An abort asked for now: by a key, or `--abort-after-long-term-s` into a Long-Term
    /// Recovery episode under way and not aborted yet.
    fn abort_due(&mut self, now_ns: u64, seen: &Seen) -> bool {
        let scheduled = match (self.schedule.abort_after_long_term_s, seen.long_term_entered_ns) {
            (Some(after_s), Some(entered))
                if seen.mode == Some(Mode::LongTermRecovery)
                    && self.long_term_aborted_ns != Some(entered)
                    && elapsed_s(now_ns, entered) >= after_s =>
            {
                self.long_term_aborted_ns = Some(entered);
                true
            }
            _ => false,
        };
        scheduled | seen.key_abort
    }
}

fn elapsed_s(now_ns: u64, since_ns: u64) -> f64 {
    now_ns.saturating_sub(since_ns) as f64 / 1e9
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: u64 = 1_000_000_000;

    fn packet(t_s: f64) -> Planned {
        Planned { t_s, delta: BimanualDelta::zero(), pedal_engaged: true, motion_primitive: [None; ARM_COUNT] }
    }

    fn at(s: f64) -> Clocks {
        Clocks { now_ns: (s * 1e9) as u64, wall_ns: 1_700_000_000 * S + (s * 1e9) as u64 }
    }

    fn resets(step: &Step) -> usize {
        step.requests.iter().filter(|r| !r.abort).count()
    }

    #[test]
    fn commands_carry_the_next_sequence_number_the_pedal_and_the_send_time() {
        let mut s = ConsoleSender::new(2, 77, 5, RequestSchedule::default()).unwrap();
        let a = s.step(&packet(0.0), at(0.0), &Seen::default());
        let mut released = packet(0.002);
        released.pedal_engaged = false;
        let b = s.step(&released, at(0.002), &Seen::default());
        assert_eq!((a.command.seq, b.command.seq, s.sent()), (1, 2, 2));
        assert_eq!((a.command.session_id, a.command.stream_id), (2, 77));
        assert_eq!((a.command.flags, b.command.flags), (flags::PEDAL_ENGAGED, 0));
        assert_eq!(b.command.sent_ns, at(0.002).wall_ns);
        assert!(a.requests.is_empty() && b.requests.is_empty());
    }

    #[test]
    fn the_motion_primitives_are_given_only_when_they_change() {
        let mut s = ConsoleSender::new(1, 1, 1, RequestSchedule::default()).unwrap();
        let mut p = packet(0.0);
        assert_eq!(s.step(&p, at(0.0), &Seen::default()).motion_primitive_changed, None, "none at the start");
        p.motion_primitive[1] = Some(MotionPrimitive::ALL[0]);
        assert_eq!(s.step(&p, at(0.01), &Seen::default()).motion_primitive_changed, Some(p.motion_primitive));
        assert_eq!(s.step(&p, at(0.02), &Seen::default()).motion_primitive_changed, None);
    }

    #[test]
    fn a_reset_at_each_scheduled_time_and_once_per_estop_entry() {
        let schedule =
            RequestSchedule { reset_at_s: vec![2.0, 1.0], reset_after_estop_s: Some(0.5), ..Default::default() };
        let mut s = ConsoleSender::new(1, 1, 100, schedule).unwrap();
        assert_eq!(resets(&s.step(&packet(0.9), at(0.9), &Seen::default())), 0);
        assert_eq!(resets(&s.step(&packet(1.0), at(1.0), &Seen::default())), 1, "the earlier time, given second");
        let first_acked = Seen { acks: Acks { resets: 1, aborts: 0 }, ..Default::default() };
        assert_eq!(resets(&s.step(&packet(1.5), at(1.5), &first_acked)), 0, "acknowledged");
        assert_eq!(resets(&s.step(&packet(2.0), at(2.0), &first_acked)), 1, "the later time");
        let second_acked = Seen { acks: Acks { resets: 2, aborts: 0 }, ..Default::default() };
        assert_eq!(resets(&s.step(&packet(3.0), at(3.0), &second_acked)), 0);
        let estop = Seen { mode: Some(Mode::EStop), estop_entered_ns: Some(10 * S), ..second_acked };
        assert_eq!(resets(&s.step(&packet(10.4), at(10.4), &estop)), 0, "0.4 s into E-Stop");
        assert_eq!(resets(&s.step(&packet(10.5), at(10.5), &estop)), 1, "0.5 s into E-Stop");
        assert_eq!(resets(&s.step(&packet(10.6), at(10.6), &estop)), 0, "a retry only after 200 ms");
        assert_eq!(resets(&s.step(&packet(10.8), at(10.8), &estop)), 1, "not acknowledged: re-sent");
        let acked = Seen { acks: Acks { resets: 3, aborts: 0 }, ..estop };
        assert_eq!(resets(&s.step(&packet(11.0), at(11.0), &acked)), 0, "acknowledged, and the entry answered");
        assert_eq!(s.requests.reset.requested, 3);
        let again = Seen { estop_entered_ns: Some(20 * S), ..acked };
        assert_eq!(resets(&s.step(&packet(20.6), at(20.6), &again)), 1, "a new entry, a new reset");
    }

    #[test]
    fn an_abort_once_per_long_term_episode_only_while_it_lasts() {
        let schedule = RequestSchedule { abort_after_long_term_s: Some(1.0), ..Default::default() };
        let mut s = ConsoleSender::new(1, 1, 7 << 32, schedule).unwrap();
        let lt = Seen { mode: Some(Mode::LongTermRecovery), long_term_entered_ns: Some(5 * S), ..Default::default() };
        assert!(s.step(&packet(5.5), at(5.5), &lt).requests.is_empty());
        let ended = Seen { mode: Some(Mode::EStop), ..lt };
        assert!(s.step(&packet(6.5), at(6.5), &ended).requests.is_empty(), "the episode is over");
        let sent = s.step(&packet(6.6), at(6.6), &lt);
        assert_eq!(sent.requests.iter().map(|r| (r.abort, r.attempt.request_id)).collect::<Vec<_>>(), [(true, 7)]);
        let later = s.step(&packet(7.0), at(7.0), &Seen { acks: Acks { resets: 0, aborts: 1 }, ..lt });
        assert!(later.requests.is_empty(), "asked once per episode, and acknowledged");
        assert_eq!(s.requests.abort.requested, 1);
        let key = s.step(&packet(7.1), at(7.1), &Seen { key_abort: true, acks: Acks { resets: 0, aborts: 1 }, ..lt });
        assert_eq!(key.requests.len(), 1, "a key asks again");
    }

    #[test]
    fn a_negative_or_nan_time_is_refused_with_its_option() {
        for (schedule, name) in [
            (RequestSchedule { reset_at_s: vec![1.0, -1.0], ..Default::default() }, "--reset-at-s"),
            (RequestSchedule { reset_after_estop_s: Some(f64::NAN), ..Default::default() }, "--reset-after-estop-s"),
            (
                RequestSchedule { abort_after_long_term_s: Some(-0.1), ..Default::default() },
                "--abort-after-long-term-s",
            ),
        ] {
            let e = ConsoleSender::new(1, 1, 1, schedule).unwrap_err().to_string();
            assert!(e.contains(name), "{e}");
        }
    }
}
