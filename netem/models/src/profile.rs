//! TOML form of an impairment profile. `configs/netem/*.toml` are documented examples; every
//! key below is optional except where a model needs it.
//!
//! ```toml
//! seed = 7                       # every random draw of the relay derives from this
//!
//! [loss]                         # one of:
//! model = "none"
//! model = "bernoulli"            # p = 0.1
//! model = "gilbert_elliott"      # p, r, loss_bad = 1.0, loss_good = 0.0
//!                                #   = tc-netem `loss gemodel p r 1-h 1-k`
//! model = "netem_4state"         # p13, p31 = 1 − p13, p32 = 0, p23 = 1, p14 = 0
//!                                #   = tc-netem `loss state p13 p31 p32 p23 p14`
//! model = "markov_lomax"         # transition (4×4, rows Good, Bad, Intermediate1,
//!                                #   Intermediate2), lomax_shape ν_i, lomax_scale λ_i,
//!                                #   max_burst_packets = 100000
//!
//! [delay]
//! model = "none" | "constant" | "exponential" | "hyperexponential" | "uniform" | "normal"
//! base_ms = 0.0                  # lower bound / constant part (all models)
//! mean_ms = 50.0                 # exponential: mean of the exponential part
//! weights = [0.8, 0.2]           # hyperexponential: mixture weights (sum to 1)
//! rates_per_ms = [0.1, 0.0067]   # hyperexponential: rate of each exponential, 1/ms
//! jitter_ms = 1.0                # uniform: ± half-width; normal: standard deviation
//! in_order = true                # never release a packet before one received earlier
//!
//! [slot]                         # delivery in slots, as tc-netem `slot` (netem::slot)
//! model = "none" | "uniform" | "normal"
//! min_ms = 0.8                   # uniform: slot delays in [min_ms, max_ms)
//! max_ms = 10.0                  #   (= tc `slot 800us 10ms`; absent: min_ms exactly)
//! delay_ms = 8.0                 # normal: mean and standard deviation of the slot delay
//! jitter_ms = 1.0                #   (= tc `slot distribution normal 8ms 1ms`)
//! packets = 0                    # most packets a slot delivers (0: no limit)
//! bytes = 0                      # most bytes a slot delivers (0: no limit)
//!
//! [duplicate]
//! probability = 0.0              # a delivered packet is sent twice
//!
//! [reorder]
//! probability = 0.0              # a delivered packet is held back extra_delay_ms, outside
//! extra_delay_ms = 10.0          #   in_order, so later packets overtake it
//!
//! [[outage]]                     # scheduled total link cuts, from the first packet
//! start_s = 20.0
//! duration_s = 4.0
//!
//! [random_outage]                # random cuts: exponential intervals, uniform durations
//! mean_interval_s = 60.0
//! min_duration_s = 2.0           # communication loss in the paper's sense: ≥ 2 s
//! max_duration_s = 5.0
//! cooldown_s = 10.0              # no new outage within this time after one ends
//!
//! [meta]                         # free-form provenance (fit command, measured rates)
//! ```

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};
use thiserror::Error;

#[derive(Debug, Error)]
pub enum ProfileError {
    #[error("netem profile {path}: {message}")]
    Read { path: String, message: String },
    #[error("netem profile{where_}: {message}")]
    Parse { where_: String, message: String },
    #[error("netem profile{where_}: `{key}` {message}")]
    Invalid { where_: String, key: String, message: String },
}

