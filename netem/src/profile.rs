//! TOML form of an impairment profile (see `configs/netem/*.toml` for documented examples).
//!
//! ```toml
//! seed = 7                       # every random draw of the relay derives from this
//!
//! [loss]
//! model = "markov_lomax"         # "none" | "bernoulli" | "markov_lomax"
//! # bernoulli:    p = 0.1
//! # markov_lomax: transition (4×4, rows Good, Bad, Intermediate1, Intermediate2, each sums
//! #               to 1), lomax_shape ν_i and lomax_scale λ_i per state, max_burst_packets
//!
//! [delay]
//! model = "exponential"          # "none" | "constant" | "exponential"
//! base_ms = 1.0                  # constant part (constant and exponential)
//! mean_ms = 2.0                  # mean of the exponential part
//! in_order = true                # never release a packet before one sent earlier
//!
//! [[outage]]                     # total link cuts, in time since the first packet
//! start_s = 20.0
//! duration_s = 4.0
//! ```

use std::path::Path;

use serde::{Deserialize, Serialize};
use thiserror::Error;

#[derive(Debug, Error)]
pub enum ProfileError {
    #[error("netem profile {path}: {message}")]
    Read { path: String, message: String },
    #[error("netem profile{where_}: {message}")]
    Parse { where_: String, message: String },
    #[error("netem profile: `{key}` {message}")]
    Invalid { key: String, message: String },
}

/// A whole impairment profile.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Profile {
    /// Seed of every random draw (loss, delay).
    #[serde(default)]
    pub seed: u64,
    #[serde(default)]
    pub loss: LossConfig,
    #[serde(default)]
    pub delay: DelayConfig,
    /// Scheduled total outages, in time since the first packet the relay receives.
    #[serde(default)]
    pub outage: Vec<OutageConfig>,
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
    /// The paper's 4-state Markov chain with a Lomax burst length per state (eq. 7–8).
    MarkovLomax {
        /// Row-stochastic 4×4 matrix, states Good, Bad, Intermediate1, Intermediate2.
        transition: [[f64; 4]; 4],
        /// Lomax shape ν_i (tail heaviness) per state, > 0.
        lomax_shape: [f64; 4],
        /// Lomax scale λ_i per state, > 0.
        lomax_scale: [f64; 4],
        /// Upper bound on one burst, packets (the Lomax tail is unbounded).
        #[serde(default = "default_max_burst")]
        max_burst_packets: u64,
    },
}

fn default_max_burst() -> u64 {
    100_000
}

/// Delay model.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DelayConfig {
    #[serde(default)]
    pub model: DelayModelKind,
    /// Constant part, milliseconds.
    #[serde(default)]
    pub base_ms: f64,
    /// Mean of the exponential part, milliseconds.
    #[serde(default)]
    pub mean_ms: f64,
    /// When true a packet is never released before one received earlier (no reordering).
    #[serde(default = "default_true")]
    pub in_order: bool,
}

impl Default for DelayConfig {
    fn default() -> Self {
        Self { model: DelayModelKind::None, base_ms: 0.0, mean_ms: 0.0, in_order: true }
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

impl Profile {
    /// Reads and validates a profile file.
    pub fn load(path: &Path) -> Result<Profile, ProfileError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| ProfileError::Read { path: path.display().to_string(), message: e.to_string() })?;
        Self::parse(&text).map_err(|e| match e {
            ProfileError::Parse { message, .. } => {
                ProfileError::Parse { where_: format!(" {}", path.display()), message }
            }
            other => other,
        })
    }

    /// Parses and validates profile text.
    pub fn parse(text: &str) -> Result<Profile, ProfileError> {
        let p: Profile =
            toml::from_str(text).map_err(|e| ProfileError::Parse { where_: String::new(), message: e.to_string() })?;
        p.validate()?;
        Ok(p)
    }

