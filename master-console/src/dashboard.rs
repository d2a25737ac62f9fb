//! What `master-console top` shows, as state fed by the session's messages (sans-IO: each
//! `on_*` takes the time it arrived; [`Dashboard::plain_line`] renders it). The subscriber
//! process is its own node and adds nothing to the patient's loop.
//!
//! Shown: the mode and the time in it, the last transitions with their reasons, the
//! feedback's rate and age, the relay's loss rate and mean burst length, the recognized MP
//! per arm, and what the operator can do in E-Stop. Latency: only the age of the newest
//! feedback (receive time here minus nothing; one-way latency needs clock offsets between
//! the hosts, round trip needs echoes the feedback does not carry yet).

use std::collections::VecDeque;

use serde_json::Value;
use teleop_protocol::wire::{Mode, ModeEvent, RobotFeedback, ARM_COUNT};

/// How many transitions (short-term excursions aside) are kept for the display.
const RECENT_TRANSITIONS: usize = 5;

/// One transition as shown.
#[derive(Clone, Debug, PartialEq)]
pub struct Shown {
    pub at_ns: u64,
    pub from: Mode,
    pub to: Mode,
    pub reason: String,
}

/// The dashboard's state.
#[derive(Debug, Default)]
pub struct Dashboard {
    mode: Option<Mode>,
    mode_since_ns: u64,
    transitions: VecDeque<Shown>,
    feedback_ns: VecDeque<u64>,
    recognized: [Option<String>; ARM_COUNT],
    relay_loss_rate: Option<f64>,
    relay_mean_burst: Option<f64>,
    /// Mode changes into or out of Short-Term Recovery that go back to Teleoperation.
    short_term_excursions: u64,
    /// Mode events and feedback messages taken, for the exit statistics.
    pub mode_events: u64,
    pub feedback: u64,
}

impl Dashboard {
    /// The patient's mode, as the newest mode event or feedback says.
    pub fn mode(&self) -> Option<Mode> {
        self.mode
    }

    fn set_mode(&mut self, now_ns: u64, mode: Mode) {
        if self.mode != Some(mode) {
            self.mode = Some(mode);
            self.mode_since_ns = now_ns;
        }
    }

    pub fn on_mode_event(&mut self, now_ns: u64, e: &ModeEvent) {
        self.mode_events += 1;
        self.set_mode(now_ns, e.to);
        if Mode::is_short_term_excursion(e.from, e.to) {
            self.short_term_excursions += 1;
            return;
        }
        self.transitions.push_back(Shown { at_ns: now_ns, from: e.from, to: e.to, reason: format!("{:?}", e.reason) });
        while self.transitions.len() > RECENT_TRANSITIONS {
            self.transitions.pop_front();
        }
    }

    pub fn on_feedback(&mut self, now_ns: u64, f: &RobotFeedback) {
        self.feedback += 1;
        self.set_mode(now_ns, f.mode);
        self.feedback_ns.push_back(now_ns);
        while self.feedback_ns.front().is_some_and(|t| now_ns.saturating_sub(*t) > 1_000_000_000) {
            self.feedback_ns.pop_front();
        }
        self.recognized = f.motion_primitive.map(|m| m.map(|m| m.label().to_string()));
    }

    /// The relay's statistics message (JSON on `teleop/<s>/netem/stats`).
    pub fn on_relay_stats(&mut self, v: &Value) {
        self.relay_loss_rate = v["loss_rate"].as_f64();
        self.relay_mean_burst = v["mean_burst_length"].as_f64();
    }

