//! The impairment pipeline: outage → loss → delay, per packet, in virtual or real time.
//!
//! Sans-IO: [`Pipeline::process`] takes the packet's arrival time and returns a [`Verdict`];
//! the same code runs in the live relay and in offline simulation. Deterministic by seed.
//!
//! ## Markov / Lomax loss (the paper's eq. 7–8)
//!
//! The chain has four states (Good, Bad, Intermediate1, Intermediate2). Whenever no burst is
//! in progress, the chain takes one step with the transition matrix, and a burst length
//! `X = λ_s((1−U)^(−1/ν_s) − 1)` is drawn from the new state's Lomax distribution. A real
//! `X` becomes a packet count as `n = ⌊X⌋` (capped at `max_burst_packets`): `n = 0` delivers the
//! packet, `n ≥ 1` drops it and the next `n − 1`. Hence `P(loss starts | state s) =
//! P(X ≥ 1) = (λ_s / (1 + λ_s))^{ν_s}`.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::profile::{DelayModelKind, LossConfig, Profile};

/// Why a packet was dropped.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum DropCause {
    Loss,
    Outage,
}

/// What happens to one packet.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Verdict {
    Drop(DropCause),
    /// Release at this time (same clock as the arrival time).
    Deliver {
        release_at_ns: u64,
    },
}

/// Counters and simple statistics of a pipeline.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct PipelineStats {
    pub received: u64,
    pub delivered: u64,
    pub dropped: u64,
    pub dropped_loss: u64,
    pub dropped_outage: u64,
    /// Packets released before one that arrived earlier (only when `in_order` is off).
    pub reordered: u64,
    /// Number of loss bursts (maximal runs of consecutive drops of any cause).
    pub bursts: u64,
    pub mean_burst_length: f64,
    pub loss_rate: f64,
    pub mean_delay_ms: f64,
    pub max_delay_ms: f64,
    #[serde(skip)]
    delay_sum_ms: f64,
    #[serde(skip)]
    in_burst: bool,
}

impl PipelineStats {
    fn record(&mut self, verdict: Verdict, arrival_ns: u64) {
        self.received += 1;
        match verdict {
            Verdict::Drop(cause) => {
                self.dropped += 1;
                match cause {
                    DropCause::Loss => self.dropped_loss += 1,
                    DropCause::Outage => self.dropped_outage += 1,
                }
                if !self.in_burst {
                    self.bursts += 1;
                    self.in_burst = true;
                }
            }
            Verdict::Deliver { release_at_ns } => {
                self.delivered += 1;
                self.in_burst = false;
                let d_ms = release_at_ns.saturating_sub(arrival_ns) as f64 / 1e6;
                self.delay_sum_ms += d_ms;
                self.max_delay_ms = self.max_delay_ms.max(d_ms);
            }
        }
        self.loss_rate = self.dropped as f64 / self.received as f64;
        self.mean_burst_length = if self.bursts > 0 { self.dropped as f64 / self.bursts as f64 } else { 0.0 };
        self.mean_delay_ms = if self.delivered > 0 { self.delay_sum_ms / self.delivered as f64 } else { 0.0 };
    }
}

#[allow(clippy::large_enum_variant)] // one per pipeline
enum LossState {
    None,
    Bernoulli {
        p: f64,
    },
    MarkovLomax {
        transition: [[f64; 4]; 4],
        shape: [f64; 4],
        scale: [f64; 4],
        max_burst: u64,
        state: usize,
        burst_left: u64,
    },
}

/// Draws a Lomax(ν, λ) sample by inverse transform (eq. 8).
pub fn lomax_sample(u: f64, shape_nu: f64, scale_lambda: f64) -> f64 {
    scale_lambda * ((1.0 - u).powf(-1.0 / shape_nu) - 1.0)
}

/// The per-packet impairment pipeline.
pub struct Pipeline {
    loss: LossState,
    delay_model: DelayModelKind,
    base_delay_ns: f64,
    mean_delay_ns: f64,
    in_order: bool,
    outages_ns: Vec<(u64, u64)>,
    first_arrival_ns: Option<u64>,
    last_release_ns: u64,
    loss_rng: ChaCha8Rng,
    delay_rng: ChaCha8Rng,
    stats: PipelineStats,
}

