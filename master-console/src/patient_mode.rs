//! What the console knows of the patient's mode, from its two sources (sans-IO).
//!
//! The patient says its mode twice: a mode event at each transition (once, best effort) and
//! the mode field of every feedback message (100 Hz). Over a WAN whose link went down, the
//! transition to E-Stop may happen while nothing gets through, so its event is lost and only
//! the feedback after the link returns tells the console. The tracker takes both:
//!
//! - an event is believed at once, unless it is older (on the patient's clock, which both
//!   carry) than what the tracker already knows: the events held back by a dead link arrive
//!   after the feedback that came back first;
//! - the feedback is believed when [`FEEDBACK_AGREEMENT`] messages in a row say the same
//!   mode, so a single late feedback (published just before a transition, arriving after its
//!   event: the two keys are not ordered with each other) does not undo what the event said.
//!
//! A restarted patient's clock starts again near 0; a silence ([`PatientModeTracker::forget`])
//! or a feedback time that went back by more than [`RESTART_BACKSTEP_NS`] starts afresh.
//!
//! Either way, an entry into E-Stop is reported once ([`Observation::EnteredEStop`]), which is
//! what starts the console's `--reset-after-estop-s` clock.

use teleop_protocol::wire::Mode;

/// Consecutive feedback messages that must agree before they override the known mode
/// (50 ms at the patient's 100 Hz).
pub const FEEDBACK_AGREEMENT: u32 = 5;

/// A feedback time this far behind the newest one known means another run of the patient.
pub const RESTART_BACKSTEP_NS: u64 = 1_000_000_000;

/// What an observation changed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Observation {
    /// The known mode did not change.
    Unchanged,
    /// The known mode changed, not into E-Stop.
    Changed,
    /// The patient entered E-Stop (from another mode or from not knowing).
    EnteredEStop,
}

/// The console's view of the patient's mode.
#[derive(Clone, Debug, Default)]
pub struct PatientModeTracker {
    mode: Option<Mode>,
    /// The patient's time (ns) of the newest observation believed.
    as_of_ns: Option<u64>,
    /// The mode the latest feedback messages say, while it differs from `mode`, and in how
    /// many messages in a row.
    candidate: Option<(Mode, u32)>,
    feedback_overrides: u64,
}

impl PatientModeTracker {
    /// The patient's mode as last known, `None` before any or after [`Self::forget`].
    pub fn mode(&self) -> Option<Mode> {
        self.mode
    }

    /// Times the feedback changed the known mode where no event had (events lost or late).
    pub fn feedback_overrides(&self) -> u64 {
        self.feedback_overrides
    }

    /// A mode event said the patient entered `to` at `time_ns` (its clock).
    pub fn on_event(&mut self, time_ns: u64, to: Mode) -> Observation {
        if self.as_of_ns.is_some_and(|t| time_ns < t) {
            return Observation::Unchanged;
        }
        self.candidate = None;
        self.as_of_ns = Some(time_ns);
        self.set(to)
    }

    /// A feedback message said the patient was in `mode` at `time_ns` (its clock).
    pub fn on_feedback(&mut self, time_ns: u64, mode: Mode) -> Observation {
        if self.as_of_ns.is_some_and(|t| time_ns.saturating_add(RESTART_BACKSTEP_NS) < t) {
            self.forget();
        }
        if self.mode == Some(mode) {
            self.candidate = None;
            self.as_of_ns = self.as_of_ns.max(Some(time_ns));
            return Observation::Unchanged;
        }
        let streak = match self.candidate {
            Some((m, n)) if m == mode => n + 1,
            _ => 1,
        };
        if streak < FEEDBACK_AGREEMENT {
            self.candidate = Some((mode, streak));
            return Observation::Unchanged;
        }
        self.candidate = None;
        self.as_of_ns = self.as_of_ns.max(Some(time_ns));
        self.feedback_overrides += 1;
        self.set(mode)
    }

    /// The patient went silent: its mode is unknown until it says it again.
    pub fn forget(&mut self) {
        self.mode = None;
        self.as_of_ns = None;
        self.candidate = None;
    }

