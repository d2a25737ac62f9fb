//! Statistics of an impairment run, the same offline (`simulate`) and live (the relay's exit
//! report and its once-a-second Zenoh key).

use std::collections::BTreeMap;

use serde::Serialize;

use teleop_stats::histogram::{LatencyHistogram, Percentiles};

/// Why a packet was not delivered.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum DropCause {
    /// The loss model dropped it.
    Loss,
    /// A total outage.
    Outage,
    /// The relay's release queue was full.
    QueueFull,
    /// Not a valid surgeon command.
    Malformed,
}

/// Counts per cause: every drop has one.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct DropsByCause {
    pub loss: u64,
    pub outage: u64,
    pub queue_full: u64,
    pub malformed: u64,
}

/// What a run measured (JSON keys are part of the CLI's contract).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct StatsReport {
    pub received: u64,
    pub delivered: u64,
    /// Extra copies sent by duplication.
    pub duplicated: u64,
    pub dropped: u64,
    pub drops_by_cause: DropsByCause,
    /// Dropped / received, as a fraction.
    pub loss_rate: f64,
    /// Maximal runs of consecutive dropped packets.
    pub bursts: u64,
    pub mean_burst_length: f64,
    /// Burst length (packets) → count.
    pub burst_length_histogram: BTreeMap<u64, u64>,
    /// Mean run of consecutive delivered packets.
    pub mean_gap_length: f64,
    /// Added delay of delivered packets, milliseconds.
    pub delay_ms: Percentiles,
    /// Packets released before a packet that arrived earlier.
    pub reordered: u64,
    /// Time from one delivered packet's release to the next's, in arrival order (a reordered
    /// packet adds none), milliseconds: what the receiver sees of the stream's cadence.
    pub release_gap_ms: Percentiles,
    /// Releases less than [`BUNCHED_GAP_NS`] after the one before: packets delivered bunched.
    pub released_bunched: u64,
    /// Replay only: packets beyond the end of the trace (delivered at once).
    pub trace_exhausted: u64,
}

/// A release this soon after the one before is bunched (0.1 ms: a twentieth of the 500 Hz
/// period; the real dV-Trainer stream has 21 % of its gaps below it).
pub const BUNCHED_GAP_NS: u64 = 100_000;

/// Accumulates a [`StatsReport`] packet by packet.
#[derive(Clone, Default)]
pub struct StatsAccumulator {
    report: StatsReport,
    delay: LatencyHistogram,
    release_gap: LatencyHistogram,
    last_release_ns: Option<u64>,
    burst_run: u64,
    gap_run: u64,
    gaps: u64,
    gap_packets: u64,
}

impl StatsAccumulator {
    pub fn record_drop(&mut self, cause: DropCause) {
        let r = &mut self.report;
        r.received += 1;
        r.dropped += 1;
        match cause {
            DropCause::Loss => r.drops_by_cause.loss += 1,
            DropCause::Outage => r.drops_by_cause.outage += 1,
            DropCause::QueueFull => r.drops_by_cause.queue_full += 1,
            DropCause::Malformed => r.drops_by_cause.malformed += 1,
        }
        if self.gap_run > 0 {
            self.gaps += 1;
            self.gap_packets += self.gap_run;
            self.gap_run = 0;
        }
        self.burst_run += 1;
    }

    /// A packet delivered with `delay_ns` in `copies`, released at `release_ns`, in arrival
    /// order: one released before a packet that arrived earlier is reordered and adds no
    /// release gap; the others add the gap from the latest release so far.
    pub fn record_delivery(&mut self, delay_ns: u64, copies: u8, release_ns: u64) {
        let r = &mut self.report;
        r.received += 1;
        r.delivered += 1;
        r.duplicated += copies.saturating_sub(1) as u64;
        match self.last_release_ns {
            Some(last) if release_ns < last => r.reordered += 1,
            Some(last) => {
                let gap = release_ns - last;
                self.release_gap.record_ns(gap);
                if gap < BUNCHED_GAP_NS {
                    r.released_bunched += 1;
                }
            }
            None => {}
        }
        self.last_release_ns = Some(self.last_release_ns.map_or(release_ns, |l| l.max(release_ns)));
        self.delay.record_ns(delay_ns);
        self.close_burst();
        self.gap_run += 1;
    }

