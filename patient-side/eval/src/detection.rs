//! Loss-detection scoring of a switching timer (§IV-E2), per *gap*.
//!
//! A gap is the time between two control iterations that receive packets: it opens when a
//! packet raises `s_last` and closes when the next one does. Its ground truth is whether the
//! network lost packet `s_last + 1`; its outcome is whether the timer fired (Teleoperation →
//! Short-Term Recovery) inside it. With `t_exp = t_last + T_expected` the expected arrival
//! of the missing packet:
//!
//! | packet `s_last + 1` | timer fired in the gap | counted as |
//! |---------------------|------------------------|-----------------------------------------|
//! | lost                | yes                    | TP, latency = trigger − `t_exp`          |
//! | lost                | no, and some iteration after the gap opened passed `t_exp` | FN |
//! | lost                | no, and the next packet came before any iteration passed `t_exp` | masked (not scored) |
//! | not lost (late)     | yes                    | FP                                       |
//! | not lost            | no                     | TN                                       |
//!
//! This is the paper's definition made countable: a TP is "a trigger after at least one
//! packet has been lost, with no newer packets having arrived"; an FP "a trigger when no
//! packets were lost"; an FN a loss past its expected arrival that the timer did not catch.
//! FPR = FP / (FP + TN) over gaps without loss, FNR = FN / (TP + FN), F1 = 2TP / (2TP + FP +
//! FN). Only gaps that open in Teleoperation are scored, and the gap still open when a trial
//! ends is not (the end of a stream is not a loss).
//!
//! [`ClosedLoopScorer`] watches the real controller iteration by iteration; the tuning replay
//! ([`crate::tuning`]) computes the same outcome analytically, and a test checks they agree.
//!
//! ## The paper's count, per control cycle
//!
//! The paper (§IV-E2) counts FN per *control cycle*: "a control cycle where at least one
//! packet has been lost since its expected arrival time (`t_last + T_expected`), but the timer
//! has not yet triggered", while TP and FP are per trigger. [`CycleCounts`] keeps that count
//! beside ours, over the same scored gaps: per cycle of a gap before its trigger, an FN when
//! packet `s_last + 1` is lost and overdue, else a TN (the paper names no TN; this is the
//! per-cycle complement its FPR needs). Its rates therefore scale with the loop rate: at
//! 1 kHz a 100 ms miss is 100 FNs where ours counts one, which is why the F1 goal is set on
//! the per-gap count.

use serde::Serialize;

/// Counts of one or more runs.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct DetectionCounts {
    pub tp: u64,
    pub fp: u64,
    #[serde(rename = "fn")]
    pub fn_: u64,
    pub tn: u64,
    /// Losses the next packet overtook before they were due.
    pub masked: u64,
    pub latency_sum_ms: f64,
}

impl DetectionCounts {
    pub fn merge(&mut self, o: &DetectionCounts) {
        self.tp += o.tp;
        self.fp += o.fp;
        self.fn_ += o.fn_;
        self.tn += o.tn;
        self.masked += o.masked;
        self.latency_sum_ms += o.latency_sum_ms;
    }

    pub(crate) fn ratio(a: u64, b: u64) -> f64 {
        if b == 0 {
            0.0
        } else {
            a as f64 / b as f64
        }
    }

    pub fn fpr(&self) -> f64 {
        Self::ratio(self.fp, self.fp + self.tn)
    }

    pub fn fnr(&self) -> f64 {
        Self::ratio(self.fn_, self.tp + self.fn_)
    }

    pub fn f1(&self) -> f64 {
        Self::ratio(2 * self.tp, 2 * self.tp + self.fp + self.fn_)
    }

    /// Mean detection latency of the true positives, milliseconds.
    pub fn mean_latency_ms(&self) -> f64 {
        if self.tp == 0 {
            0.0
        } else {
            self.latency_sum_ms / self.tp as f64
        }
    }

    /// Classifies one closed gap (see the module docs).
    pub fn record(&mut self, lost: bool, trigger_ns: Option<u64>, expected_ns: f64, overdue_seen: bool) {
        match (lost, trigger_ns) {
            (true, Some(t)) => {
                self.tp += 1;
                self.latency_sum_ms += (t as f64 - expected_ns) / 1e6;
            }
            (true, None) if overdue_seen => self.fn_ += 1,
            (true, None) => self.masked += 1,
            (false, Some(_)) => self.fp += 1,
            (false, None) => self.tn += 1,
        }
    }
}

/// The paper's per-cycle FN and TN (module docs); TP and FP are [`DetectionCounts`]'.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct CycleCounts {
    pub fn_cycles: u64,
    pub tn_cycles: u64,
}

impl CycleCounts {
    pub fn merge(&mut self, o: &CycleCounts) {
        self.fn_cycles += o.fn_cycles;
        self.tn_cycles += o.tn_cycles;
    }

    /// FP / (FP + per-cycle TN).
    pub fn fpr(&self, d: &DetectionCounts) -> f64 {
        DetectionCounts::ratio(d.fp, d.fp + self.tn_cycles)
    }

    /// Per-cycle FN / (TP + per-cycle FN).
    pub fn fnr(&self, d: &DetectionCounts) -> f64 {
        DetectionCounts::ratio(self.fn_cycles, d.tp + self.fn_cycles)
    }

    pub fn f1(&self, d: &DetectionCounts) -> f64 {
        DetectionCounts::ratio(2 * d.tp, 2 * d.tp + d.fp + self.fn_cycles)
    }
}

