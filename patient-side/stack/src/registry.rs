//! The one registry of short-term predictor, switching-timer and long-term planner kinds.
//!
//! A kind is one entry: the name a configuration and the command lines use, a one-line
//! summary for `--help` and error messages, and a constructor that reads the kind's own
//! section of the configuration. Everything else finds kinds here: the config parser (which
//! refuses an unknown name and lists the known ones), [`crate::build_controller`], the
//! `eval` command line and its Fig. 7 default list, and the mode-graph property test, which
//! runs every registered predictor under every registered timer.
//!
//! Adding a kind: write it (the predictor or timer itself, in `patient-core` or a crate of its
//! own such as a candle-backed `learned` crate), add its `static` entry below and put it in
//! [`SHORT_TERM_KINDS`] or [`TIMER_KINDS`]. A kind with parameters adds its table to
//! [`PredictorConfig`] (or [`TimerConfig`]) and documents it in `configs/patient.toml`.
//!
//! Config values hold `&'static` entries, not strings, so a configuration that parsed can
//! always be built.

use std::fmt;

use patient_core::horizon::HorizonPredictor;
use patient_core::in_sequence::InSequence;
use patient_core::predictor::{
    ConstantVelocity, DecelerateToStop, Hold, KalmanPredictor, LongTermPlanner, ShortTermPredictor,
};
use patient_core::timer::{
    AdaptiveTimer, MeanTimer, MedianCSigmaTimer, MedianStdTimer, MedianTimer, MinMargin, NeverFire, SwitchingTimer,
};
use patient_core::ukf::UkfPredictor;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

use crate::config::{PredictorConfig, TimerConfig};

/// A short-term predictor kind (`[predictor] short_term`).
pub struct ShortTermKind {
    /// The name in configurations, command lines and reports.
    pub name: &'static str,
    /// One line for `--help` and error messages.
    pub summary: &'static str,
    /// Builds the predictor from `[predictor]` (and the kind's own table in it).
    pub build: fn(&PredictorConfig) -> Box<dyn ShortTermPredictor>,
    /// The learned model whose horizons drive it, if any: the harness and the node attach a
    /// horizon source for these (`patient_core::horizon`).
    pub horizon: Option<HorizonInput>,
    /// The constants `eval` tunes per fold on the training trials
    /// (`patient_eval::predictor_tuning`): groups tuned one after the other, each over the
    /// product of its constants' grids. Empty for a kind without constants to tune.
    pub tuning: &'static [&'static [Tunable]],
}

/// A constant of a predictor kind that the evaluation tunes (see [`ShortTermKind::tuning`]).
pub struct Tunable {
    /// Its key under `[predictor]`, as reports name it (`kalman.process_noise`).
    pub name: &'static str,
    pub get: fn(&PredictorConfig) -> f64,
    pub set: fn(&mut PredictorConfig, f64),
    /// The values tried first; the search widens the grid past an edge that is no bound.
    pub grid: &'static [f64],
    pub scale: TunableScale,
}

/// How a tunable constant's grid widens past an edge.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TunableScale {
    /// Positive, any magnitude (a variance): outward by the grid's outermost step ratio.
    Log,
    /// In [0, 1] (a decay per packet): 0 and 1 are bounds; upward halfway to 1.
    Fraction,
    /// A whole number ≥ 1 (a window of packets): 1 is a bound; upward by doubling.
    Count,
}

static CONSTANT_VELOCITY_TUNING: [Tunable; 1] = [Tunable {
    name: "constant_velocity_history",
    get: |c| c.constant_velocity_history as f64,
    set: |c, v| c.constant_velocity_history = v.round().max(1.0) as usize,
    grid: &[1.0, 2.0, 3.0, 5.0, 8.0, 13.0],
    scale: TunableScale::Count,
}];

