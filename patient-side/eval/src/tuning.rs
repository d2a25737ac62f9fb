//! Tuning the adaptive timer's `c1`, `γ`, `δ` on recent packet data.
//!
//! How: the packet arrivals of the training trials (under the experiment's network profile,
//! with seeds the test runs never use) are replayed through the [`NetworkMonitor`] once,
//! which gives for every gap between arrivals the monitor's statistics, `t_last`, the last
//! surgeon command and whether the next packet was lost ([`GapRecord`]). A timer's outcome in
//! a gap then follows in closed form: it fires at the first control iteration with
//! `t − t_last ≥ T_switch`, if that comes before the iteration that receives the next packet.
//! The monitor does not depend on the timer, so one replay serves every candidate, and a
//! grid of a few hundred candidates over a fold's training set costs well under a second.
//!
//! The objective is the detection quality the paper tunes for: the highest F1 among the
//! candidates whose false-positive rate is at most `max_fpr` (ties: lower latency); if none
//! meets it, the lowest FPR. The grid includes `γ = 1` (no motion term), so the tuned timer
//! can only match or beat Median+Std and Median (`c1 = 0`) on the training data.
//!
//! The replay is exact for in-order delivery without duplication (the evaluation's
//! profiles); a test checks it against the closed-loop controller.

use serde::Serialize;
use teleop_protocol::pose::BimanualDelta;

use crate::detection::DetectionCounts;
use crate::stream::{Delivery, TrialStream};
use patient_core::monitor::{MonitorConfig, MonitorStats, NetworkMonitor};
use patient_core::timer::{margin_fraction, AdaptiveTimer, AdaptiveTimerConfig, SwitchingTimer};

/// One gap between control iterations that received packets.
#[derive(Clone, Copy, Debug)]
pub struct GapRecord {
    /// The iteration that received `s_last`.
    pub open_tick_ns: u64,
    pub stats: MonitorStats,
    pub last_command: BimanualDelta,
    /// The iteration that receives the next packet; `None` for the last gap (not scored).
    pub next_tick_ns: Option<u64>,
    /// The network lost packet `s_last + 1`.
    pub lost: bool,
}

/// Replays `delivery` through a monitor at the control period `period_ns`.
pub fn gap_records(
    stream: &TrialStream,
    delivery: &Delivery,
    monitor: &MonitorConfig,
    period_ns: u64,
) -> Vec<GapRecord> {
    let mut m = NetworkMonitor::new(monitor.clone());
    let mut out: Vec<GapRecord> = Vec::new();
    let mut i = 0;
    let arr = &delivery.arrivals;
    let mut recv: Vec<(u64, u64)> = Vec::with_capacity(16);
    while i < arr.len() {
        // The first control iteration at or after this arrival takes it.
        let tick_ns = arr[i].0.div_ceil(period_ns) * period_ns;
        recv.clear();
        while i < arr.len() && arr[i].0 <= tick_ns {
            recv.push((arr[i].1, arr[i].0));
            i += 1;
        }
        recv.sort_unstable();
        let before = m.stats().s_last;
        for &(seq, recv_ns) in &recv {
            m.record(recv_ns, seq);
        }
        let stats = m.stats();
        let Some(s_last) = stats.s_last else { continue };
        if before == Some(s_last) {
            continue;
        }
        if let Some(prev) = out.last_mut() {
            prev.next_tick_ns = Some(tick_ns);
        }
        out.push(GapRecord {
            open_tick_ns: tick_ns,
            stats,
            last_command: stream.commands.get(s_last as usize).copied().unwrap_or(BimanualDelta::zero()),
            next_tick_ns: None,
            lost: delivery.is_dropped(s_last + 1),
        });
    }
    out
}

/// First control iteration after `after_ns` at which `t − t_last ≥ threshold_ns`, computed
/// with the controller's own arithmetic.
fn first_tick_at_least(t_last_ns: u64, threshold_ns: f64, after_ns: u64, period_ns: u64) -> u64 {
    let p = period_ns as f64;
    let mut k = (((t_last_ns as f64 + threshold_ns) / p).ceil().max(0.0) as u64).max(after_ns / period_ns + 1);
    while k > after_ns / period_ns + 1 && ((k - 1) * period_ns).saturating_sub(t_last_ns) as f64 >= threshold_ns {
        k -= 1;
    }
    while ((k * period_ns).saturating_sub(t_last_ns) as f64) < threshold_ns {
        k += 1;
    }
    k * period_ns
}

/// Scores one gap whose timer threshold is `t_switch_ns` (see the module docs).
#[allow(clippy::too_many_arguments)]
fn classify(
    c: &mut DetectionCounts,
    open_tick_ns: u64,
    next_tick_ns: u64,
    t_last_ns: u64,
    t_expected_ns: f64,
    t_switch_ns: f64,
    lost: bool,
    period_ns: u64,
) {
    let fire = first_tick_at_least(t_last_ns, t_switch_ns, open_tick_ns, period_ns);
    let trigger = (fire < next_tick_ns).then_some(fire);
    let expected = t_last_ns as f64 + t_expected_ns;
    // Overdue: some iteration after the gap opened and before the next packet is at or past
    // the expected arrival (`now >= t_last + T_expected`, as the closed-loop scorer compares).
    let mut k = (((expected / period_ns as f64).ceil().max(0.0)) as u64).max(open_tick_ns / period_ns + 1);
    while ((k * period_ns) as f64) < expected {
        k += 1;
    }
    c.record(lost, trigger, expected, k * period_ns < next_tick_ns);
}