/// A whole impairment profile.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Profile {
    /// Seed of every random draw (loss, delay, outages, duplication, reordering).
    #[serde(default)]
    pub seed: u64,
    #[serde(default)]
    pub loss: LossConfig,
    #[serde(default, skip_serializing_if = "is_default")]
    pub delay: DelayConfig,
    #[serde(default, skip_serializing_if = "is_default")]
    pub duplicate: DuplicateConfig,
    #[serde(default, skip_serializing_if = "is_default")]
    pub reorder: ReorderConfig,
    /// Delivery in slots (tc-netem `slot`), after the delay and reordering.
    #[serde(default, skip_serializing_if = "is_default")]
    pub slot: crate::slot::SlotConfig,
    /// Scheduled total outages, in time since the first packet the relay receives.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub outage: Vec<OutageConfig>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub random_outage: Option<RandomOutageConfig>,
    /// Provenance: how the profile was made and what it measured. Not used by the models.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub meta: BTreeMap<String, toml::Value>,
}

/// Packet-loss model.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(tag = "model", rename_all = "snake_case", deny_unknown_fields)]
pub enum LossConfig {
    /// Deliver everything.
    #[default]
    None,
    /// Independent loss with probability `p` per packet.
    Bernoulli { p: f64 },
    /// Two states, Good and Bad, each with its own loss probability (netem `gemodel`).
    GilbertElliott {
        /// P(Good → Bad) per packet.
        p: f64,
        /// P(Bad → Good) per packet.
        r: f64,
        /// Loss probability in Bad (netem's 1 − h).
        #[serde(default = "one")]
        loss_bad: f64,
        /// Loss probability in Good (netem's 1 − k).
        #[serde(default)]
        loss_good: f64,
    },
    /// The Linux tc-netem 4-state model, `loss state p13 p31 p32 p23 p14`, with iproute2's
    /// defaults for the optional parameters.
    #[serde(rename = "netem_4state")]
    Netem4state { p13: f64, p31: Option<f64>, p32: Option<f64>, p23: Option<f64>, p14: Option<f64> },
    /// The paper's 4-state Markov chain with a Lomax burst length per state (eq. 7–8).
    MarkovLomax {
        /// Row-stochastic 4×4 matrix, states Good, Bad, Intermediate1, Intermediate2.
        transition: [[f64; 4]; 4],
        /// Lomax shape ν_i (tail heaviness) per state, > 0. Under `paper_code`: the Pareto
        /// type I shape α_i.
        lomax_shape: [f64; 4],
        /// Lomax scale λ_i per state, > 0. Under `paper_code`: the Pareto type I scale x_m
        /// (a Pareto I draw is λ + a Lomax(ν, λ) draw).
        lomax_scale: [f64; 4],
        /// Upper bound on one burst, packets (the Lomax tail is unbounded).
        #[serde(default = "default_max_burst")]
        max_burst_packets: u64,
        /// Which reading of eq. 7–8 turns the chain into packet fates
        /// ([`MarkovSemantics`]); "ours" when absent.
        #[serde(default, skip_serializing_if = "is_default")]
        semantics: MarkovSemantics,
        /// `paper_code` only: per state, the probability that a packet starts a burst (the
        /// emulator's `loss_rates`).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        burst_start_probability: Option<[f64; 4]>,
    },
}

/// Three readings of the paper's eq. 7–8, each a packet-by-packet rule (`netem::loss`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MarkovSemantics {
    /// Ours: the chain steps only between bursts; `n = ⌊X⌋`, `n = 0` delivers the packet,
    /// `n ≥ 1` drops it and the next `n − 1`; back-to-back bursts merge.
    #[default]
    Ours,
    /// NetFI's `GE_Pareto_BLL`: the chain steps on every packet; with no burst pending,
    /// `n = int(X)` is drawn in the current state; `n` packets are dropped, then exactly one
    /// passes.
    Netfi,
    /// The paper's own emulator (`network/interception.py` of its repository): the chain
    /// steps on every packet; with no burst pending, a packet starts one with its state's
    /// `burst_start_probability` and is dropped with the next `int(X)`, X Pareto type I.
    PaperCode,
}

