//! Switching timers (§III-B3, §IV-C1): when has a packet been missing long enough to switch
//! from Teleoperation to Short-Term Recovery? All timers use `T_expected(k) = M̂(k)` for the
//! interval between predictions; they differ in `T_switch(k)`.
//!
//! - Mean: `T_switch = Ê(k)`;
//! - Median: `T_switch = M̂(k)`;
//! - Median+Std: `T_switch = M̂(k) + σ̂(k)` (the live node's default);
//! - Median + c·σ: `T_switch = M̂(k) + c·σ̂(k)`, Median+Std with its margin as a constant, so
//!   that tuning it gives the strongest statistical baseline the adaptive timer must beat;
//! - Never fire: `T_switch = ∞`, a baseline: a gap is never predicted through while it lasts;
//!   the next packet's out-of-order fill (`controller`) is the only recovery;
//! - Adaptive (§III-B3): `T_switch = M̂(k) + c1·c2(ũ_{k−1})·σ̂(k)` with
//!   `c2 = γ + (1 − γ)·tanh(δ(1 − d_{k−1}))`, where `d_{k−1}` is the largest normalised axis
//!   of the last surgeon command: the bigger the last motion, the smaller the margin and the
//!   sooner a loss is declared, because losing a large motion costs more path error.
//!
//! ## The adaptive timer's inputs
//!
//! - `ũ_{k−1}` is the last *surgeon packet* executed, not the 1 kHz consolidated command: at
//!   500 Hz every other iteration executes nothing, which would make `d` flicker to 0.
//! - The axes are those of [`ArmDelta::axes`](teleop_protocol::pose::ArmDelta::axes): Δp, the
//!   rotation vector of Δq and Δg. The paper's raw quaternion has `w ≈ 1` for every command,
//!   which would pin `d` at 1. `d` is the maximum over both arms, clamped to [0, 1] so that a
//!   motion larger than any in the training set gives `c2 = γ` rather than a negative margin.
//! - `c1`, `γ`, `δ` and the axis maxima are configuration; `patient-side eval` tunes the
//!   first three per fold on training data (see `eval::tuning`) and computes the maxima from
//!   the training trials.
//!
//! ## Margin floor
//!
//! The controller observes arrivals only at its iterations (1 ms at 1 kHz). With a 500 Hz
//! stream on a quiet link σ̂ is tens of microseconds, so any timer with a margin below one
//! control period turns sub-period jitter into false triggers. The registry (`patient-stack`)
//! therefore wraps every timer in [`MinMargin`]: `T_switch ≥ M̂ + min_margin`. The default floor is one control
//! period; `min_margin_ms = 0` gives the paper's timers exactly (as in virtual-time
//! evaluation, where arrivals are not quantised).

use serde::{Deserialize, Serialize};
use teleop_protocol::pose::{BimanualDelta, COMMAND_AXES};
use teleop_protocol::wire::ARM_COUNT;

use crate::monitor::MonitorStats;

/// `[timer.adaptive]`: the adaptive timer's constants.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdaptiveTimerConfig {
    /// Scale of the margin in standard deviations, `c1 ≥ 0`.
    pub c1: f64,
    /// Smallest margin fraction, for the largest motions: `0 < γ ≤ 1` (1: no motion term).
    pub gamma: f64,
    /// Steepness of the margin's fall with the motion size, `δ ≥ 0`.
    pub delta: f64,
    /// `|ũ^i|_max` per arm (PSM1, PSM2) and axis (Δp x y z in m, rotation vector x y z in rad,
    /// Δg in rad, per packet at the console rate), from a training set.
    pub axis_maxima: [[f64; COMMAND_AXES]; ARM_COUNT],
}

impl Default for AdaptiveTimerConfig {
    fn default() -> Self {
        Self { c1: 1.5, gamma: 0.3, delta: 3.0, axis_maxima: DEFAULT_AXIS_MAXIMA }
    }
}

