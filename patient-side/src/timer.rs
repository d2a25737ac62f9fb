//! Switching timers (§III-B3, §IV-C1): when has a packet been missing long enough to switch
//! from Teleoperation to Short-Term Recovery? All timers use `T_expected(k) = M̂(k)` for the
//! interval between predictions; they differ in `T_switch(k)`.
//!
//! - Mean: `T_switch = Ê(k)`;
//! - Median: `T_switch = M̂(k)`;
//! - Median+Std: `T_switch = M̂(k) + σ̂(k)` (the walking skeleton's default).
//!
//! The adaptive timer `M̂ + c1·c2(ũ_{k−1})·σ̂` plugs in behind the same trait.
//!
//! ## Margin floor
//!
//! The controller observes arrivals only at its iterations (1 ms at 1 kHz). With a 500 Hz
//! stream on a quiet link σ̂ is tens of microseconds, so any timer with a margin below one
//! control period turns sub-period jitter into false triggers. [`make_timer`] therefore wraps
//! every timer in [`MinMargin`]: `T_switch ≥ M̂ + min_margin`. The default floor is one control
//! period; `min_margin_ms = 0` gives the paper's timers exactly (as in virtual-time
//! evaluation, where arrivals are not quantised).

use serde::{Deserialize, Serialize};
use teleop_shared::pose::BimanualDelta;

use crate::monitor::MonitorStats;

/// Which timer the controller uses (`[timer] kind` in the patient config).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TimerKind {
    Mean,
    Median,
    #[default]
    MedianStd,
}

/// A switching timer.
pub trait SwitchingTimer: Send {
    fn name(&self) -> &'static str;
    /// `T_switch(k)` in nanoseconds, given the monitor's statistics and the last executed
    /// command `ũ_{k−1}`.
    fn t_switch_ns(&self, stats: &MonitorStats, last_command: &BimanualDelta) -> f64;
    /// `T_expected(k)`: the interval between predictions in short-term recovery.
    fn t_expected_ns(&self, stats: &MonitorStats) -> f64 {
        stats.median_ns
    }
}

pub struct MeanTimer;
pub struct MedianTimer;
pub struct MedianStdTimer;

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

/// Builds the timer of `kind`, with `T_switch ≥ M̂ + min_margin_ms`.
pub fn make_timer(kind: TimerKind, min_margin_ms: f64) -> Box<dyn SwitchingTimer> {
    let inner: Box<dyn SwitchingTimer> = match kind {
        TimerKind::Mean => Box::new(MeanTimer),
        TimerKind::Median => Box::new(MedianTimer),
        TimerKind::MedianStd => Box::new(MedianStdTimer),
    };
    if min_margin_ms > 0.0 {
        Box::new(MinMargin { inner, min_margin_ns: min_margin_ms * 1e6 })
    } else {
        inner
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
        };
        let u = BimanualDelta::zero();
        assert_eq!(make_timer(TimerKind::Mean, 0.0).t_switch_ns(&s, &u), 3e6);
        assert_eq!(make_timer(TimerKind::Median, 0.0).t_switch_ns(&s, &u), 2e6);
        assert_eq!(make_timer(TimerKind::MedianStd, 0.0).t_switch_ns(&s, &u), 2.5e6);
        assert_eq!(make_timer(TimerKind::MedianStd, 0.0).t_expected_ns(&s), 2e6);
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
        };
        let u = BimanualDelta::zero();
        // σ̂ = 0.05 ms < floor 1 ms: raised to M̂ + 1 ms.
        assert_eq!(make_timer(TimerKind::MedianStd, 1.0).t_switch_ns(&s, &u), 3e6);
        // The mean timer's margin (1 ms) already meets a 0.5 ms floor: unchanged.
        assert_eq!(make_timer(TimerKind::Mean, 0.5).t_switch_ns(&s, &u), 3e6);
        assert_eq!(make_timer(TimerKind::MedianStd, 1.0).t_expected_ns(&s), 2e6);
        assert_eq!(make_timer(TimerKind::MedianStd, 1.0).name(), "median_std");
    }
}
