//! Round trips measured at the console, on its own clock: a command sent → the first
//! feedback whose `head_seq` echoes it. No clock offsets between the hosts are involved. The
//! figure includes the relay's delay both ways, up to one control tick (1 ms) before the
//! patient executes the command, and up to one feedback period (10 ms at 100 Hz) before the
//! feedback carries it. Only feedback in Teleoperation counts: in recovery the patient's
//! `head_seq` also counts the commands it predicted, which the console never sent then.
//!
//! Sans-IO: the shell hands in send times and feedback with the time they happened.

use teleop_protocol::status::ConsoleStatus;
use teleop_protocol::wire::Mode;
use teleop_stats::histogram::{LatencyHistogram, Percentiles};

/// Sends remembered: at 10 kHz, 0.4 s of them; an echo older than that is not measured.
const REMEMBERED: usize = 4096;

pub struct RoundTrips {
    /// `(seq, sent_ns)` at `seq % REMEMBERED`.
    sent: Vec<(u64, u64)>,
    /// The newest `head_seq` measured: a feedback repeating it is not a new echo.
    last_echo: u64,
    newest_ms: Option<f64>,
    window_ms: Vec<f64>,
    total: LatencyHistogram,
}

impl Default for RoundTrips {
    fn default() -> Self {
        Self {
            sent: vec![(0, 0); REMEMBERED],
            last_echo: 0,
            newest_ms: None,
            window_ms: Vec::new(),
            total: LatencyHistogram::new(),
        }
    }
}

impl RoundTrips {
    pub fn on_sent(&mut self, seq: u64, now_ns: u64) {
        self.sent[(seq % REMEMBERED as u64) as usize] = (seq, now_ns);
    }

    /// A feedback message arrived at `now_ns`: the round trip it closes, if any.
    pub fn on_feedback(&mut self, now_ns: u64, mode: Mode, head_seq: u64) -> Option<f64> {
        if mode != Mode::Teleoperation || head_seq <= self.last_echo {
            return None;
        }
        let (seq, sent_ns) = self.sent[(head_seq % REMEMBERED as u64) as usize];
        if seq != head_seq || sent_ns > now_ns {
            return None;
        }
        self.last_echo = head_seq;
        let rtt_ns = now_ns - sent_ns;
        self.total.record_ns(rtt_ns);
        let ms = rtt_ns as f64 / 1e6;
        self.newest_ms = Some(ms);
        if self.window_ms.len() < 4 * REMEMBERED {
            self.window_ms.push(ms);
        }
        Some(ms)
    }

    /// The status to publish now; starts the next window.
    pub fn status(&mut self, sent: u64) -> ConsoleStatus {
        teleop_stats::quantile::sort(&mut self.window_ms);
        let at = |q: f64| teleop_stats::quantile::of_sorted(&self.window_ms, q);
        let s = ConsoleStatus {
            sent,
            rtt_ms: self.newest_ms,
            rtt_p50_ms: at(0.5),
            rtt_p99_ms: at(0.99),
            rtt_samples: self.total.count(),
        };
        self.window_ms.clear();
        s
    }

    /// Every round trip since the start, for the exit statistics.
    pub fn summary(&self) -> Percentiles {
        self.total.percentiles_ms()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn an_echo_closes_the_round_trip_of_its_command_once() {
        let mut r = RoundTrips::default();
        for seq in 1..=10 {
            r.on_sent(seq, seq * 2 * MS);
        }
        // Feedback at 25 ms echoing seq 8 (sent at 16 ms): 9 ms.
        assert_eq!(r.on_feedback(25 * MS, Mode::Teleoperation, 8), Some(9.0));
        assert_eq!(r.on_feedback(35 * MS, Mode::Teleoperation, 8), None, "the same echo again");
        assert_eq!(r.on_feedback(36 * MS, Mode::ShortTermRecovery, 10), None, "head_seq counts predictions");
        assert_eq!(r.on_feedback(36 * MS, Mode::Teleoperation, 10), Some(16.0));
        // p50 of two is the upper one (teleop_stats::quantile).
        let s = r.status(10);
        assert_eq!((s.rtt_ms, s.rtt_p50_ms, s.rtt_p99_ms, s.rtt_samples), (Some(16.0), Some(16.0), Some(16.0), 2));
        assert_eq!(r.status(10).rtt_p50_ms, None, "a new window");
        assert_eq!(r.summary().count, 2);
    }

    #[test]
    fn an_echo_of_a_command_not_remembered_is_not_measured() {
        let mut r = RoundTrips::default();
        r.on_sent(1, MS);
        r.on_sent(1 + REMEMBERED as u64, 2 * MS);
        assert_eq!(r.on_feedback(3 * MS, Mode::Teleoperation, 1), None, "overwritten by a later send");
        assert_eq!(r.on_feedback(3 * MS, Mode::Teleoperation, 77), None, "never sent");
    }
}