/// The Kalman filter's position and gripper constants: only the ratio of its two variances
/// matters much, so the measurement noise (1e-9) stays and the process noise moves, over
/// ratios 1e-11 … 1e3: from a filter that averages for seconds (nearly hold) to one that
/// follows every command. The grid spans both regimes, since a search that widens only at an
/// edge cannot leave a local minimum in one of them.
static KALMAN_TUNING: [Tunable; 2] = [
    Tunable {
        name: "kalman.process_noise",
        get: |c| c.kalman.process_noise,
        set: |c, v| c.kalman.process_noise = v,
        grid: &[1e-20, 1e-18, 1e-16, 1e-14, 1e-12, 1e-10, 1e-8, 1e-6],
        scale: TunableScale::Log,
    },
    Tunable {
        name: "kalman.open_loop_acceleration_decay",
        get: |c| c.kalman.open_loop_acceleration_decay,
        set: |c, v| c.kalman.open_loop_acceleration_decay = v,
        grid: &[0.0, 0.5, 0.8, 0.9, 0.95, 0.99],
        scale: TunableScale::Fraction,
    },
];

/// The orientation UKF's constants (its position part is [`KALMAN_TUNING`]). A coarser grid
/// than the Kalman filter's: a UKF step costs ten times a Kalman step, and the search widens
/// past an edge as for any constant.
static UKF_TUNING: [Tunable; 2] = [
    Tunable {
        name: "ukf.process_noise",
        get: |c| c.ukf.process_noise,
        set: |c, v| c.ukf.process_noise = v,
        grid: &[1e-16, 1e-13, 1e-10, 1e-7],
        scale: TunableScale::Log,
    },
    Tunable {
        name: "ukf.open_loop_acceleration_decay",
        get: |c| c.ukf.open_loop_acceleration_decay,
        set: |c, v| c.ukf.open_loop_acceleration_decay = v,
        grid: &[0.0, 0.5, 0.99],
        scale: TunableScale::Fraction,
    },
];

/// What a horizon-driven kind needs of its learned model.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct HorizonInput {
    /// The model takes the MP labels.
    pub use_mp: bool,
    /// Saved models are `<prefix>_<fold>.safetensors` (`patient-side train predictor`).
    pub model_prefix: &'static str,
}

/// A switching-timer kind (`[timer] kind`).
pub struct TimerKind {
    pub name: &'static str,
    pub summary: &'static str,
    /// Builds the timer from `[timer]`; [`build_timer`] adds the margin floor.
    pub build: fn(&TimerConfig) -> Box<dyn SwitchingTimer>,
}

pub static HOLD: ShortTermKind = ShortTermKind {
    name: "hold",
    summary: "no recovery: predicted commands carry no motion",
    build: |_| Box::new(Hold),
    horizon: None,
    tuning: &[],
};
pub static CONSTANT_VELOCITY: ShortTermKind = ShortTermKind {
    name: "constant_velocity",
    summary: "the mean of the last `constant_velocity_history` real commands",
    build: |c| Box::new(InSequence::new(ConstantVelocity::new(c.constant_velocity_history), c.late_window_packets)),
    horizon: None,
    tuning: &[&CONSTANT_VELOCITY_TUNING],
};
pub static KALMAN: ShortTermKind = ShortTermKind {
    name: "kalman",
    summary: "constant-acceleration Kalman filter on each command axis ([predictor.kalman])",
    build: |c| Box::new(InSequence::new(KalmanPredictor::new(c.kalman.clone()), c.late_window_packets)),
    horizon: None,
    tuning: &[&KALMAN_TUNING],
};
pub static UKF: ShortTermKind = ShortTermKind {
    name: "ukf",
    summary: "Kalman position and gripper, quaternion UKF orientation ([predictor.ukf]): the paper's baseline",
    build: |c| Box::new(InSequence::new(UkfPredictor::new(c.ukf.clone(), c.kalman.clone()), c.late_window_packets)),
    horizon: None,
    tuning: &[&KALMAN_TUNING, &UKF_TUNING],
};

/// The Kalman filter a horizon-driven predictor falls back on.
fn kalman_fallback(c: &PredictorConfig) -> Box<dyn ShortTermPredictor> {
    Box::new(InSequence::new(KalmanPredictor::new(c.kalman.clone()), c.late_window_packets))
}