impl Pipeline {
    /// Builds the pipeline of a validated profile.
    pub fn new(profile: &Profile) -> Self {
        let loss = match &profile.loss {
            LossConfig::None => LossState::None,
            LossConfig::Bernoulli { p } => LossState::Bernoulli { p: *p },
            LossConfig::MarkovLomax { transition, lomax_shape, lomax_scale, max_burst_packets } => {
                LossState::MarkovLomax {
                    transition: *transition,
                    shape: *lomax_shape,
                    scale: *lomax_scale,
                    max_burst: *max_burst_packets,
                    state: 0,
                    burst_left: 0,
                }
            }
        };
        let outages_ns = profile
            .outage
            .iter()
            .map(|o| ((o.start_s * 1e9) as u64, ((o.start_s + o.duration_s) * 1e9) as u64))
            .collect();
        // Independent streams for loss and delay, so changing the delay model does not change
        // which packets are lost.
        Self {
            loss,
            delay_model: profile.delay.model,
            base_delay_ns: profile.delay.base_ms * 1e6,
            mean_delay_ns: profile.delay.mean_ms * 1e6,
            in_order: profile.delay.in_order,
            outages_ns,
            first_arrival_ns: None,
            last_release_ns: 0,
            loss_rng: ChaCha8Rng::seed_from_u64(profile.seed),
            delay_rng: ChaCha8Rng::seed_from_u64(profile.seed ^ 0x9E37_79B9_7F4A_7C15),
            stats: PipelineStats::default(),
        }
    }

    pub fn stats(&self) -> &PipelineStats {
        &self.stats
    }

    /// Time of the first packet (outage schedule origin), if any arrived.
    pub fn first_arrival_ns(&self) -> Option<u64> {
        self.first_arrival_ns
    }

    /// Decides the fate of a packet arriving at `arrival_ns`.
    pub fn process(&mut self, arrival_ns: u64) -> Verdict {
        let origin = *self.first_arrival_ns.get_or_insert(arrival_ns);
        let since = arrival_ns.saturating_sub(origin);
        let verdict = if self.outages_ns.iter().any(|&(a, b)| since >= a && since < b) {
            Verdict::Drop(DropCause::Outage)
        } else if self.lose() {
            Verdict::Drop(DropCause::Loss)
        } else {
            Verdict::Deliver { release_at_ns: self.release_time(arrival_ns) }
        };
        self.stats.record(verdict, arrival_ns);
        verdict
    }

    fn lose(&mut self) -> bool {
        match &mut self.loss {
            LossState::None => false,
            LossState::Bernoulli { p } => self.loss_rng.random::<f64>() < *p,
            LossState::MarkovLomax { transition, shape, scale, max_burst, state, burst_left } => {
                if *burst_left > 0 {
                    *burst_left -= 1;
                    return true;
                }
                let u: f64 = self.loss_rng.random();
                let row = &transition[*state];
                let mut acc = 0.0;
                let mut next = 3;
                for (j, p) in row.iter().enumerate() {
                    acc += p;
                    if u < acc {
                        next = j;
                        break;
                    }
                }
                *state = next;
                let x = lomax_sample(self.loss_rng.random(), shape[next], scale[next]);
                let n = if x.is_finite() { (x.floor() as u64).min(*max_burst) } else { *max_burst };
                if n == 0 {
                    false
                } else {
                    *burst_left = n - 1;
                    true
                }
            }
        }
    }

    fn release_time(&mut self, arrival_ns: u64) -> u64 {
        let delay_ns = match self.delay_model {
            DelayModelKind::None => 0.0,
            DelayModelKind::Constant => self.base_delay_ns,
            DelayModelKind::Exponential => {
                let u: f64 = self.delay_rng.random();
                self.base_delay_ns - self.mean_delay_ns * (1.0 - u).ln()
            }
        };
        let mut release = arrival_ns.saturating_add(delay_ns.max(0.0) as u64);
        if self.in_order {
            release = release.max(self.last_release_ns);
        } else if release < self.last_release_ns {
            self.stats.reordered += 1;
        }
        self.last_release_ns = self.last_release_ns.max(release);
        release
    }
}