/// Axis maxima of the default synthetic data set (8 subjects × 6 trials, seed 1) streamed
/// at 500 Hz (`Dataset::command_axis_maxima`), rounded up. That data set rotates the tool
/// about z only, so the x and y rotation maxima repeat z's. `patient-side eval` computes a
/// data set's own maxima per fold.
pub const DEFAULT_AXIS_MAXIMA: [[f64; COMMAND_AXES]; ARM_COUNT] = [
    [1.33e-4, 1.43e-4, 2.50e-4, 2.54e-3, 2.54e-3, 2.54e-3, 1.48e-2],
    [2.13e-4, 7.8e-5, 2.04e-4, 1.38e-3, 1.38e-3, 1.38e-3, 1.13e-2],
];

/// `c2 = γ + (1 − γ)·tanh_term`, with `tanh_term = tanh(δ(1 − d))`. One definition for the
/// timer and the tuning grid (which precomputes `tanh_term` per `δ`).
pub fn margin_fraction(gamma: f64, tanh_term: f64) -> f64 {
    gamma + (1.0 - gamma) * tanh_term
}

impl AdaptiveTimerConfig {
    /// `d_{k−1}`: the largest normalised axis of `u` over both arms, clamped to [0, 1].
    pub fn normalised_motion(&self, u: &BimanualDelta) -> f64 {
        let mut d: f64 = 0.0;
        for (arm, max) in u.arms.iter().zip(&self.axis_maxima) {
            for (v, m) in arm.axes().iter().zip(max) {
                if *m > 0.0 {
                    d = d.max(v.abs() / m);
                }
            }
        }
        if d.is_finite() {
            d.min(1.0)
        } else {
            1.0
        }
    }

    /// `c2(ũ_{k−1}) = γ + (1 − γ)·tanh(δ(1 − d_{k−1}))`, in [γ, 1).
    pub fn c2(&self, u: &BimanualDelta) -> f64 {
        margin_fraction(self.gamma, (self.delta * (1.0 - self.normalised_motion(u))).tanh())
    }

    /// Checks the constants; returns the key and rule broken.
    // Negated comparisons are deliberate: a NaN must fail.
    #[allow(clippy::neg_cmp_op_on_partial_ord)]
    pub fn validate(&self) -> Result<(), (&'static str, &'static str)> {
        if !(self.c1 >= 0.0 && self.c1.is_finite()) {
            return Err(("timer.adaptive.c1", "must be ≥ 0"));
        }
        if !(self.gamma > 0.0 && self.gamma <= 1.0) {
            return Err(("timer.adaptive.gamma", "must be in (0, 1]"));
        }
        if !(self.delta >= 0.0 && self.delta.is_finite()) {
            return Err(("timer.adaptive.delta", "must be ≥ 0"));
        }
        if !self.axis_maxima.iter().flatten().all(|m| *m >= 0.0 && m.is_finite()) {
            return Err(("timer.adaptive.axis_maxima", "must all be finite and ≥ 0"));
        }
        Ok(())
    }
}

/// A switching timer.
pub trait SwitchingTimer: Send {
    fn name(&self) -> &'static str;
    /// `T_switch(k)` in nanoseconds, given the monitor's statistics and the last surgeon
    /// command executed, `ũ_{k−1}`.
    fn t_switch_ns(&self, stats: &MonitorStats, last_command: &BimanualDelta) -> f64;
    /// `T_expected(k)`: the interval between predictions in short-term recovery.
    fn t_expected_ns(&self, stats: &MonitorStats) -> f64 {
        stats.median_ns
    }
}

pub struct MeanTimer;
pub struct MedianTimer;
pub struct MedianStdTimer;
/// `T_switch = M̂ + c·σ̂`, `c ≥ 0`.
pub struct MedianCSigmaTimer {
    pub c: f64,
}
/// `T_switch = ∞`.
pub struct NeverFire;

impl SwitchingTimer for MedianCSigmaTimer {
    fn name(&self) -> &'static str {
        "median_c_sigma"
    }
    fn t_switch_ns(&self, s: &MonitorStats, _: &BimanualDelta) -> f64 {
        s.median_ns + self.c * s.std_ns
    }
}

