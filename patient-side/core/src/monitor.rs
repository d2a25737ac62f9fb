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
//!
//! ## Bunched arrivals
//!
//! Shared media (Wi-Fi, LTE/5G, DOCSIS; `netem::slot`) deliver packets bunched: several
//! within microseconds, then a gap of several periods. Two statistics cope with that:
//!
//! - **The sender's cadence** (`stream_period_ns`): the time between the oldest and the newest
//!   in-sequence arrival of the last `cadence_window_packets` over their sequence distance.
//!   A bunch moves one arrival by at most a slot, so over a window of 250 packets (0.5 s at
//!   500 Hz) the estimate stays within a slot's share of the window, whatever the bunching;
//!   loss and outages divide out as in the samples; the nominal period stands in until the
//!   window spans [`CADENCE_MIN_SPAN_NS`]. Short-term recovery predicts at this
//!   cadence (the controller), so a prediction fills one sequence slot of the sender's.
//! - **Bunched gaps** (`bunched_gap_fraction`): an arrival less than this fraction of the
//!   sender's period after the one before belongs to the same bunch and adds no sample, so
//!   the timers see the gaps between bunches, the time a receiver really waits; 0 keeps every
//!   packet's sample (the paper's statistics).

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

/// The sender's cadence is measured once its window spans this long (the nominal period
/// stands in before): 50 ms holds several slots of the shared media `netem::slot` models
/// (Wi-Fi's up to 10 ms), so the first bunch cannot pass for the cadence.
pub const CADENCE_MIN_SPAN_NS: u64 = 50_000_000;

/// Monitor settings (`[monitor]` in the patient config).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MonitorConfig {
    /// `w_obs^net`: number of inter-arrival samples kept.
    pub window_packets: usize,
    /// Stand-in for `M̂` before any interval is measured, milliseconds.
    pub nominal_period_ms: f64,
    /// In-sequence arrivals over which the sender's cadence is measured (module docs).
    pub cadence_window_packets: usize,
    /// An arrival less than this fraction of the sender's period after the one before is
    /// bunched and adds no sample (module docs); 0: every packet adds one.
    pub bunched_gap_fraction: f64,
}

impl Default for MonitorConfig {
    fn default() -> Self {
        Self { window_packets: 50, nominal_period_ms: 2.0, cadence_window_packets: 250, bunched_gap_fraction: 0.0 }
    }
}

impl MonitorConfig {
    /// The first key out of its range, and why.
    pub fn invalid_key(&self) -> Option<(&'static str, String)> {
        if self.cadence_window_packets < 2 {
            return Some((
                "cadence_window_packets",
                format!("must be at least 2, got {}", self.cadence_window_packets),
            ));
        }
        if !(0.0..1.0).contains(&self.bunched_gap_fraction) {
            return Some(("bunched_gap_fraction", format!("must be in [0, 1), got {}", self.bunched_gap_fraction)));
        }
        None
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
    /// The sender's cadence: the period of its sequence numbers as they arrive, nanoseconds
    /// (module docs; the nominal period until two packets are in its window).
    pub stream_period_ns: f64,
    /// Arrivals that were bunched and added no sample, so far.
    pub bunched: u64,
}

/// Sliding-window inter-arrival statistics.
#[derive(Clone, Debug)]
pub struct NetworkMonitor {
    cfg: MonitorConfig,
    intervals_ns: VecDeque<f64>,
    last: Option<(u64, u64)>,
    /// In-sequence arrivals `(recv_ns, seq)` behind the sender's cadence.
    cadence: VecDeque<(u64, u64)>,
    stream_period_ns: f64,
    bunched: u64,
    stats: MonitorStats,
    scratch: Vec<f64>,
}

impl NetworkMonitor {
    pub fn new(cfg: MonitorConfig) -> Self {
        let cap = cfg.window_packets.max(2);
        let mut m = Self {
            intervals_ns: VecDeque::with_capacity(cap),
            last: None,
            cadence: VecDeque::with_capacity(cfg.cadence_window_packets.max(2)),
            stream_period_ns: cfg.nominal_period_ms * 1e6,
            bunched: 0,
            stats: MonitorStats::default(),
            scratch: Vec::with_capacity(cap),
            cfg,
        };
        m.recompute();
        m
    }