/// Runs `packets` packets sent every `period_ns` through the pipeline in virtual time.
pub fn simulate(profile: &Profile, packets: u64, period_ns: u64) -> PipelineStats {
    let mut p = Pipeline::new(profile);
    for i in 0..packets {
        p.process(i * period_ns);
    }
    p.stats().clone()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::profile::{DelayConfig, OutageConfig};

    fn markov_profile(seed: u64) -> Profile {
        Profile {
            seed,
            loss: LossConfig::MarkovLomax {
                transition: [
                    [0.97, 0.01, 0.01, 0.01],
                    [0.10, 0.80, 0.05, 0.05],
                    [0.10, 0.05, 0.80, 0.05],
                    [0.10, 0.05, 0.05, 0.80],
                ],
                lomax_shape: [3.0, 1.5, 2.0, 2.0],
                lomax_scale: [0.05, 4.0, 0.5, 1.0],
                max_burst_packets: 100_000,
            },
            ..Default::default()
        }
    }

    #[test]
    fn lomax_inverse_transform_matches_its_cdf() {
        // F(x) = 1 − (λ/(x+λ))^ν, so F(lomax_sample(u)) = u.
        for &(nu, lambda) in &[(1.5, 4.0), (3.0, 0.05), (2.0, 1.0)] {
            for &u in &[0.0, 0.1, 0.5, 0.9, 0.999] {
                let x = lomax_sample(u, nu, lambda);
                let cdf = 1.0 - (lambda / (x + lambda)).powf(nu);
                assert!((cdf - u).abs() < 1e-9, "ν={nu} λ={lambda} u={u}");
            }
        }
    }

    #[test]
    fn bernoulli_loss_rate_matches_p() {
        let prof = Profile { seed: 1, loss: LossConfig::Bernoulli { p: 0.25 }, ..Default::default() };
        let s = simulate(&prof, 200_000, 2_000_000);
        assert!((s.loss_rate - 0.25).abs() < 0.005, "{}", s.loss_rate);
        // Independent loss: mean burst length 1/(1−p) ≈ 1.33.
        assert!((s.mean_burst_length - 1.0 / 0.75).abs() < 0.05, "{}", s.mean_burst_length);
    }

    #[test]
    fn markov_lomax_is_bursty_and_deterministic() {
        let a = simulate(&markov_profile(5), 200_000, 2_000_000);
        let b = simulate(&markov_profile(5), 200_000, 2_000_000);
        let c = simulate(&markov_profile(6), 200_000, 2_000_000);
        assert_eq!(a, b, "same seed, same run");
        assert_ne!(a.dropped, c.dropped, "another seed, another run");
        assert!(a.loss_rate > 0.01 && a.loss_rate < 0.9, "{}", a.loss_rate);
        // Bursts are much longer than independent loss at the same rate would give.
        let bernoulli_burst = 1.0 / (1.0 - a.loss_rate);
        assert!(a.mean_burst_length > 2.0 * bernoulli_burst, "{} vs {}", a.mean_burst_length, bernoulli_burst);
    }

    #[test]
    fn outage_drops_everything_in_its_window_only() {
        let prof = Profile { outage: vec![OutageConfig { start_s: 1.0, duration_s: 3.0 }], ..Default::default() };
        let mut p = Pipeline::new(&prof);
        let ms = 1_000_000u64;
        let t0 = 5_000 * ms; // origin = first packet, not zero
        assert!(matches!(p.process(t0), Verdict::Deliver { .. }));
        assert!(matches!(p.process(t0 + 999 * ms), Verdict::Deliver { .. }));
        assert_eq!(p.process(t0 + 1_000 * ms), Verdict::Drop(DropCause::Outage));
        assert_eq!(p.process(t0 + 3_999 * ms), Verdict::Drop(DropCause::Outage));
        assert!(matches!(p.process(t0 + 4_000 * ms), Verdict::Deliver { .. }));
        assert_eq!(p.stats().dropped_outage, 2);
    }

    #[test]
    fn exponential_delay_mean_and_in_order() {
        let mut prof = Profile {
            seed: 9,
            delay: DelayConfig { model: DelayModelKind::Exponential, base_ms: 1.0, mean_ms: 5.0, in_order: false },
            ..Default::default()
        };
        let s = simulate(&prof, 100_000, 1_000_000);
        assert!((s.mean_delay_ms - 6.0).abs() < 0.2, "{}", s.mean_delay_ms);
        assert!(s.reordered > 0);
        prof.delay.in_order = true;
        let mut p = Pipeline::new(&prof);
        let mut last = 0;
        for i in 0..10_000u64 {
            if let Verdict::Deliver { release_at_ns } = p.process(i * 1_000_000) {
                assert!(release_at_ns >= last, "in_order released out of order");
                assert!(release_at_ns >= i * 1_000_000 + 1_000_000, "base delay not applied");
                last = release_at_ns;
            }
        }
        assert_eq!(p.stats().reordered, 0);
    }
}
