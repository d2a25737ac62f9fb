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
//! meets it, the lowest FPR. Every tuned timer is tuned on the same gaps with the same
//! objective: the adaptive timer over `c1, γ, δ` ([`tune_widening`]) and Median + c·σ over
//! `c` ([`tune_median_c_sigma`], the adaptive family at `γ = 1`), so the statistical baseline
//! gets the same chance as the motion-aware timer.
//!
//! When the optimum lies on the edge of the grid, the grid is widened on that side and the
//! search runs again, up to [`MAX_WIDENINGS`] times. A parameter still on an edge afterwards is
//! named in [`TuningResult::edges`] and flagged in the report. The natural bounds (`c1 = 0`,
//! `γ = 1`, `δ = 0`) are not edges.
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
/// with the controller's own arithmetic; `u64::MAX` (never) for a threshold beyond any
/// session (`never_fire`'s infinity).
fn first_tick_at_least(t_last_ns: u64, threshold_ns: f64, after_ns: u64, period_ns: u64) -> u64 {
    if threshold_ns >= 1e18 || threshold_ns.is_nan() {
        return u64::MAX;
    }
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
    /// How many times the grid was widened because the optimum lay on its edge.
    pub widenings: u32,
    /// Parameters still on a widenable edge of the grid (e.g. `c1 = 54 (grid max)`).
    pub edges: Vec<String>,
}

impl TuningResult {
    /// `base`'s constants as they are: nothing was tuned (no training trials), nothing scored.
    pub fn untuned(base: &AdaptiveTimerConfig) -> Self {
        Self {
            c1: base.c1,
            gamma: base.gamma,
            delta: base.delta,
            candidates: 0,
            gaps: 0,
            train_fpr: f64::NAN,
            train_fnr: f64::NAN,
            train_f1: f64::NAN,
            train_latency_ms: f64::NAN,
            train_counts: DetectionCounts::default(),
            met_max_fpr: false,
            widenings: 0,
            edges: Vec::new(),
        }
    }
}

/// Most widenings of the grid per tuning.
pub const MAX_WIDENINGS: u32 = 6;

/// A side of the grid the optimum may lie on.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Edge {
    C1Low,
    C1High,
    GammaLow,
    GammaHigh,
    DeltaLow,
    DeltaHigh,
}

fn min_max(v: &[f64]) -> (f64, f64) {
    v.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| (a.min(*x), b.max(*x)))
}

impl TuningGrid {
    /// The widenable edges `(c1, γ, δ)` lies on. An axis of one value is fixed, not searched.
    fn edges_at(&self, c1: f64, gamma: f64, delta: f64) -> Vec<Edge> {
        let mut out = Vec::new();
        let mut check = |values: &[f64], v: f64, low: (Edge, bool), high: (Edge, bool)| {
            let (lo, hi) = min_max(values);
            if values.len() > 1 && v == lo && low.1 {
                out.push(low.0);
            }
            if values.len() > 1 && v == hi && high.1 {
                out.push(high.0);
            }
        };
        check(&self.c1, c1, (Edge::C1Low, c1 > 0.0), (Edge::C1High, true));
        check(&self.gamma, gamma, (Edge::GammaLow, gamma > 1e-3), (Edge::GammaHigh, gamma < 1.0));
        check(&self.delta, delta, (Edge::DeltaLow, delta > 0.0), (Edge::DeltaHigh, true));
        out
    }