    /// A packet the pipeline delivered but the relay could not queue.
    pub fn reclassify_as_queue_full(&mut self) {
        let r = &mut self.report;
        r.delivered = r.delivered.saturating_sub(1);
        r.dropped += 1;
        r.drops_by_cause.queue_full += 1;
    }

    /// A byte string that was not a surgeon command (not part of the packet stream).
    pub fn record_malformed(&mut self) {
        self.report.drops_by_cause.malformed += 1;
    }

    pub fn record_trace_exhausted(&mut self) {
        self.report.trace_exhausted += 1;
    }

    fn close_burst(&mut self) {
        if self.burst_run > 0 {
            self.report.bursts += 1;
            *self.report.burst_length_histogram.entry(self.burst_run).or_insert(0) += 1;
            self.burst_run = 0;
        }
    }

    /// The statistics so far (an open burst or gap counts as if it ended now). Reads the
    /// histogram in place: the relay calls this under the lock its packet path needs.
    pub fn report(&self) -> StatsReport {
        let mut r = self.report.clone();
        if self.burst_run > 0 {
            r.bursts += 1;
            *r.burst_length_histogram.entry(self.burst_run).or_insert(0) += 1;
        }
        let (gaps, gap_packets) = if self.gap_run > 0 {
            (self.gaps + 1, self.gap_packets + self.gap_run)
        } else {
            (self.gaps, self.gap_packets)
        };
        let model_drops = r.drops_by_cause.loss + r.drops_by_cause.outage + r.drops_by_cause.queue_full;
        r.loss_rate = if r.received > 0 { r.dropped as f64 / r.received as f64 } else { 0.0 };
        r.mean_burst_length = if r.bursts > 0 { model_drops as f64 / r.bursts as f64 } else { 0.0 };
        r.mean_gap_length = if gaps > 0 { gap_packets as f64 / gaps as f64 } else { 0.0 };
        r.delay_ms = self.delay.percentiles_ms();
        r.release_gap_ms = self.release_gap.percentiles_ms();
        r
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bursts_gaps_and_causes() {
        let mut s = StatsAccumulator::default();
        // D D L L D O O O D + malformed
        s.record_delivery(1_000_000, 1, 10_000_000);
        s.record_delivery(3_000_000, 2, 20_000_000);
        s.record_drop(DropCause::Loss);
        s.record_drop(DropCause::Loss);
        s.record_delivery(2_000_000, 1, 15_000_000); // released before the one at 20 ms
        s.record_drop(DropCause::Outage);
        s.record_drop(DropCause::Outage);
        s.record_drop(DropCause::Outage);
        s.record_delivery(2_000_000, 1, 30_000_000);
        s.record_malformed();
        let r = s.report();
        assert_eq!((r.received, r.delivered, r.dropped, r.duplicated, r.reordered), (9, 4, 5, 1, 1));
        assert_eq!(r.drops_by_cause, DropsByCause { loss: 2, outage: 3, queue_full: 0, malformed: 1 });
        assert_eq!(r.bursts, 2);
        assert_eq!(r.burst_length_histogram.get(&2), Some(&1));
        assert_eq!(r.burst_length_histogram.get(&3), Some(&1));
        assert!((r.mean_burst_length - 2.5).abs() < 1e-12);
        assert!((r.mean_gap_length - 4.0 / 3.0).abs() < 1e-12);
        assert!((r.loss_rate - 5.0 / 9.0).abs() < 1e-12);
        assert!((r.delay_ms.p50 - 2.0).abs() < 0.01, "{:?}", r.delay_ms);
    }

    #[test]
    fn release_gaps_in_arrival_order_and_bunched_releases() {
        let mut s = StatsAccumulator::default();
        for t_us in [0, 2000, 2050, 1000, 6000] {
            s.record_delivery(0, 1, t_us * 1000);
        }
        // Gaps 2, 0.05, (1 ms is released before 2.05 ms: none), 3.95 ms.
        let r = s.report();
        assert_eq!((r.release_gap_ms.count, r.released_bunched), (3, 1));
        assert!((r.release_gap_ms.max - 3.95).abs() < 1e-9, "{:?}", r.release_gap_ms);
    }
}