/// The detection counts `timer` would score on `gaps`.
pub fn score(gaps: &[GapRecord], timer: &dyn SwitchingTimer, period_ns: u64) -> DetectionCounts {
    let mut c = DetectionCounts::default();
    for g in gaps {
        let (Some(next), Some(t_last)) = (g.next_tick_ns, g.stats.t_last_ns) else { continue };
        let t_switch = timer.t_switch_ns(&g.stats, &g.last_command);
        classify(&mut c, g.open_tick_ns, next, t_last, timer.t_expected_ns(&g.stats), t_switch, g.lost, period_ns);
    }
    c
}

/// The candidates of the grid search.
#[derive(Clone, Debug, Serialize)]
pub struct TuningGrid {
    pub c1: Vec<f64>,
    pub gamma: Vec<f64>,
    pub delta: Vec<f64>,
    pub max_fpr: f64,
}

impl Default for TuningGrid {
    fn default() -> Self {
        Self {
            c1: vec![0.0, 0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 24.0],
            gamma: vec![0.1, 0.25, 0.5, 0.75, 1.0],
            delta: vec![0.5, 1.0, 2.0, 4.0, 8.0],
            max_fpr: 0.01,
        }
    }
}

/// The tuned constants and what they scored on the tuning data.
#[derive(Clone, Debug, Serialize)]
pub struct TuningResult {
    pub c1: f64,
    pub gamma: f64,
    pub delta: f64,
    pub candidates: usize,
    pub gaps: usize,
    pub train_fpr: f64,
    pub train_fnr: f64,
    pub train_f1: f64,
    pub train_latency_ms: f64,
    pub train_counts: DetectionCounts,
    pub met_max_fpr: bool,
}

/// One gap reduced to what the adaptive timer's outcome depends on.
struct CompactGap {
    open_tick_ns: u64,
    next_tick_ns: u64,
    t_last_ns: u64,
    median_ns: f64,
    /// The adaptive timer's `T_expected` for this gap.
    t_expected_ns: f64,
    std_ns: f64,
    d: f64,
    lost: bool,
}

/// Grid search over `grid` on the gaps of the tuning trials (see the module docs). The
/// per-gap work that does not depend on the candidate (`d`, `tanh` per `δ`) is done once;
/// `T_switch` is then formed exactly as [`AdaptiveTimer`] forms it, so the counts equal
/// [`score`]'s (a test checks it).
pub fn tune(gaps: &[GapRecord], base: &AdaptiveTimerConfig, grid: &TuningGrid, period_ns: u64) -> TuningResult {
    let expected_of = AdaptiveTimer { cfg: base.clone() };
    let compact: Vec<CompactGap> = gaps
        .iter()
        .filter_map(|g| {
            Some(CompactGap {
                open_tick_ns: g.open_tick_ns,
                next_tick_ns: g.next_tick_ns?,
                t_last_ns: g.stats.t_last_ns?,
                median_ns: g.stats.median_ns,
                t_expected_ns: expected_of.t_expected_ns(&g.stats),
                std_ns: g.stats.std_ns,
                d: base.normalised_motion(&g.last_command),
                lost: g.lost,
            })
        })
        .collect();
    let mut best: Option<(bool, f64, f64, AdaptiveTimerConfig, DetectionCounts)> = None;
    let mut candidates = 0;
    let mut th = vec![0.0; compact.len()];
    for &delta in &grid.delta {
        for (t, g) in th.iter_mut().zip(&compact) {
            *t = (delta * (1.0 - g.d)).tanh();
        }
        for &gamma in &grid.gamma {
            for &c1 in &grid.c1 {
                candidates += 1;
                let mut counts = DetectionCounts::default();
                for (g, t) in compact.iter().zip(&th) {
                    let c2 = margin_fraction(gamma, *t);
                    let t_switch = g.median_ns + c1 * c2 * g.std_ns;
                    classify(
                        &mut counts,
                        g.open_tick_ns,
                        g.next_tick_ns,
                        g.t_last_ns,
                        g.t_expected_ns,
                        t_switch,
                        g.lost,
                        period_ns,
                    );
                }
                let ok = counts.fpr() <= grid.max_fpr;
                // Key: meets the FPR bound, then F1 (or −FPR if not), then −latency.
                let primary = if ok { counts.f1() } else { -counts.fpr() };
                let lat = counts.mean_latency_ms();
                let better = match &best {
                    None => true,
                    Some((bok, bp, blat, ..)) => {
                        (ok && !bok)
                            || (ok == *bok && (primary > *bp + 1e-12 || ((primary - bp).abs() <= 1e-12 && lat < *blat)))
                    }
                };
                if better {
                    best = Some((ok, primary, lat, AdaptiveTimerConfig { c1, gamma, delta, ..base.clone() }, counts));
                }
            }
        }
    }
    let (ok, _, _, cfg, counts) = best.unwrap_or((false, 0.0, 0.0, base.clone(), DetectionCounts::default()));
    TuningResult {
        c1: cfg.c1,
        gamma: cfg.gamma,
        delta: cfg.delta,
        candidates,
        gaps: gaps.len(),
        train_fpr: counts.fpr(),
        train_fnr: counts.fnr(),
        train_f1: counts.f1(),
        train_latency_ms: counts.mean_latency_ms(),
        train_counts: counts,
        met_max_fpr: ok,
    }
}
