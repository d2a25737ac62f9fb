//! Delay samplers. Every model is `base_ms` plus a non-negative random part:
//!
//! - constant: `base`;
//! - exponential: `base + Exp(mean)`;
//! - hyperexponential: `base + Exp(rate_i)` with probability `weight_i` (e.g. NetFI's 4G
//!   profile: 15 ms + 0.8·Exp(0.1/ms) + 0.2·Exp(0.0067/ms));
//! - uniform: `base + U(−jitter, +jitter)`, clamped at 0;
//! - normal: `base + N(0, jitter²)`, clamped at 0 (unlike tc-netem's table, not clipped at
//!   ±4σ).

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::profile::{DelayConfig, DelayModelKind};

pub struct DelaySampler {
    kind: DelayModelKind,
    base_ns: f64,
    mean_ns: f64,
    jitter_ns: f64,
    /// Cumulative weights and mean (ns) of each mixture component.
    mixture: Vec<(f64, f64)>,
}

impl DelaySampler {
    pub fn new(cfg: &DelayConfig) -> Self {
        let mut acc = 0.0;
        let mixture = cfg
            .weights
            .iter()
            .zip(&cfg.rates_per_ms)
            .map(|(w, rate)| {
                acc += w;
                (acc, 1e6 / rate)
            })
            .collect();
        Self {
            kind: cfg.model,
            base_ns: cfg.base_ms * 1e6,
            mean_ns: cfg.mean_ms * 1e6,
            jitter_ns: cfg.jitter_ms * 1e6,
            mixture,
        }
    }

    /// One delay, nanoseconds.
    pub fn sample_ns(&self, rng: &mut ChaCha8Rng) -> u64 {
        let exp = |rng: &mut ChaCha8Rng, mean: f64| -mean * (1.0 - rng.random::<f64>()).ln();
        let d = match self.kind {
            DelayModelKind::None => 0.0,
            DelayModelKind::Constant => self.base_ns,
            DelayModelKind::Exponential => self.base_ns + exp(rng, self.mean_ns),
            DelayModelKind::Hyperexponential => {
                let u: f64 = rng.random();
                let mean = self.mixture.iter().find(|(c, _)| u < *c).or(self.mixture.last()).map_or(0.0, |m| m.1);
                self.base_ns + exp(rng, mean)
            }
            DelayModelKind::Uniform => self.base_ns + self.jitter_ns * (2.0 * rng.random::<f64>() - 1.0),
            DelayModelKind::Normal => {
                // Box–Muller.
                let u1: f64 = 1.0 - rng.random::<f64>();
                let u2: f64 = rng.random();
                self.base_ns + self.jitter_ns * (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
            }
        };
        if d.is_finite() && d > 0.0 {
            d as u64
        } else {
            0
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn mean_ms(cfg: DelayConfig) -> f64 {
        let s = DelaySampler::new(&cfg);
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let n = 400_000;
        (0..n).map(|_| s.sample_ns(&mut rng) as f64).sum::<f64>() / n as f64 / 1e6
    }

    #[test]
    fn means_match_the_models() {
        let base = DelayConfig::default();
        let m =
            mean_ms(DelayConfig { model: DelayModelKind::Exponential, base_ms: 1.0, mean_ms: 50.0, ..base.clone() });
        assert!((m - 51.0).abs() < 0.5, "{m}");
        // NetFI 4G: 15 + 0.8·10 + 0.2·149.25 = 52.85 ms.
        let m = mean_ms(DelayConfig {
            model: DelayModelKind::Hyperexponential,
            base_ms: 15.0,
            weights: vec![0.8, 0.2],
            rates_per_ms: vec![0.1, 0.0067],
            ..base.clone()
        });
        let expect = 15.0 + 0.8 * 10.0 + 0.2 / 0.0067;
        assert!((m - expect).abs() / expect < 0.02, "{m} vs {expect}");
        let m = mean_ms(DelayConfig { model: DelayModelKind::Uniform, base_ms: 5.0, jitter_ms: 2.0, ..base.clone() });
        assert!((m - 5.0).abs() < 0.02, "{m}");
        let m = mean_ms(DelayConfig { model: DelayModelKind::Normal, base_ms: 20.0, jitter_ms: 2.0, ..base.clone() });
        assert!((m - 20.0).abs() < 0.02, "{m}");
        let m = mean_ms(DelayConfig { model: DelayModelKind::Constant, base_ms: 3.0, ..base });
        assert!((m - 3.0).abs() < 1e-9, "{m}");
    }
}