    /// The grid with two more values beyond each edge in `edges`.
    fn widen(&mut self, edges: &[Edge]) {
        for e in edges {
            let (c1, gamma, delta) = (min_max(&self.c1), min_max(&self.gamma), min_max(&self.delta));
            let (axis, new): (&mut Vec<f64>, [f64; 2]) = match e {
                Edge::C1Low => (&mut self.c1, [0.0, c1.0 / 2.0]),
                Edge::C1High => (&mut self.c1, [c1.1 * 1.5, c1.1 * 2.25]),
                Edge::GammaLow => (&mut self.gamma, [gamma.0 / 2.0, gamma.0 / 4.0]),
                Edge::GammaHigh => (&mut self.gamma, [(gamma.1 + 1.0) / 2.0, 1.0]),
                Edge::DeltaLow => (&mut self.delta, [delta.0 / 2.0, 0.0]),
                Edge::DeltaHigh => (&mut self.delta, [delta.1 * 2.0, delta.1 * 4.0]),
            };
            for v in new {
                if !axis.contains(&v) {
                    axis.push(v);
                }
            }
        }
    }
}

/// [`tune`], widening the grid while the optimum lies on its edge (module docs).
pub fn tune_widening(
    gaps: &[GapRecord],
    base: &AdaptiveTimerConfig,
    grid: &TuningGrid,
    period_ns: u64,
) -> TuningResult {
    let mut grid = grid.clone();
    let mut widenings = 0;
    loop {
        let mut r = tune(gaps, base, &grid, period_ns);
        let edges = grid.edges_at(r.c1, r.gamma, r.delta);
        if edges.is_empty() || widenings >= MAX_WIDENINGS {
            r.widenings = widenings;
            r.edges = edges
                .iter()
                .map(|e| match e {
                    Edge::C1Low => format!("c1 = {} (grid min)", r.c1),
                    Edge::C1High => format!("c1 = {} (grid max)", r.c1),
                    Edge::GammaLow => format!("γ = {} (grid min)", r.gamma),
                    Edge::GammaHigh => format!("γ = {} (grid max)", r.gamma),
                    Edge::DeltaLow => format!("δ = {} (grid min)", r.delta),
                    Edge::DeltaHigh => format!("δ = {} (grid max)", r.delta),
                })
                .collect();
            return r;
        }
        grid.widen(&edges);
        widenings += 1;
    }
}

/// Median + c·σ tuned over `c` (the grid's `c1` values) with the same gaps and objective:
/// the adaptive family at `γ = 1`, where `c2 = 1` exactly. The result's `c1` is `c`.
pub fn tune_median_c_sigma(
    gaps: &[GapRecord],
    base: &AdaptiveTimerConfig,
    grid: &TuningGrid,
    period_ns: u64,
) -> TuningResult {
    let grid = TuningGrid { gamma: vec![1.0], delta: vec![0.0], ..grid.clone() };
    tune_widening(gaps, base, &grid, period_ns)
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
        widenings: 0,
        edges: Vec::new(),
    }
}

/// A timer that waits a fixed time: `T_switch = t_switch_ns` whatever the statistics. Not a
/// candidate for the robot; the yardstick of [`constant_wait_curve`].
pub struct ConstantWait {
    pub t_switch_ns: f64,
}

impl SwitchingTimer for ConstantWait {
    fn name(&self) -> &'static str {
        "constant_wait"
    }
    fn t_switch_ns(&self, _: &MonitorStats, _: &BimanualDelta) -> f64 {
        self.t_switch_ns
    }
}

/// The waits of [`constant_wait_curve`], milliseconds: 0.5 ms to 1 s, logarithmic.
pub fn constant_waits_ms() -> Vec<f64> {
    (0..=40).map(|k| 0.5 * 2f64.powf(k as f64 * 11.0 / 40.0)).collect()
}

/// What a timer that fires after a fixed wait scores on `gaps`, for every wait of
/// [`constant_waits_ms`]. A timer sees only the time since the newest packet (and statistics
/// that barely move on a stationary network), so the best of these bounds what an
/// elapsed-time timer can reach on this network: loss gaps are told from late packets only
/// by how long they last.
pub fn constant_wait_curve(gaps: &[GapRecord], period_ns: u64) -> Vec<(f64, DetectionCounts)> {
    constant_waits_ms()
        .into_iter()
        .map(|ms| (ms, score(gaps, &ConstantWait { t_switch_ns: ms * 1e6 }, period_ns)))
        .collect()
}

