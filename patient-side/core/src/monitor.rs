//! The network monitor (§III-A): reception times of the last `w_obs^net` packets, the
//! median `M̂(k)`, mean `Ê(k)` and standard deviation `σ̂(k)` of their inter-arrival times,
//! and `s_last` / `t_last`.
//!
//! ## Window adjustment after loss and reordering
//!
//! An inter-arrival sample is the time between two received packets divided by their sequence
//! distance: `(t_j − t_i) / (s_j − s_i)` for `s_j > s_i`. A gap of `n` lost (or predicted)
//! packets therefore contributes the per-packet interval rather than one interval `n + 1`
//! times too long, so bursts of loss do not inflate `T_expected` and mask the next burst.
//! A packet older than `s_last` (reordered) adds no sample and does not move `s_last`.
//!
//! Default window: 50 packets (100 ms at 500 Hz): long enough for a stable median and
//! spread, short enough to follow a change of network conditions within a fraction of a
//! second. Until the first interval is measured, the nominal period stands in for `M̂`.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

/// Monitor settings (`[monitor]` in the patient config).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MonitorConfig {
    /// `w_obs^net`: number of inter-arrival samples kept.
    pub window_packets: usize,
    /// Stand-in for `M̂` before any interval is measured, milliseconds.
    pub nominal_period_ms: f64,
}

impl Default for MonitorConfig {
    fn default() -> Self {
        Self { window_packets: 50, nominal_period_ms: 2.0 }
    }
}

/// What the monitor reports to the controller at iteration `k`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct MonitorStats {
    pub median_ns: f64,
    pub mean_ns: f64,
    pub std_ns: f64,
    /// Number of inter-arrival samples behind the statistics.
    pub samples: usize,
    /// `s_last`, if any packet arrived.
    pub s_last: Option<u64>,
    /// `t_{p, s_last}`, nanoseconds.
    pub t_last_ns: Option<u64>,
}

/// Sliding-window inter-arrival statistics.
#[derive(Clone, Debug)]
pub struct NetworkMonitor {
    cfg: MonitorConfig,
    intervals_ns: VecDeque<f64>,
    last: Option<(u64, u64)>,
    stats: MonitorStats,
    scratch: Vec<f64>,
}

impl NetworkMonitor {
    pub fn new(cfg: MonitorConfig) -> Self {
        let cap = cfg.window_packets.max(2);
        let mut m = Self {
            cfg,
            intervals_ns: VecDeque::with_capacity(cap),
            last: None,
            stats: MonitorStats::default(),
            scratch: Vec::with_capacity(cap),
        };
        m.recompute();
        m
    }

    /// Records the reception of packet `seq` at `recv_ns`.
    pub fn record(&mut self, recv_ns: u64, seq: u64) {
        match self.last {
            Some((t0, s0)) if seq > s0 => {
                let dt = recv_ns.saturating_sub(t0) as f64 / (seq - s0) as f64;
                if self.intervals_ns.len() == self.cfg.window_packets.max(2) {
                    self.intervals_ns.pop_front();
                }
                self.intervals_ns.push_back(dt);
                self.last = Some((recv_ns, seq));
            }
            Some(_) => return, // older than s_last: reordered, no sample
            None => self.last = Some((recv_ns, seq)),
        }
        self.recompute();
    }

    /// Forgets `s_last` / `t_last` (after an E-Stop reset the stream restarts) but keeps the
    /// interval history, which still describes the network.
    pub fn restart_stream(&mut self) {
        self.last = None;
        self.stats.s_last = None;
        self.stats.t_last_ns = None;
    }

    pub fn stats(&self) -> MonitorStats {
        self.stats
    }

    fn recompute(&mut self) {
        let n = self.intervals_ns.len();
        let (median, mean, std) = if n == 0 {
            (self.cfg.nominal_period_ms * 1e6, self.cfg.nominal_period_ms * 1e6, 0.0)
        } else {
            self.scratch.clear();
            self.scratch.extend(self.intervals_ns.iter().copied());
            self.scratch.sort_by(|a, b| a.total_cmp(b));
            let median =
                if n % 2 == 1 { self.scratch[n / 2] } else { 0.5 * (self.scratch[n / 2 - 1] + self.scratch[n / 2]) };
            let mean = self.scratch.iter().sum::<f64>() / n as f64;
            let var = self.scratch.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n as f64;
            (median, mean, var.sqrt())
        };
        self.stats = MonitorStats {
            median_ns: median,
            mean_ns: mean,
            std_ns: std,
            samples: n,
            s_last: self.last.map(|l| l.1),
            t_last_ns: self.last.map(|l| l.0),
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn median_mean_std_of_a_regular_stream() {
        let mut m = NetworkMonitor::new(MonitorConfig { window_packets: 10, nominal_period_ms: 2.0 });
        assert_eq!(m.stats().median_ns, 2e6, "nominal before data");
        for s in 0..20u64 {
            m.record(s * 2 * MS, s);
        }
        let st = m.stats();
        assert_eq!(st.samples, 10);
        assert!((st.median_ns - 2e6).abs() < 1.0);
        assert!(st.std_ns < 1.0);
        assert_eq!(st.s_last, Some(19));
        assert_eq!(st.t_last_ns, Some(38 * MS));
    }

    #[test]
    fn gaps_are_normalised_by_sequence_distance() {
        let mut m = NetworkMonitor::new(MonitorConfig { window_packets: 10, nominal_period_ms: 2.0 });
        m.record(0, 0);
        m.record(2 * MS, 1);
        m.record(12 * MS, 6); // packets 2..5 lost: 10 ms over 5 steps = 2 ms per packet
        let st = m.stats();
        assert_eq!(st.samples, 2);
        assert!((st.median_ns - 2e6).abs() < 1.0, "{}", st.median_ns);
        assert!(st.std_ns < 1.0);
    }

    #[test]
    fn reordered_packets_add_no_sample_and_keep_s_last() {
        let mut m = NetworkMonitor::new(MonitorConfig::default());
        m.record(0, 0);
        m.record(4 * MS, 2);
        m.record(5 * MS, 1); // late
        let st = m.stats();
        assert_eq!(st.samples, 1);
        assert_eq!(st.s_last, Some(2));
        assert_eq!(st.t_last_ns, Some(4 * MS));
    }

    #[test]
    fn jitter_shows_in_std_and_median_is_robust() {
        let mut m = NetworkMonitor::new(MonitorConfig { window_packets: 9, nominal_period_ms: 2.0 });
        let mut t = 0;
        m.record(t, 0);
        for (i, dt) in [2, 2, 2, 2, 2, 2, 2, 2, 20].iter().enumerate() {
            t += dt * MS;
            m.record(t, i as u64 + 1);
        }
        let st = m.stats();
        assert!((st.median_ns - 2e6).abs() < 1.0);
        assert!(st.mean_ns > 3e6);
        assert!(st.std_ns > 5e6);
    }
}