    fn set(&mut self, to: Mode) -> Observation {
        let before = self.mode.replace(to);
        match (before, to) {
            (b, t) if b == Some(t) => Observation::Unchanged,
            (_, Mode::EStop) => Observation::EnteredEStop,
            _ => Observation::Changed,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    /// Feedback every 10 ms from `from_ms`, `n` messages saying `mode`; the last observation.
    fn feedback(t: &mut PatientModeTracker, from_ms: u64, n: u32, mode: Mode) -> Vec<Observation> {
        (0..n as u64).map(|i| t.on_feedback((from_ms + 10 * i) * MS, mode)).collect()
    }

    #[test]
    fn an_event_is_believed_at_once_and_reports_the_estop_entry_once() {
        let mut t = PatientModeTracker::default();
        assert_eq!(t.on_event(0, Mode::Teleoperation), Observation::Changed);
        assert_eq!(t.on_event(100 * MS, Mode::EStop), Observation::EnteredEStop);
        assert!(feedback(&mut t, 110, 20, Mode::EStop).iter().all(|o| *o == Observation::Unchanged));
        assert_eq!(t.on_event(400 * MS, Mode::EStop), Observation::Unchanged);
        assert_eq!(t.feedback_overrides(), 0);
    }

    #[test]
    fn a_lost_estop_event_is_learned_from_the_feedback() {
        let mut t = PatientModeTracker::default();
        t.on_event(0, Mode::Teleoperation);
        // The link was down: the events into recovery and E-Stop never arrived.
        let seen = feedback(&mut t, 5000, FEEDBACK_AGREEMENT, Mode::EStop);
        assert!(seen[..seen.len() - 1].iter().all(|o| *o == Observation::Unchanged), "{seen:?}");
        assert_eq!(seen.last(), Some(&Observation::EnteredEStop));
        assert_eq!(t.mode(), Some(Mode::EStop));
        assert_eq!(t.feedback_overrides(), 1);
    }

    #[test]
    fn events_held_back_by_the_link_do_not_count_the_estop_twice() {
        let mut t = PatientModeTracker::default();
        t.on_event(0, Mode::Teleoperation);
        let seen = feedback(&mut t, 6000, FEEDBACK_AGREEMENT, Mode::EStop);
        assert_eq!(seen.last(), Some(&Observation::EnteredEStop));
        // The events sent while the link was down arrive after the feedback.
        assert_eq!(t.on_event(2000 * MS, Mode::LongTermRecovery), Observation::Unchanged);
        assert_eq!(t.on_event(2300 * MS, Mode::EStop), Observation::Unchanged);
        assert_eq!(t.mode(), Some(Mode::EStop));
        // The reset's event is newer, and believed.
        assert_eq!(t.on_event(8000 * MS, Mode::Teleoperation), Observation::Changed);
    }

    #[test]
    fn one_late_feedback_does_not_undo_an_event() {
        let mut t = PatientModeTracker::default();
        t.on_event(0, Mode::EStop);
        t.on_event(1000 * MS, Mode::Teleoperation); // the reset's event
                                                    // A feedback published just after the reset's step but still saying E-Stop.
        assert_eq!(t.on_feedback(1000 * MS + 5, Mode::EStop), Observation::Unchanged);
        assert!(feedback(&mut t, 1010, 3 * FEEDBACK_AGREEMENT, Mode::Teleoperation)
            .iter()
            .all(|o| *o == Observation::Unchanged));
        assert_eq!(t.mode(), Some(Mode::Teleoperation));
        // Disagreeing messages that are interrupted start their count again.
        feedback(&mut t, 2000, FEEDBACK_AGREEMENT - 1, Mode::EStop);
        t.on_feedback(2100 * MS, Mode::Teleoperation);
        assert_eq!(t.on_feedback(2110 * MS, Mode::EStop), Observation::Unchanged);
        assert_eq!(t.mode(), Some(Mode::Teleoperation));
    }

    #[test]
    fn a_restarted_patient_is_a_new_entry_after_a_silence_or_a_clock_step_back() {
        let mut t = PatientModeTracker::default();
        t.on_event(60_000 * MS, Mode::EStop);
        t.forget();
        assert_eq!(t.mode(), None);
        let seen = feedback(&mut t, 100, FEEDBACK_AGREEMENT, Mode::EStop);
        assert_eq!(seen.last(), Some(&Observation::EnteredEStop));
        // Without the silence: the new run's clock is far behind, so it starts afresh too.
        let mut t = PatientModeTracker::default();
        t.on_event(60_000 * MS, Mode::Teleoperation);
        let seen = feedback(&mut t, 100, FEEDBACK_AGREEMENT, Mode::EStop);
        assert_eq!(seen.last(), Some(&Observation::EnteredEStop));
        // Its events are believed: the time of the newest knowledge went with the old run.
        assert_eq!(t.on_event(2000 * MS, Mode::Teleoperation), Observation::Changed);
    }
}
