//! What `master-console top` shows, as state fed by the session's messages (sans-IO: each
//! `on_*` takes the time it arrived; [`Dashboard::plain_line`] renders a line of it,
//! [`crate::dashboard_tui`] a terminal screen). The subscriber process is its own node and
//! adds nothing to the patient's loop.
//!
//! Shown: the mode, the time in each mode and the last transitions with their reasons;
//! `T_switch` against the time since the last packet (the patient's live status); the
//! feedback's rate and age; the relay's loss rate and burst-length histogram; the round trip
//! the console measures on its own clock ([`crate::round_trip`]; one-way latency would need
//! clock offsets between the hosts, so it is not shown); the executed-vs-commanded tracking
//! error per arm; the recognized MP per arm; and what the operator can do in E-Stop.

use std::collections::{BTreeMap, VecDeque};

use serde_json::Value;
use teleop_protocol::status::{ConsoleStatus, PatientStatus};
use teleop_protocol::wire::{Mode, ModeEvent, RobotFeedback, ARM_COUNT};

/// How long the `T_switch` trace reaches back, ns.
pub const TRACE_NS: u64 = 10_000_000_000;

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

/// One sample of the patient's timers: when it arrived here, `T_switch` and the time since
/// the last packet, ms.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TimerSample {
    pub at_ns: u64,
    pub t_switch_ms: Option<f64>,
    pub since_last_packet_ms: Option<f64>,
}