/// How long each scored gap lasted (from `t_last` to the iteration that took the next
/// packet), milliseconds: `(gaps whose next packet was lost, gaps whose next packet was late)`.
pub fn gap_durations_ms(gaps: &[GapRecord]) -> (Vec<f64>, Vec<f64>) {
    let mut lost = Vec::new();
    let mut late = Vec::new();
    for g in gaps {
        let (Some(next), Some(t_last)) = (g.next_tick_ns, g.stats.t_last_ns) else { continue };
        let ms = next.saturating_sub(t_last) as f64 / 1e6;
        if g.lost {
            lost.push(ms);
        } else {
            late.push(ms);
        }
    }
    (lost, late)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Late packets up to 30 ms after the newest one, losses that last 100 ms; σ̂ = 1 ms.
    fn gaps() -> Vec<GapRecord> {
        const MS: u64 = 1_000_000;
        (0..400u64)
            .map(|i| {
                let t_last = i * 200 * MS;
                let lost = i % 4 == 0;
                let wait_ms = if lost { 100 } else { 2 + (i % 29) };
                GapRecord {
                    open_tick_ns: t_last,
                    stats: MonitorStats {
                        median_ns: 2e6,
                        mean_ns: 2e6,
                        std_ns: 1e6,
                        samples: 32,
                        s_last: Some(i),
                        t_last_ns: Some(t_last),
                        ..MonitorStats::default()
                    },
                    last_command: BimanualDelta::zero(),
                    next_tick_ns: Some(t_last + wait_ms * MS),
                    lost,
                }
            })
            .collect()
    }

    #[test]
    fn an_optimum_on_the_grid_edge_widens_the_grid() {
        let grid = TuningGrid { c1: vec![0.0, 1.0, 2.0], gamma: vec![1.0], delta: vec![0.0], max_fpr: 0.0 };
        let base = AdaptiveTimerConfig::default();
        let narrow = tune(&gaps(), &base, &grid, 1_000_000);
        assert_eq!(narrow.c1, 2.0, "the narrow grid's best is its edge");
        let wide = tune_widening(&gaps(), &base, &grid, 1_000_000);
        assert!(wide.widenings >= 1 && wide.c1 > 28.0, "{wide:?}");
        assert!(wide.edges.is_empty(), "{:?}", wide.edges);
        assert!(wide.train_f1 > 0.99 && wide.train_fpr == 0.0, "{wide:?}");
        // Median + c·σ tunes over the same grid and reaches the same optimum here.
        let c = tune_median_c_sigma(&gaps(), &base, &grid, 1_000_000);
        assert_eq!(c.c1, wide.c1);
    }

    #[test]
    fn fixed_axes_and_natural_bounds_are_not_edges() {
        let grid = TuningGrid { c1: vec![0.0, 4.0], gamma: vec![0.5, 1.0], delta: vec![0.0, 2.0], max_fpr: 0.01 };
        assert!(grid.edges_at(0.0, 1.0, 0.0).is_empty());
        assert_eq!(grid.edges_at(4.0, 0.5, 2.0), vec![Edge::C1High, Edge::GammaLow, Edge::DeltaHigh]);
        let fixed = TuningGrid { gamma: vec![0.3], ..grid };
        assert!(!fixed.edges_at(4.0, 0.3, 0.0).contains(&Edge::GammaLow));
    }

    #[test]
    fn a_constant_wait_sweeps_from_always_to_never() {
        let curve = constant_wait_curve(&gaps(), 1_000_000);
        let (first, last) = (&curve[0].1, &curve[curve.len() - 1].1);
        assert!(first.fpr() > 0.99, "0.5 ms fires in every gap: {first:?}");
        assert_eq!(last.tp + last.fp, 0, "1 s never fires: {last:?}");
        let (lost, late) = gap_durations_ms(&gaps());
        assert_eq!((lost.len(), late.len()), (100, 300));
        assert!(lost.iter().all(|d| *d == 100.0));
    }
}