    /// Records the reception of packet `seq` at `recv_ns`.
    pub fn record(&mut self, recv_ns: u64, seq: u64) {
        match self.last {
            Some((t0, s0)) if seq > s0 => {
                let gap_ns = recv_ns.saturating_sub(t0) as f64;
                if gap_ns < self.cfg.bunched_gap_fraction * self.stream_period_ns {
                    self.bunched += 1;
                } else {
                    if self.intervals_ns.len() == self.cfg.window_packets.max(2) {
                        self.intervals_ns.pop_front();
                    }
                    self.intervals_ns.push_back(gap_ns / (seq - s0) as f64);
                }
                self.last = Some((recv_ns, seq));
            }
            Some(_) => return, // older than s_last: reordered, no sample
            None => self.last = Some((recv_ns, seq)),
        }
        self.measure_cadence(recv_ns, seq);
        self.recompute();
    }

    /// The sender's cadence over the window of in-sequence arrivals (module docs).
    fn measure_cadence(&mut self, recv_ns: u64, seq: u64) {
        if self.cadence.len() == self.cfg.cadence_window_packets.max(2) {
            self.cadence.pop_front();
        }
        self.cadence.push_back((recv_ns, seq));
        if let (Some(&(t0, s0)), Some(&(t1, s1))) = (self.cadence.front(), self.cadence.back()) {
            if s1 > s0 && t1 >= t0 + CADENCE_MIN_SPAN_NS {
                self.stream_period_ns = (t1 - t0) as f64 / (s1 - s0) as f64;
            }
        }
    }

    /// Forgets `s_last` / `t_last` (after an E-Stop reset the stream restarts) but keeps the
    /// interval history, which still describes the network.
    pub fn restart_stream(&mut self) {
        self.last = None;
        // A restarted stream numbers afresh; its cadence is measured again (the last
        // estimate stands until then).
        self.cadence.clear();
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
            stream_period_ns: self.stream_period_ns,
            bunched: self.bunched,
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn median_mean_std_of_a_regular_stream() {
        let mut m = NetworkMonitor::new(MonitorConfig { window_packets: 10, ..MonitorConfig::default() });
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
        let mut m = NetworkMonitor::new(MonitorConfig { window_packets: 10, ..MonitorConfig::default() });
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
        let mut m = NetworkMonitor::new(MonitorConfig { window_packets: 9, ..MonitorConfig::default() });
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

    /// A 500 Hz stream through slots: five packets 10 µs apart, then nothing for ~10 ms.
    fn bunched_stream(m: &mut NetworkMonitor, slots: u64) {
        for k in 0..slots {
            for i in 0..5 {
                m.record((k * 10 + 10) * MS + i * 10_000, k * 5 + i);
            }
        }
    }

    #[test]
    fn the_senders_cadence_survives_bunching_that_collapses_the_median() {
        let mut paper = NetworkMonitor::new(MonitorConfig::default());
        bunched_stream(&mut paper, 100);
        let st = paper.stats();
        assert!(st.median_ns < 0.1e6, "the paper's median collapses: {}", st.median_ns);
        assert!((st.stream_period_ns - 2e6).abs() < 0.05e6, "cadence {}", st.stream_period_ns);
        let mut merged = NetworkMonitor::new(MonitorConfig { bunched_gap_fraction: 0.25, ..MonitorConfig::default() });
        bunched_stream(&mut merged, 100);
        let st = merged.stats();
        assert!((st.median_ns - 9.96e6).abs() < 0.05e6, "bunches merged: the gap between them, {}", st.median_ns);
        assert_eq!(st.bunched, 400, "four of five arrivals a slot were bunched");
        assert!((st.stream_period_ns - 2e6).abs() < 0.05e6);
    }

    #[test]
    fn the_cadence_divides_out_loss_and_restarts_with_the_stream() {
        let mut m = NetworkMonitor::new(MonitorConfig { cadence_window_packets: 20, ..MonitorConfig::default() });
        for s in (0..200u64).filter(|s| s % 4 != 1) {
            m.record(s * 3 * MS, s);
        }
        assert!((m.stats().stream_period_ns - 3e6).abs() < 1.0, "{}", m.stats().stream_period_ns);
        m.restart_stream();
        m.record(1000 * MS, 1);
        assert!((m.stats().stream_period_ns - 3e6).abs() < 1.0, "kept until measured again");
        m.record(1005 * MS, 2);
        assert!((m.stats().stream_period_ns - 3e6).abs() < 1.0, "5 ms is too short a span");
        m.record(1100 * MS, 21);
        assert!((m.stats().stream_period_ns - 5e6).abs() < 1.0, "{}", m.stats().stream_period_ns);
        assert_eq!(
            MonitorConfig { bunched_gap_fraction: 1.0, ..Default::default() }.invalid_key().map(|k| k.0),
            Some("bunched_gap_fraction")
        );
    }
}