/// The dashboard's state.
#[derive(Debug, Default)]
pub struct Dashboard {
    mode: Option<Mode>,
    mode_since_ns: u64,
    /// Time in each mode before the current stretch, ns (indexed by `Mode as usize`).
    mode_time_ns: [u64; 4],
    timers: VecDeque<TimerSample>,
    tracking_error_mm: Vec<f64>,
    console: Option<ConsoleStatus>,
    burst_histogram: BTreeMap<u64, u64>,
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
            if let Some(old) = self.mode {
                self.mode_time_ns[old as usize] += now_ns.saturating_sub(self.mode_since_ns);
            }
            self.mode = Some(mode);
            self.mode_since_ns = now_ns;
        }
    }

    /// Seconds in each mode up to `now_ns`, current stretch included.
    pub fn time_in_modes_s(&self, now_ns: u64) -> [(Mode, f64); 4] {
        Mode::ALL.map(|m| {
            let mut ns = self.mode_time_ns[m as usize];
            if self.mode == Some(m) {
                ns += now_ns.saturating_sub(self.mode_since_ns);
            }
            (m, ns as f64 / 1e9)
        })
    }

    /// Seconds in the current mode.
    pub fn in_mode_s(&self, now_ns: u64) -> f64 {
        now_ns.saturating_sub(self.mode_since_ns) as f64 / 1e9
    }

    /// The newest transitions that are not short-term excursions, oldest first.
    pub fn transitions(&self) -> impl Iterator<Item = &Shown> {
        self.transitions.iter()
    }

    pub fn short_term_recoveries(&self) -> u64 {
        self.short_term_excursions / 2
    }

    /// The patient's timers over the last [`TRACE_NS`], oldest first.
    pub fn timers(&self) -> impl Iterator<Item = &TimerSample> {
        self.timers.iter()
    }

    pub fn tracking_error_mm(&self) -> &[f64] {
        &self.tracking_error_mm
    }

    pub fn console(&self) -> Option<&ConsoleStatus> {
        self.console.as_ref()
    }

    /// The relay's burst lengths (packets) → count, since it started.
    pub fn burst_histogram(&self) -> &BTreeMap<u64, u64> {
        &self.burst_histogram
    }

    pub fn relay_loss(&self) -> Option<(f64, f64)> {
        self.relay_loss_rate.zip(self.relay_mean_burst)
    }

    pub fn recognized(&self) -> &[Option<String>; ARM_COUNT] {
        &self.recognized
    }

    /// The feedback messages in the last second, and the age of the newest, ms.
    pub fn feedback_rate(&self, now_ns: u64) -> (usize, Option<f64>) {
        let age_ms = self.feedback_ns.back().map(|t| now_ns.saturating_sub(*t) as f64 / 1e6);
        (self.feedback_ns.len(), age_ms)
    }

    /// The patient's live status (`teleop/<s>/patient/status`).
    pub fn on_patient_status(&mut self, now_ns: u64, s: &PatientStatus) {
        let finite = |v: Option<f64>| v.filter(|x| x.is_finite());
        self.timers.push_back(TimerSample {
            at_ns: now_ns,
            t_switch_ms: finite(s.t_switch_ms),
            since_last_packet_ms: finite(s.since_last_packet_ms),
        });
        while self.timers.front().is_some_and(|t| now_ns.saturating_sub(t.at_ns) > TRACE_NS) {
            self.timers.pop_front();
        }
        self.tracking_error_mm =
            s.tracking_error_mm.iter().copied().filter(|v| v.is_finite()).take(ARM_COUNT).collect();
    }

    /// The console's live status (`teleop/<s>/console/status`).
    pub fn on_console_status(&mut self, s: &ConsoleStatus) {
        self.console = Some(s.clone());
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
        if let Some(h) = v["burst_length_histogram"].as_object() {
            self.burst_histogram = h.iter().filter_map(|(k, n)| Some((k.parse::<u64>().ok()?, n.as_u64()?))).collect();
        }
    }

    /// One line, starting with the mode name (`unknown` before any message).
    pub fn plain_line(&self, now_ns: u64, reset_key: bool) -> String {
        let mode = self.mode.map_or("unknown", |m| m.name());
        let mut line = format!("{mode} for {:.1} s", self.in_mode_s(now_ns));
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
        if let Some(t) = self.timers.back() {
            let ms = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.1} ms"));
            line += &format!(" | T_switch {}, last packet {} ago", ms(t.t_switch_ms), ms(t.since_last_packet_ms));
        }
        if let Some(rtt) = self.console.as_ref().and_then(|c| c.rtt_p50_ms.or(c.rtt_ms)) {
            line += &format!(" | round trip {rtt:.1} ms");
        }
        if !self.tracking_error_mm.is_empty() {
            let e: Vec<String> = self.tracking_error_mm.iter().map(|e| format!("{e:.2}")).collect();
            line += &format!(" | tracking error {} mm", e.join(", "));
        }
        if let Some((l, b)) = self.relay_loss() {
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
        // Time in each mode: teleoperation 1 → 2 s and 4 → 4.1, 4.11 → 4.2; E-Stop 2 → 4 s.
        let t = d.time_in_modes_s(4_200_000_000);
        assert!((t[0].1 - 1.19).abs() < 1e-9 && (t[1].1 - 0.01).abs() < 1e-9 && (t[3].1 - 2.0).abs() < 1e-9, "{t:?}");
    }

    #[test]
    fn the_live_statuses_feed_the_timer_trace_the_round_trip_and_the_histogram() {
        let mut d = Dashboard::default();
        let status = |t, since| PatientStatus {
            mode: "teleoperation".into(),
            t_switch_ms: Some(t),
            since_last_packet_ms: Some(since),
            tracking_error_mm: vec![0.25, f64::NAN],
            reference_m: vec![],
        };
        for i in 0..300u64 {
            d.on_patient_status(i * 50_000_000, &status(12.0, (i % 7) as f64));
        }
        assert_eq!(d.timers().count(), 201, "the last 10 s at 20 Hz");
        assert_eq!(d.tracking_error_mm(), &[0.25], "a NaN is not shown");
        d.on_console_status(&ConsoleStatus { rtt_p50_ms: Some(3.25), ..Default::default() });
        d.on_relay_stats(&serde_json::json!({"loss_rate": 0.05, "mean_burst_length": 2.0,
            "burst_length_histogram": {"1": 10, "3": 4, "x": 1}}));
        assert_eq!(d.burst_histogram().iter().collect::<Vec<_>>(), vec![(&1, &10), (&3, &4)]);
        let line = d.plain_line(15_000_000_000, false);
        assert!(line.contains("T_switch 12.0 ms, last packet 5.0 ms ago"), "{line}");
        assert!(line.contains("round trip 3.2 ms") && line.contains("tracking error 0.25 mm"), "{line}");
    }
}