    pub fn validate(&self) -> Result<(), ProfileError> {
        let bad = |key: &str, message: &str| Err(ProfileError::Invalid { key: key.into(), message: message.into() });
        match &self.loss {
            LossConfig::None => {}
            LossConfig::Bernoulli { p } => {
                if !(0.0..=1.0).contains(p) {
                    return bad("loss.p", "must be a probability in [0, 1]");
                }
            }
            LossConfig::MarkovLomax { transition, lomax_shape, lomax_scale, max_burst_packets } => {
                for (i, row) in transition.iter().enumerate() {
                    if row.iter().any(|v| !(0.0..=1.0).contains(v)) {
                        return bad(&format!("loss.transition[{i}]"), "entries must be probabilities in [0, 1]");
                    }
                    let sum: f64 = row.iter().sum();
                    if (sum - 1.0).abs() > 1e-6 {
                        return bad(&format!("loss.transition[{i}]"), &format!("row must sum to 1 (sums to {sum})"));
                    }
                }
                for i in 0..4 {
                    if !(lomax_shape[i] > 0.0 && lomax_shape[i].is_finite()) {
                        return bad(&format!("loss.lomax_shape[{i}]"), "must be a finite number > 0");
                    }
                    if !(lomax_scale[i] > 0.0 && lomax_scale[i].is_finite()) {
                        return bad(&format!("loss.lomax_scale[{i}]"), "must be a finite number > 0");
                    }
                }
                if *max_burst_packets == 0 {
                    return bad("loss.max_burst_packets", "must be at least 1");
                }
            }
        }
        let d = &self.delay;
        if !(d.base_ms >= 0.0 && d.base_ms.is_finite()) {
            return bad("delay.base_ms", "must be a finite number ≥ 0");
        }
        if !(d.mean_ms >= 0.0 && d.mean_ms.is_finite()) {
            return bad("delay.mean_ms", "must be a finite number ≥ 0");
        }
        if d.model == DelayModelKind::Exponential && d.mean_ms <= 0.0 {
            return bad("delay.mean_ms", "must be > 0 for the exponential model");
        }
        for (i, o) in self.outage.iter().enumerate() {
            if !(o.start_s >= 0.0 && o.start_s.is_finite()) {
                return bad(&format!("outage[{i}].start_s"), "must be a finite number of seconds ≥ 0");
            }
            if !(o.duration_s > 0.0 && o.duration_s.is_finite()) {
                return bad(&format!("outage[{i}].duration_s"), "must be a finite number of seconds > 0");
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_full_profile() {
        let p = Profile::parse(
            r#"
            seed = 3
            [loss]
            model = "markov_lomax"
            transition = [[0.9,0.1,0,0],[0.5,0.5,0,0],[0,0,1,0],[0,0,0,1]]
            lomax_shape = [3,1.5,2,2]
            lomax_scale = [0.05,4,0.5,1]
            [delay]
            model = "exponential"
            mean_ms = 2.0
            [[outage]]
            start_s = 1
            duration_s = 3
            "#,
        )
        .unwrap();
        assert_eq!(p.seed, 3);
        assert!(matches!(p.loss, LossConfig::MarkovLomax { max_burst_packets: 100_000, .. }));
        assert!(p.delay.in_order);
        assert_eq!(p.outage.len(), 1);
    }

    #[test]
    fn errors_name_the_key() {
        let e = Profile::parse("[loss]\nmodel = \"bernoulli\"\np = 1.5\n").unwrap_err();
        assert!(e.to_string().contains("loss.p"), "{e}");
        let e = Profile::parse("[[outage]]\nstart_s = 1\nduration_s = -2\n").unwrap_err();
        assert!(e.to_string().contains("outage[0].duration_s"), "{e}");
        let e = Profile::parse("[loss]\nmodel = \"gilbert\"\n").unwrap_err();
        assert!(e.to_string().contains("gilbert"), "{e}");
        let e = Profile::parse("sed = 1\n").unwrap_err();
        assert!(e.to_string().contains("sed"), "{e}");
        let e = Profile::parse("[loss]\nmodel = \"bernoulli\"\np = 0.1\nq = 2\n").unwrap_err();
        assert!(e.to_string().contains('q'), "{e}");
        let e = Profile::parse(
            "[loss]\nmodel = \"markov_lomax\"\ntransition = [[0.5,0.1,0,0],[0.5,0.5,0,0],[0,0,1,0],[0,0,0,1]]\nlomax_shape=[1,1,1,1]\nlomax_scale=[1,1,1,1]\n",
        )
        .unwrap_err();
        assert!(e.to_string().contains("loss.transition[0]"), "{e}");
    }
}