impl SwitchingTimer for NeverFire {
    fn name(&self) -> &'static str {
        "never_fire"
    }
    fn t_switch_ns(&self, _: &MonitorStats, _: &BimanualDelta) -> f64 {
        f64::INFINITY
    }
}

impl SwitchingTimer for MeanTimer {
    fn name(&self) -> &'static str {
        "mean"
    }
    fn t_switch_ns(&self, s: &MonitorStats, _: &BimanualDelta) -> f64 {
        s.mean_ns
    }
}

impl SwitchingTimer for MedianTimer {
    fn name(&self) -> &'static str {
        "median"
    }
    fn t_switch_ns(&self, s: &MonitorStats, _: &BimanualDelta) -> f64 {
        s.median_ns
    }
}

impl SwitchingTimer for MedianStdTimer {
    fn name(&self) -> &'static str {
        "median_std"
    }
    fn t_switch_ns(&self, s: &MonitorStats, _: &BimanualDelta) -> f64 {
        s.median_ns + s.std_ns
    }
}

/// The adaptive timer (module docs).
pub struct AdaptiveTimer {
    pub cfg: AdaptiveTimerConfig,
}

impl SwitchingTimer for AdaptiveTimer {
    fn name(&self) -> &'static str {
        "adaptive"
    }
    fn t_switch_ns(&self, s: &MonitorStats, last_command: &BimanualDelta) -> f64 {
        s.median_ns + self.cfg.c1 * self.cfg.c2(last_command) * s.std_ns
    }
}

/// Any timer with `T_switch` raised to at least `M̂ + min_margin_ns`.
pub struct MinMargin {
    inner: Box<dyn SwitchingTimer>,
    min_margin_ns: f64,
}

impl SwitchingTimer for MinMargin {
    fn name(&self) -> &'static str {
        self.inner.name()
    }
    fn t_switch_ns(&self, s: &MonitorStats, last_command: &BimanualDelta) -> f64 {
        self.inner.t_switch_ns(s, last_command).max(s.median_ns + self.min_margin_ns)
    }
    fn t_expected_ns(&self, s: &MonitorStats) -> f64 {
        self.inner.t_expected_ns(s)
    }
}