pub static TRANSFORMER: ShortTermKind = ShortTermKind {
    name: "transformer",
    summary:
        "the MP-conditioned Transformer's horizons, the Kalman filter when none is valid ([predictor.transformer])",
    build: |c| Box::new(HorizonPredictor::new("transformer", c.transformer.clone(), kalman_fallback(c))),
    horizon: Some(HorizonInput { use_mp: true, model_prefix: "predictor" }),
    tuning: &[],
};
pub static TRANSFORMER_NO_MP: ShortTermKind = ShortTermKind {
    name: "transformer_no_mp",
    summary: "the Transformer without MP labels (for unlabelled motion), Kalman behind it",
    build: |c| Box::new(HorizonPredictor::new("transformer_no_mp", c.transformer.clone(), kalman_fallback(c))),
    horizon: Some(HorizonInput { use_mp: false, model_prefix: "predictor_no_mp" }),
    tuning: &[],
};

/// Every short-term predictor kind, in the order reports list them.
pub static SHORT_TERM_KINDS: &[&ShortTermKind] =
    &[&HOLD, &CONSTANT_VELOCITY, &KALMAN, &UKF, &TRANSFORMER, &TRANSFORMER_NO_MP];

pub static MEAN: TimerKind =
    TimerKind { name: "mean", summary: "T_switch = Ê, the mean inter-arrival time", build: |_| Box::new(MeanTimer) };
pub static MEDIAN: TimerKind = TimerKind {
    name: "median",
    summary: "T_switch = M̂, the median inter-arrival time",
    build: |_| Box::new(MedianTimer),
};
pub static MEDIAN_STD: TimerKind =
    TimerKind { name: "median_std", summary: "T_switch = M̂ + σ̂", build: |_| Box::new(MedianStdTimer) };
pub static MEDIAN_C_SIGMA: TimerKind = TimerKind {
    name: "median_c_sigma",
    summary: "T_switch = M̂ + c·σ̂ ([timer.median_c_sigma])",
    build: |c| Box::new(MedianCSigmaTimer { c: c.median_c_sigma.c }),
};
pub static ADAPTIVE: TimerKind = TimerKind {
    name: "adaptive",
    summary: "T_switch = M̂ + c1·c2(ũ)·σ̂, the paper's motion-aware timer ([timer.adaptive])",
    build: |c| Box::new(AdaptiveTimer { cfg: c.adaptive.clone() }),
};
pub static NEVER_FIRE: TimerKind = TimerKind {
    name: "never_fire",
    summary: "never switches: a baseline whose only recovery is the out-of-order fill when the next packet comes",
    build: |_| Box::new(NeverFire),
};

/// Every switching-timer kind, in the order reports list them.
pub static TIMER_KINDS: &[&TimerKind] = &[&MEAN, &MEDIAN, &MEDIAN_STD, &MEDIAN_C_SIGMA, &ADAPTIVE, &NEVER_FIRE];

/// A long-term planner kind (`[long_term] kind`).
pub struct LongTermKind {
    pub name: &'static str,
    pub summary: &'static str,
    /// Builds the planner for arms whose envelopes are centred on `site`.
    pub build: fn(&crate::config::PatientConfig, &crate::long_term::Site) -> Box<dyn LongTermPlanner>,
}

pub static DECELERATE_TO_STOP: LongTermKind = LongTermKind {
    name: "decelerate_to_stop",
    summary: "ramps the tool velocity to zero over `[predictor] long_term_stop_ms` and stops there",
    build: |c, _| Box::new(DecelerateToStop::new(c.predictor.long_term_stop_ms)),
};
pub static PRIMITIVES: LongTermKind = LongTermKind {
    name: "primitives",
    summary: "completes the transfer under way with the DMP library, then moves clear ([long_term.primitives])",
    build: |c, site| Box::new(crate::long_term::primitive_planner(c, site)),
};

/// Every long-term planner kind, in the order reports list them.
pub static LONG_TERM_KINDS: &[&LongTermKind] = &[&DECELERATE_TO_STOP, &PRIMITIVES];

/// The timer `cfg` names, with `T_switch ≥ M̂ + min_margin_ms`.
pub fn build_timer(cfg: &TimerConfig) -> Box<dyn SwitchingTimer> {
    MinMargin::wrap((cfg.kind.build)(cfg), cfg.min_margin_ms)
}