impl LossConfig {
    /// The `model` name, as in profiles.
    pub fn model_name(&self) -> &'static str {
        match self {
            Self::None => "none",
            Self::Bernoulli { .. } => "bernoulli",
            Self::GilbertElliott { .. } => "gilbert_elliott",
            Self::Netem4state { .. } => "netem_4state",
            Self::MarkovLomax { .. } => "markov_lomax",
        }
    }

    /// The reading of eq. 7–8 a Markov/Lomax model uses; `None` for the other models.
    pub fn semantics(&self) -> Option<MarkovSemantics> {
        match self {
            Self::MarkovLomax { semantics, .. } => Some(*semantics),
            _ => None,
        }
    }

    /// `model` or `model/semantics`, for reports.
    pub fn describe(&self) -> String {
        match self.semantics() {
            Some(s) => format!("{} ({})", self.model_name(), s.name()),
            None => self.model_name().to_string(),
        }
    }
}

impl MarkovSemantics {
    pub fn name(self) -> &'static str {
        match self {
            Self::Ours => "ours",
            Self::Netfi => "netfi",
            Self::PaperCode => "paper_code",
        }
    }
}

fn is_default<T: Default + PartialEq>(t: &T) -> bool {
    *t == T::default()
}

fn one() -> f64 {
    1.0
}

fn default_max_burst() -> u64 {
    100_000
}

/// The `[loss] model = "netem_4state"` parameters with iproute2's defaults applied.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Netem4StateParams {
    pub p13: f64,
    pub p31: f64,
    pub p32: f64,
    pub p23: f64,
    pub p14: f64,
}

impl Netem4StateParams {
    /// iproute2: `p31 = 1 − p13` (so `p13` alone is Bernoulli), `p32 = 0`, `p23 = 1`, `p14 = 0`.
    pub fn with_defaults(p13: f64, p31: Option<f64>, p32: Option<f64>, p23: Option<f64>, p14: Option<f64>) -> Self {
        Self {
            p13,
            p31: p31.unwrap_or(1.0 - p13),
            p32: p32.unwrap_or(0.0),
            p23: p23.unwrap_or(1.0),
            p14: p14.unwrap_or(0.0),
        }
    }

    /// Stationary loss rate of the chain (states 3 and 4 are the lossy ones):
    /// `π1 = 1 / (1 + p14 + p13/p31 + p13·p32/(p31·p23))`, loss = `π1·(p13/p31 + p14)`.
    /// `None` when the chain has an absorbing state (p31 = 0, or p23 = 0 with p32 > 0).
    pub fn stationary_loss(&self) -> Option<f64> {
        if self.p31 <= 0.0 || (self.p23 <= 0.0 && self.p32 > 0.0) {
            return None;
        }
        let r3 = self.p13 / self.p31;
        let r2 = if self.p32 > 0.0 { r3 * self.p32 / self.p23 } else { 0.0 };
        let pi1 = 1.0 / (1.0 + self.p14 + r3 + r2);
        Some(pi1 * (r3 + self.p14))
    }
}

/// Delay model.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DelayConfig {
    #[serde(default)]
    pub model: DelayModelKind,
    /// Constant part / lower bound, milliseconds.
    #[serde(default)]
    pub base_ms: f64,
    /// Mean of the exponential part (exponential), milliseconds.
    #[serde(default)]
    pub mean_ms: f64,
    /// Mixture weights (hyperexponential).
    #[serde(default)]
    pub weights: Vec<f64>,
    /// Rates of the mixture's exponentials, per millisecond (hyperexponential).
    #[serde(default)]
    pub rates_per_ms: Vec<f64>,
    /// Half-width (uniform) or standard deviation (normal), milliseconds.
    #[serde(default)]
    pub jitter_ms: f64,
    /// When true a packet is never released before one received earlier (no reordering).
    #[serde(default = "default_true")]
    pub in_order: bool,
}

impl Default for DelayConfig {
    fn default() -> Self {
        Self {
            model: DelayModelKind::None,
            base_ms: 0.0,
            mean_ms: 0.0,
            weights: Vec::new(),
            rates_per_ms: Vec::new(),
            jitter_ms: 0.0,
            in_order: true,
        }
    }
}