impl MinMargin {
    /// `inner` with `T_switch ≥ M̂ + min_margin_ms`; `inner` itself when the floor is 0.
    pub fn wrap(inner: Box<dyn SwitchingTimer>, min_margin_ms: f64) -> Box<dyn SwitchingTimer> {
        if min_margin_ms > 0.0 {
            Box::new(MinMargin { inner, min_margin_ns: min_margin_ms * 1e6 })
        } else {
            inner
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timers_follow_their_definitions() {
        let s = MonitorStats {
            median_ns: 2e6,
            mean_ns: 3e6,
            std_ns: 0.5e6,
            samples: 10,
            s_last: Some(1),
            t_last_ns: Some(0),
            ..MonitorStats::default()
        };
        let u = BimanualDelta::zero();
        assert_eq!(timer("mean", 0.0).t_switch_ns(&s, &u), 3e6);
        assert_eq!(timer("median", 0.0).t_switch_ns(&s, &u), 2e6);
        assert_eq!(timer("median_std", 0.0).t_switch_ns(&s, &u), 2.5e6);
        assert_eq!(timer("median_std", 0.0).t_expected_ns(&s), 2e6);
        assert_eq!(MedianCSigmaTimer { c: 3.0 }.t_switch_ns(&s, &u), 3.5e6);
        assert_eq!(MedianCSigmaTimer { c: 1.0 }.t_switch_ns(&s, &u), timer("median_std", 0.0).t_switch_ns(&s, &u));
        assert_eq!(MinMargin::wrap(Box::new(NeverFire), 1.0).t_switch_ns(&s, &u), f64::INFINITY);
        // Adaptive, no motion: c2 = γ + (1 − γ) tanh(δ) with the defaults c1 1.5, γ 0.3, δ 3.
        let c2 = 0.3 + 0.7 * 3f64.tanh();
        assert!((timer("adaptive", 0.0).t_switch_ns(&s, &u) - (2e6 + 1.5 * c2 * 0.5e6)).abs() < 1e-6);
    }

    #[test]
    fn margin_floor_raises_only_small_margins() {
        let s = MonitorStats {
            median_ns: 2e6,
            mean_ns: 3e6,
            std_ns: 0.05e6,
            samples: 10,
            s_last: Some(1),
            t_last_ns: Some(0),
            ..MonitorStats::default()
        };
        let u = BimanualDelta::zero();
        // σ̂ = 0.05 ms < floor 1 ms: raised to M̂ + 1 ms.
        assert_eq!(timer("median_std", 1.0).t_switch_ns(&s, &u), 3e6);
        // The mean timer's margin (1 ms) already meets a 0.5 ms floor: unchanged.
        assert_eq!(timer("mean", 0.5).t_switch_ns(&s, &u), 3e6);
        assert_eq!(timer("median_std", 1.0).t_expected_ns(&s), 2e6);
        assert_eq!(timer("median_std", 1.0).name(), "median_std");
    }

    fn timer(name: &str, min_margin_ms: f64) -> Box<dyn SwitchingTimer> {
        let inner: Box<dyn SwitchingTimer> = match name {
            "mean" => Box::new(MeanTimer),
            "median" => Box::new(MedianTimer),
            "median_std" => Box::new(MedianStdTimer),
            _ => Box::new(AdaptiveTimer { cfg: AdaptiveTimerConfig::default() }),
        };
        MinMargin::wrap(inner, min_margin_ms)
    }

    #[test]
    fn adaptive_margin_shrinks_with_the_last_motion() {
        let s = MonitorStats { median_ns: 2e6, mean_ns: 2e6, std_ns: 1e6, samples: 10, ..Default::default() };
        let cfg = AdaptiveTimerConfig {
            c1: 2.0,
            gamma: 0.25,
            delta: 4.0,
            axis_maxima: [[1e-4; COMMAND_AXES], [1e-4; COMMAND_AXES]],
        };
        let t = AdaptiveTimer { cfg: cfg.clone() };
        let mut u = BimanualDelta::zero();
        let still = t.t_switch_ns(&s, &u);
        u.arms[1].delta_position_m.y = -0.5e-4; // half the largest training motion
        let half = t.t_switch_ns(&s, &u);
        u.arms[1].delta_position_m.y = 3e-4; // beyond the training maximum: d clamps to 1
        let full = t.t_switch_ns(&s, &u);
        assert!(still > half && half > full, "{still} {half} {full}");
        assert!((full - (2e6 + 2.0 * 0.25 * 1e6)).abs() < 1e-6, "c2 = γ at d = 1");
        assert!((cfg.normalised_motion(&u) - 1.0).abs() < 1e-12);
        // A rotation counts through its rotation vector, not the quaternion's w ≈ 1.
        let mut r = BimanualDelta::zero();
        r.arms[0].delta_orientation = nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.0, 0.5e-4);
        assert!((cfg.normalised_motion(&r) - 0.5).abs() < 1e-6, "{}", cfg.normalised_motion(&r));
        // NaN never reaches the margin as NaN.
        r.arms[0].delta_gripper_rad = f64::NAN;
        assert!(t.t_switch_ns(&s, &r).is_finite());
    }

    #[test]
    fn adaptive_constants_are_validated() {
        let ok = AdaptiveTimerConfig::default();
        assert!(ok.validate().is_ok());
        for bad in [
            AdaptiveTimerConfig { c1: -1.0, ..ok.clone() },
            AdaptiveTimerConfig { gamma: 0.0, ..ok.clone() },
            AdaptiveTimerConfig { gamma: f64::NAN, ..ok.clone() },
            AdaptiveTimerConfig { delta: -0.1, ..ok.clone() },
        ] {
            assert!(bad.validate().is_err(), "{bad:?}");
        }
    }
}