/// A name that no entry has.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("unknown {what} `{name}`; known: {known}")]
pub struct UnknownKind {
    pub what: &'static str,
    pub name: String,
    pub known: String,
}

/// What [`lookup`] needs of an entry.
pub trait Named: 'static {
    /// "short-term predictor", "switching timer": for messages.
    const WHAT: &'static str;
    fn name(&self) -> &'static str;
    fn summary(&self) -> &'static str;
    fn all() -> &'static [&'static Self];
}

impl Named for ShortTermKind {
    const WHAT: &'static str = "short-term predictor";
    fn name(&self) -> &'static str {
        self.name
    }
    fn summary(&self) -> &'static str {
        self.summary
    }
    fn all() -> &'static [&'static Self] {
        SHORT_TERM_KINDS
    }
}

impl Named for TimerKind {
    const WHAT: &'static str = "switching timer";
    fn name(&self) -> &'static str {
        self.name
    }
    fn summary(&self) -> &'static str {
        self.summary
    }
    fn all() -> &'static [&'static Self] {
        TIMER_KINDS
    }
}

impl Named for LongTermKind {
    const WHAT: &'static str = "long-term planner";
    fn name(&self) -> &'static str {
        self.name
    }
    fn summary(&self) -> &'static str {
        self.summary
    }
    fn all() -> &'static [&'static Self] {
        LONG_TERM_KINDS
    }
}

/// The entry called `name`.
pub fn lookup<K: Named>(name: &str) -> Result<&'static K, UnknownKind> {
    K::all().iter().copied().find(|k| k.name() == name).ok_or_else(|| UnknownKind {
        what: K::WHAT,
        name: name.to_string(),
        known: names::<K>().join(", "),
    })
}

/// Every registered name of a kind, in registry order.
pub fn names<K: Named>() -> Vec<&'static str> {
    K::all().iter().map(|k| k.name()).collect()
}

/// `name: summary` lines for `--help`.
pub fn help<K: Named>() -> String {
    K::all().iter().map(|k| format!("{}: {}", k.name(), k.summary())).collect::<Vec<_>>().join("; ")
}

macro_rules! entry_traits {
    ($t:ty) => {
        impl PartialEq for $t {
            fn eq(&self, other: &Self) -> bool {
                self.name == other.name
            }
        }
        impl fmt::Debug for $t {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(self.name)
            }
        }
        impl Serialize for $t {
            fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
                s.serialize_str(self.name)
            }
        }
        impl<'de> Deserialize<'de> for &'static $t {
            fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
                let name = String::deserialize(d)?;
                lookup::<$t>(&name).map_err(serde::de::Error::custom)
            }
        }
    };
}
entry_traits!(ShortTermKind);
entry_traits!(TimerKind);
entry_traits!(LongTermKind);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_unique_and_each_builds_what_it_names() {
        let p = PredictorConfig::default();
        let mut seen = std::collections::HashSet::new();
        for k in SHORT_TERM_KINDS {
            assert!(seen.insert(k.name), "duplicate {}", k.name);
            assert_eq!((k.build)(&p).name(), k.name);
        }
        let t = TimerConfig::default();
        for k in TIMER_KINDS {
            assert!(seen.insert(k.name), "duplicate {}", k.name);
            assert_eq!(build_timer(&TimerConfig { kind: k, ..t.clone() }).name(), k.name);
        }
        let cfg = crate::config::PatientConfig::default();
        let site = crate::long_term::Site::of_home_joints(&cfg);
        for k in LONG_TERM_KINDS {
            assert!(seen.insert(k.name), "duplicate {}", k.name);
            assert_eq!((k.build)(&cfg, &site).name(), k.name);
        }
    }

    #[test]
    fn unknown_names_list_the_known_ones() {
        let e = lookup::<ShortTermKind>("kalmann").unwrap_err();
        assert_eq!(
            e.to_string(),
            "unknown short-term predictor `kalmann`; known: hold, constant_velocity, kalman, ukf, transformer, transformer_no_mp"
        );
        assert!(lookup::<TimerKind>("adaptive").is_ok());
    }
}