fn default_true() -> bool {
    true
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DelayModelKind {
    #[default]
    None,
    Constant,
    Exponential,
    Hyperexponential,
    Uniform,
    Normal,
}

/// `[duplicate]`
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DuplicateConfig {
    #[serde(default)]
    pub probability: f64,
}

/// `[reorder]`
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReorderConfig {
    #[serde(default)]
    pub probability: f64,
    #[serde(default = "default_reorder_delay")]
    pub extra_delay_ms: f64,
}

impl Default for ReorderConfig {
    fn default() -> Self {
        Self { probability: 0.0, extra_delay_ms: default_reorder_delay() }
    }
}

fn default_reorder_delay() -> f64 {
    10.0
}

/// One scheduled outage.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OutageConfig {
    /// Start, seconds since the first packet.
    pub start_s: f64,
    /// Duration, seconds (> 0).
    pub duration_s: f64,
}

/// Random outages: exponential intervals between them, uniform durations, a cooldown.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RandomOutageConfig {
    /// Mean time from the end of one outage's cooldown to the next outage, seconds.
    pub mean_interval_s: f64,
    #[serde(default = "two")]
    pub min_duration_s: f64,
    pub max_duration_s: f64,
    #[serde(default)]
    pub cooldown_s: f64,
}

fn two() -> f64 {
    2.0
}

fn probability(where_: &str, key: &str, v: f64) -> Result<(), ProfileError> {
    if (0.0..=1.0).contains(&v) {
        Ok(())
    } else {
        Err(ProfileError::Invalid {
            where_: where_.into(),
            key: key.into(),
            message: format!("must be a probability in [0, 1], got {v}"),
        })
    }
}

fn non_negative(where_: &str, key: &str, v: f64) -> Result<(), ProfileError> {
    if v >= 0.0 && v.is_finite() {
        Ok(())
    } else {
        Err(ProfileError::Invalid {
            where_: where_.into(),
            key: key.into(),
            message: format!("must be a finite number ≥ 0, got {v}"),
        })
    }
}

fn positive(where_: &str, key: &str, v: f64) -> Result<(), ProfileError> {
    if v > 0.0 && v.is_finite() {
        Ok(())
    } else {
        Err(ProfileError::Invalid {
            where_: where_.into(),
            key: key.into(),
            message: format!("must be a finite number > 0, got {v}"),
        })
    }
}

