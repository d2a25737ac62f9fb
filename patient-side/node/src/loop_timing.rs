//! How well a periodic loop keeps its schedule, measured the way `cyclictest` measures a
//! timer thread, so the two can be set side by side on one machine (BENCHMARKS.md, "Soak"):
//!
//! - the **wake-up latency** of every iteration: when the thread ran minus when it was
//!   scheduled to (percentiles, µs);
//! - the **deadline misses**: iterations that started a whole period or more late, so their
//!   slot was lost (the loop does not catch up in a burst; it restarts its schedule).

use serde_json::{json, Value};
use teleop_stats::histogram::LatencyHistogram;

/// One loop's schedule keeping (owned by the loop's thread; summarised at the end).
pub struct LoopTiming {
    period_ns: u64,
    wake_latency: LatencyHistogram,
    deadline_misses: u64,
}

impl LoopTiming {
    pub fn new(period_ns: u64) -> Self {
        Self { period_ns, wake_latency: LatencyHistogram::new(), deadline_misses: 0 }
    }

    /// The iteration scheduled for `scheduled_ns` started at `woke_ns` (same clock).
    pub fn woke(&mut self, scheduled_ns: u64, woke_ns: u64) {
        let late_ns = woke_ns.saturating_sub(scheduled_ns);
        self.wake_latency.record_ns(late_ns);
        if late_ns >= self.period_ns {
            self.deadline_misses += 1;
        }
    }

    /// `{period_us, iterations, deadline_misses, wake_latency_us: {p50, p90, p99, max, mean}}`.
    pub fn summary(&self) -> Value {
        let p = self.wake_latency.percentiles_us();
        json!({
            "period_us": self.period_ns as f64 / 1e3,
            "iterations": p.count,
            "deadline_misses": self.deadline_misses,
            "wake_latency_us": {"p50": p.p50, "p90": p.p90, "p99": p.p99, "max": p.max, "mean": p.mean},
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_wake_a_period_late_is_a_deadline_miss() {
        let mut t = LoopTiming::new(1_000_000);
        t.woke(1_000_000, 1_050_000); // 50 µs late
        t.woke(2_000_000, 2_999_999); // just inside its period
        t.woke(3_000_000, 4_000_000); // a whole period late: the slot is lost
        t.woke(5_000_000, 4_900_000); // early (a coarse clock): 0 late
        let s = t.summary();
        assert_eq!(s["iterations"], 4);
        assert_eq!(s["deadline_misses"], 1);
        assert_eq!(s["wake_latency_us"]["max"], 1000.0);
        assert_eq!(s["period_us"], 1000.0);
    }
}