#[derive(Clone, Copy, Debug)]
struct OpenGap {
    s_last: u64,
    lost: bool,
    expected_ns: f64,
    trigger_ns: Option<u64>,
    overdue_seen: bool,
    scored: bool,
    cycles: CycleCounts,
}

/// Scores the controller's triggers iteration by iteration.
#[derive(Clone, Debug, Default)]
pub struct ClosedLoopScorer {
    gap: Option<OpenGap>,
    pub counts: DetectionCounts,
    pub cycles: CycleCounts,
}

/// What the scorer needs to know about one control iteration, after the controller's step.
#[derive(Clone, Copy, Debug)]
pub struct IterationView {
    pub now_ns: u64,
    /// The monitor's `s_last` and `t_last`.
    pub s_last: Option<u64>,
    pub t_last_ns: Option<u64>,
    /// `T_expected(k)` after this iteration's packets, nanoseconds.
    pub t_expected_ns: f64,
    /// The switching timer fired in this iteration.
    pub triggered: bool,
    /// The controller is in Teleoperation after this iteration.
    pub in_teleoperation: bool,
}

impl ClosedLoopScorer {
    pub fn observe(&mut self, it: &IterationView, is_lost: impl Fn(u64) -> bool) {
        let (Some(s_last), Some(t_last)) = (it.s_last, it.t_last_ns) else {
            return;
        };
        if self.gap.is_none_or(|g| g.s_last != s_last) {
            if let Some(g) = self.gap.take() {
                if g.scored {
                    self.counts.record(g.lost, g.trigger_ns, g.expected_ns, g.overdue_seen);
                    self.cycles.merge(&g.cycles);
                }
            }
            // The gap opens at the iteration that received `s_last`: nothing can fire here.
            self.gap = Some(OpenGap {
                s_last,
                lost: is_lost(s_last + 1),
                expected_ns: t_last as f64 + it.t_expected_ns,
                trigger_ns: None,
                overdue_seen: false,
                scored: it.in_teleoperation,
                cycles: CycleCounts { tn_cycles: 1, fn_cycles: 0 },
            });
            return;
        }
        if let Some(g) = self.gap.as_mut() {
            let overdue = it.now_ns as f64 >= g.expected_ns;
            if g.trigger_ns.is_none() && !it.triggered {
                if g.lost && overdue {
                    g.cycles.fn_cycles += 1;
                } else {
                    g.cycles.tn_cycles += 1;
                }
            }
            if it.triggered && g.trigger_ns.is_none() {
                g.trigger_ns = Some(it.now_ns);
            }
            if overdue {
                g.overdue_seen = true;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rates_follow_their_definitions() {
        let mut c = DetectionCounts::default();
        for _ in 0..8 {
            c.record(true, Some(12_000_000), 10e6, true); // TP, 2 ms late
        }
        c.record(true, None, 10e6, true); // FN
        c.record(true, None, 10e6, false); // masked
        c.record(false, Some(1), 10e6, true); // FP
        for _ in 0..99 {
            c.record(false, None, 10e6, true); // TN
        }
        assert_eq!((c.tp, c.fn_, c.masked, c.fp, c.tn), (8, 1, 1, 1, 99));
        assert!((c.fpr() - 0.01).abs() < 1e-12);
        assert!((c.fnr() - 1.0 / 9.0).abs() < 1e-12);
        assert!((c.f1() - 16.0 / 18.0).abs() < 1e-12);
        assert!((c.mean_latency_ms() - 2.0).abs() < 1e-9);
    }

    #[test]
    fn closed_loop_scorer_classifies_gaps() {
        const MS: u64 = 1_000_000;
        let mut s = ClosedLoopScorer::default();
        let lost = |seq: u64| seq == 2;
        let view = |now_ms: u64, s_last: u64, t_last_ms: u64, triggered: bool| IterationView {
            now_ns: now_ms * MS,
            s_last: Some(s_last),
            t_last_ns: Some(t_last_ms * MS),
            t_expected_ns: 2e6,
            triggered,
            in_teleoperation: true,
        };
        s.observe(&view(0, 0, 0, false), lost);
        s.observe(&view(1, 0, 0, false), lost);
        s.observe(&view(2, 1, 2, false), lost); // closes gap 0: TN
        s.observe(&view(3, 1, 2, false), lost);
        s.observe(&view(4, 1, 2, false), lost); // 2 was due at 4 ms
        s.observe(&view(5, 1, 2, true), lost); // fired 1 ms after it was due
        s.observe(&view(6, 3, 6, false), lost); // closes gap 1: TP
        s.observe(&view(7, 3, 6, true), lost); // 4 is not lost: FP when gap closes
        s.observe(&view(8, 4, 8, false), lost);
        assert_eq!((s.counts.tp, s.counts.fp, s.counts.tn, s.counts.fn_), (1, 1, 1, 0));
        assert!((s.counts.mean_latency_ms() - 1.0).abs() < 1e-9);
        // Per cycle: gap 0 (0–1 ms) two TN; gap 1: 2, 3 ms TN, 4 ms overdue FN, 5 ms fires;
        // gap 2: 6 ms TN, 7 ms fires.
        assert_eq!(s.cycles, CycleCounts { fn_cycles: 1, tn_cycles: 5 });
        assert!((s.cycles.f1(&s.counts) - 2.0 / 4.0).abs() < 1e-12);
    }
}