    /// One line, starting with the mode name (`unknown` before any message).
    pub fn plain_line(&self, now_ns: u64, reset_key: bool) -> String {
        let mode = self.mode.map_or("unknown", |m| m.name());
        let in_mode_s = now_ns.saturating_sub(self.mode_since_ns) as f64 / 1e9;
        let mut line = format!("{mode} for {in_mode_s:.1} s");
        // The newest transition that is not a short-term excursion (those come many a
        // second under loss), and how many excursions there were.
        if let Some(t) = self.transitions.back() {
            let ago_s = now_ns.saturating_sub(t.at_ns) as f64 / 1e9;
            line += &format!(" | last {} -> {} ({}) {ago_s:.1} s ago", t.from.name(), t.to.name(), t.reason);
        }
        if self.short_term_excursions > 0 {
            line += &format!(" | {} short-term recoveries", self.short_term_excursions / 2);
        }
        let age_ms = self.feedback_ns.back().map(|t| now_ns.saturating_sub(*t) as f64 / 1e6);
        match age_ms {
            Some(age) => line += &format!(" | feedback {} Hz, newest {age:.0} ms old", self.feedback_ns.len()),
            None => line += " | no feedback",
        }
        if let (Some(l), Some(b)) = (self.relay_loss_rate, self.relay_mean_burst) {
            line += &format!(" | relay loss {:.1} %, mean burst {b:.1}", l * 100.0);
        }
        let mp: Vec<String> = self
            .recognized
            .iter()
            .enumerate()
            .map(|(a, m)| format!("PSM{} {}", a + 1, m.as_deref().unwrap_or("-")))
            .collect();
        line += &format!(" | MP {}", mp.join(", "));
        if self.mode == Some(Mode::EStop) {
            line += if reset_key { " | E-STOP: type r + Enter to reset" } else { " | E-STOP: the console must reset" };
        }
        line
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use teleop_protocol::pose::ArmPose;
    use teleop_protocol::wire::TransitionReason;

    fn event(from: Mode, to: Mode, reason: TransitionReason) -> ModeEvent {
        ModeEvent { session_id: 1, event_seq: 0, time_ns: 0, from, to, reason, head_seq: 0 }
    }

    #[test]
    fn the_line_starts_with_the_mode_and_says_what_to_do_in_e_stop() {
        let mut d = Dashboard::default();
        assert!(d.plain_line(0, true).starts_with("unknown"));
        let f = RobotFeedback {
            session_id: 1,
            feedback_seq: 1,
            robot_time_ns: 0,
            mode: Mode::Teleoperation,
            motion_primitive: [None; ARM_COUNT],
            head_seq: 1,
            measured: [ArmPose::identity(); ARM_COUNT],
        };
        d.on_feedback(1_000_000_000, &f);
        assert!(d.plain_line(1_010_000_000, true).starts_with("teleoperation for 0.0 s"));
        d.on_mode_event(2_000_000_000, &event(Mode::LongTermRecovery, Mode::EStop, TransitionReason::SafeStateReached));
        d.on_relay_stats(&serde_json::json!({"loss_rate": 0.071, "mean_burst_length": 9.9}));
        let line = d.plain_line(3_500_000_000, true);
        assert!(line.starts_with("e_stop for 1.5 s"), "{line}");
        assert!(line.contains("long_term_recovery -> e_stop (SafeStateReached)"), "{line}");
        assert!(line.contains("relay loss 7.1 %") && line.contains("r + Enter"), "{line}");
        assert!(line.contains("newest 2500 ms old"), "{line}");
        // Short-term excursions after the reset do not hide it; they are counted.
        d.on_mode_event(4_000_000_000, &event(Mode::EStop, Mode::Teleoperation, TransitionReason::SurgeonReset));
        d.on_mode_event(
            4_100_000_000,
            &event(Mode::Teleoperation, Mode::ShortTermRecovery, TransitionReason::SwitchTimerExpired),
        );
        d.on_mode_event(
            4_110_000_000,
            &event(Mode::ShortTermRecovery, Mode::Teleoperation, TransitionReason::PacketsResumed),
        );
        let line = d.plain_line(4_200_000_000, true);
        assert!(line.starts_with("teleoperation") && line.contains("e_stop -> teleoperation (SurgeonReset)"), "{line}");
        assert!(line.contains("1 short-term recoveries") && !line.contains("E-STOP"), "{line}");
    }
}