impl Profile {
    /// Reads and validates a profile file; errors name the file, the key and the rule.
    pub fn load(path: &Path) -> Result<Profile, ProfileError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| ProfileError::Read { path: path.display().to_string(), message: e.to_string() })?;
        Self::parse_at(&text, &format!(" {}", path.display()))
    }

    /// Parses and validates profile text.
    pub fn parse(text: &str) -> Result<Profile, ProfileError> {
        Self::parse_at(text, "")
    }

    fn parse_at(text: &str, where_: &str) -> Result<Profile, ProfileError> {
        let p: Profile =
            toml::from_str(text).map_err(|e| ProfileError::Parse { where_: where_.into(), message: e.to_string() })?;
        p.validate_at(where_)?;
        Ok(p)
    }

    pub fn validate(&self) -> Result<(), ProfileError> {
        self.validate_at("")
    }

    fn validate_at(&self, w: &str) -> Result<(), ProfileError> {
        let invalid = |key: &str, message: String| ProfileError::Invalid { where_: w.into(), key: key.into(), message };
        if let Some((key, message)) = self.slot.invalid_key() {
            return Err(invalid(key, message));
        }
        self.validate_loss(w)?;
        let d = &self.delay;
        non_negative(w, "delay.base_ms", d.base_ms)?;
        non_negative(w, "delay.mean_ms", d.mean_ms)?;
        non_negative(w, "delay.jitter_ms", d.jitter_ms)?;
        match d.model {
            DelayModelKind::Exponential => positive(w, "delay.mean_ms", d.mean_ms)?,
            DelayModelKind::Hyperexponential => {
                if d.weights.is_empty() || d.weights.len() != d.rates_per_ms.len() {
                    return Err(invalid(
                        "delay.weights",
                        "needs one weight per entry of delay.rates_per_ms (at least one)".into(),
                    ));
                }
                for (i, v) in d.weights.iter().enumerate() {
                    probability(w, &format!("delay.weights[{i}]"), *v)?;
                }
                let sum: f64 = d.weights.iter().sum();
                if (sum - 1.0).abs() > 1e-6 {
                    return Err(invalid("delay.weights", format!("must sum to 1 (sums to {sum})")));
                }
                for (i, v) in d.rates_per_ms.iter().enumerate() {
                    positive(w, &format!("delay.rates_per_ms[{i}]"), *v)?;
                }
            }
            DelayModelKind::Uniform | DelayModelKind::Normal => positive(w, "delay.jitter_ms", d.jitter_ms)?,
            DelayModelKind::None | DelayModelKind::Constant => {}
        }
        probability(w, "duplicate.probability", self.duplicate.probability)?;
        probability(w, "reorder.probability", self.reorder.probability)?;
        non_negative(w, "reorder.extra_delay_ms", self.reorder.extra_delay_ms)?;
        for (i, o) in self.outage.iter().enumerate() {
            non_negative(w, &format!("outage[{i}].start_s"), o.start_s)?;
            positive(w, &format!("outage[{i}].duration_s"), o.duration_s)?;
        }
        if let Some(r) = &self.random_outage {
            positive(w, "random_outage.mean_interval_s", r.mean_interval_s)?;
            positive(w, "random_outage.min_duration_s", r.min_duration_s)?;
            non_negative(w, "random_outage.cooldown_s", r.cooldown_s)?;
            if !(r.max_duration_s >= r.min_duration_s && r.max_duration_s.is_finite()) {
                return Err(invalid(
                    "random_outage.max_duration_s",
                    format!("must be ≥ min_duration_s ({})", r.min_duration_s),
                ));
            }
        }
        Ok(())
    }

    /// The `[loss]` table's rules.
    fn validate_loss(&self, w: &str) -> Result<(), ProfileError> {
        let invalid = |key: &str, message: String| ProfileError::Invalid { where_: w.into(), key: key.into(), message };
        match &self.loss {
            LossConfig::None => {}
            LossConfig::Bernoulli { p } => probability(w, "loss.p", *p)?,
            LossConfig::GilbertElliott { p, r, loss_bad, loss_good } => {
                probability(w, "loss.p", *p)?;
                probability(w, "loss.r", *r)?;
                probability(w, "loss.loss_bad", *loss_bad)?;
                probability(w, "loss.loss_good", *loss_good)?;
            }
            LossConfig::Netem4state { p13, p31, p32, p23, p14 } => {
                let q = Netem4StateParams::with_defaults(*p13, *p31, *p32, *p23, *p14);
                for (k, v) in [("p13", q.p13), ("p31", q.p31), ("p32", q.p32), ("p23", q.p23), ("p14", q.p14)] {
                    probability(w, &format!("loss.{k}"), v)?;
                }
                if q.p13 + q.p14 > 1.0 + 1e-12 {
                    return Err(invalid("loss.p13", format!("p13 + p14 must not exceed 1 (is {})", q.p13 + q.p14)));
                }
                if q.p31 + q.p32 > 1.0 + 1e-12 {
                    return Err(invalid("loss.p31", format!("p31 + p32 must not exceed 1 (is {})", q.p31 + q.p32)));
                }
            }
            LossConfig::MarkovLomax {
                transition,
                lomax_shape,
                lomax_scale,
                max_burst_packets,
                semantics,
                burst_start_probability,
            } => {
                match (semantics, burst_start_probability) {
                    (MarkovSemantics::PaperCode, None) => {
                        return Err(invalid(
                            "loss.burst_start_probability",
                            "semantics \"paper_code\" needs a burst-start probability per state".into(),
                        ))
                    }
                    (MarkovSemantics::PaperCode, Some(p)) => {
                        for (i, v) in p.iter().enumerate() {
                            probability(w, &format!("loss.burst_start_probability[{i}]"), *v)?;
                        }
                    }
                    (_, Some(_)) => {
                        return Err(invalid(
                            "loss.burst_start_probability",
                            format!("only semantics \"paper_code\" uses it, not \"{}\"", semantics.name()),
                        ))
                    }
                    (_, None) => {}
                }
                for (i, row) in transition.iter().enumerate() {
                    for (j, v) in row.iter().enumerate() {
                        probability(w, &format!("loss.transition[{i}][{j}]"), *v)?;
                    }
                    let sum: f64 = row.iter().sum();
                    if (sum - 1.0).abs() > 1e-6 {
                        return Err(invalid(
                            &format!("loss.transition[{i}]"),
                            format!("row must sum to 1 (sums to {sum})"),
                        ));
                    }
                }
                for i in 0..4 {
                    positive(w, &format!("loss.lomax_shape[{i}]"), lomax_shape[i])?;
                    positive(w, &format!("loss.lomax_scale[{i}]"), lomax_scale[i])?;
                }
                if *max_burst_packets == 0 {
                    return Err(invalid("loss.max_burst_packets", "must be at least 1".into()));
                }
            }
        }
        Ok(())
    }

    /// The profile as TOML (what `fit` writes).
    pub fn to_toml(&self) -> Result<String, ProfileError> {
        toml::to_string(self).map_err(|e| ProfileError::Parse { where_: String::new(), message: e.to_string() })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_every_model() {
        for loss in [
            "model = \"none\"",
            "model = \"bernoulli\"\np = 0.1",
            "model = \"gilbert_elliott\"\np = 0.01\nr = 0.3",
            "model = \"netem_4state\"\np13 = 0.02\np31 = 0.3\np32 = 0.1\np23 = 0.05\np14 = 0.01",
            "model = \"markov_lomax\"\ntransition = [[0.9,0.1,0,0],[0.5,0.5,0,0],[0,0,1,0],[0,0,0,1]]\nlomax_shape = [3,1.5,2,2]\nlomax_scale = [0.05,4,0.5,1]",
        ] {
            Profile::parse(&format!("[loss]\n{loss}\n")).unwrap_or_else(|e| panic!("{loss}: {e}"));
        }
        for delay in [
            "model = \"constant\"\nbase_ms = 5",
            "model = \"exponential\"\nmean_ms = 50",
            "model = \"hyperexponential\"\nbase_ms = 15\nweights = [0.8, 0.2]\nrates_per_ms = [0.1, 0.0067]",
            "model = \"uniform\"\nbase_ms = 5\njitter_ms = 2",
            "model = \"normal\"\nbase_ms = 5\njitter_ms = 2\nin_order = false",
        ] {
            Profile::parse(&format!("[delay]\n{delay}\n")).unwrap_or_else(|e| panic!("{delay}: {e}"));
        }
        for slot in [
            "model = \"uniform\"\nmin_ms = 0.8\nmax_ms = 10\npackets = 42\nbytes = 65536",
            "model = \"normal\"\ndelay_ms = 0.8\njitter_ms = 0.1",
        ] {
            let p = Profile::parse(&format!("[slot]\n{slot}\n")).unwrap_or_else(|e| panic!("{slot}: {e}"));
            assert!(p.slot.enabled());
        }
        let p = Profile::parse("[random_outage]\nmean_interval_s = 30\nmax_duration_s = 4\n[duplicate]\nprobability = 0.01\n[reorder]\nprobability = 0.02\n[meta]\ncommand = \"x\"\n").unwrap();
        assert_eq!(p.random_outage.unwrap().min_duration_s, 2.0);
        assert_eq!(p.reorder.extra_delay_ms, 10.0);
    }

    #[test]
    fn errors_name_the_file_key_and_rule() {
        let cases = [
            ("[loss]\nmodel = \"bernoulli\"\np = 1.5\n", "loss.p", "probability"),
            ("[[outage]]\nstart_s = 1\nduration_s = -2\n", "outage[0].duration_s", "> 0"),
            ("[loss]\nmodel = \"gilbert\"\n", "gilbert", "unknown variant"),
            ("sed = 1\n", "sed", "unknown field"),
            ("[loss]\nmodel = \"bernoulli\"\np = 0.1\nq = 2\n", "q", "unknown field"),
            ("[loss]\nmodel = \"markov_lomax\"\ntransition = [[0.5,0.1,0,0],[0.5,0.5,0,0],[0,0,1,0],[0,0,0,1]]\nlomax_shape=[1,1,1,1]\nlomax_scale=[1,1,1,1]\n", "loss.transition[0]", "sum to 1"),
            ("[loss]\nmodel = \"markov_lomax\"\ntransition = [[1,0,0,0],[1,0,0,0],[1,0,0,0],[1,0,0,0]]\nlomax_shape=[1,0,1,1]\nlomax_scale=[1,1,1,1]\n", "loss.lomax_shape[1]", "> 0"),
            ("[loss]\nmodel = \"markov_lomax\"\ntransition = [[1,0,0,0],[1,0,0,0],[1,0,0,0],[1,0,0,0]]\nlomax_shape=[1,1,1,1]\nlomax_scale=[1,-1,1,1]\n", "loss.lomax_scale[1]", "> 0"),
            ("[delay]\nmodel = \"hyperexponential\"\nweights = [0.5, 0.4]\nrates_per_ms = [1, 1]\n", "delay.weights", "sum to 1"),
            ("[delay]\nmodel = \"exponential\"\n", "delay.mean_ms", "> 0"),
            ("[loss]\nmodel = \"netem_4state\"\np13 = 0.6\np14 = 0.6\n", "loss.p13", "exceed 1"),
            ("[slot]\nmodel = \"uniform\"\nmin_ms = 5\nmax_ms = 1\n", "slot.max_ms", "≥ min_ms"),
            ("[slot]\nmodel = \"normal\"\ndelay_ms = -1\n", "slot.delay_ms", "≥ 0"),
            ("[slot]\nmodel = \"pareto\"\n", "pareto", "unknown variant"),
        ];
        for (text, key, rule) in cases {
            let e = Profile::parse(text).expect_err(text).to_string();
            assert!(e.contains(key) && e.contains(rule), "{text} → {e}");
        }
        let dir = std::env::temp_dir().join(format!("netem-profile-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("bad.toml");
        std::fs::write(&f, "[loss]\nmodel = \"bernoulli\"\np = -1\n").unwrap();
        let e = Profile::load(&f).unwrap_err().to_string();
        assert!(e.contains("bad.toml") && e.contains("loss.p"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn netem_4state_closed_form_special_cases() {
        // p13 alone is Bernoulli: loss = p13.
        let q = Netem4StateParams::with_defaults(0.1, None, None, None, None);
        assert!((q.stationary_loss().unwrap() - 0.1).abs() < 1e-12);
        // Two-state (p13, p31): loss = p13 / (p13 + p31), like Gilbert.
        let q = Netem4StateParams::with_defaults(0.02, Some(0.3), None, None, None);
        assert!((q.stationary_loss().unwrap() - 0.02 / 0.32).abs() < 1e-12);
        assert!(Netem4StateParams::with_defaults(0.1, Some(0.0), None, None, None).stationary_loss().is_none());
    }
}
