//! Loss processes: each decides, packet by packet, whether the packet is lost.
//!
//! - Bernoulli: independent loss with probability `p`.
//! - Gilbert–Elliott: tc-netem's `loss_gilb_ell`. The state changes first (Good → Bad with
//!   `p`, Bad → Good with `r`), then the packet is lost with the *previous* state's loss
//!   probability, as the kernel does.
//! - netem 4-state: tc-netem's `loss_4state` (states 1 = transmitted in gap, 2 = transmitted
//!   in burst, 3 = lost in burst, 4 = isolated loss in gap), one uniform draw per packet.
//! - Markov/Lomax (the paper's eq. 7–8): whenever no burst is in progress, the chain steps
//!   and a burst length `X = λ_s((1−U)^(−1/ν_s) − 1)` is drawn in the new state; a real `X`
//!   becomes `n = ⌊X⌋` packets (capped): `n = 0` delivers the packet, `n ≥ 1` drops it and
//!   the next `n − 1`. So `P(burst starts | s) = (λ_s / (1 + λ_s))^{ν_s}`.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::profile::{LossConfig, Netem4StateParams};

/// Draws a Lomax(ν, λ) sample by inverse transform (eq. 8).
pub fn lomax_sample(u: f64, shape_nu: f64, scale_lambda: f64) -> f64 {
    scale_lambda * ((1.0 - u).powf(-1.0 / shape_nu) - 1.0)
}

/// Markov/Lomax chain states.
pub const MARKOV_STATES: [&str; 4] = ["good", "bad", "intermediate1", "intermediate2"];

/// A loss process and its state.
pub enum LossProcess {
    None,
    Bernoulli { p: f64 },
    GilbertElliott { p: f64, r: f64, loss_bad: f64, loss_good: f64, bad: bool },
    Netem4State { q: Netem4StateParams, state: u8 },
    MarkovLomax(Box<MarkovLomax>),
}

pub struct MarkovLomax {
    pub transition: [[f64; 4]; 4],
    pub shape: [f64; 4],
    pub scale: [f64; 4],
    pub max_burst: u64,
    pub state: usize,
    pub burst_left: u64,
}

impl LossProcess {
    pub fn new(cfg: &LossConfig) -> Self {
        match cfg {
            LossConfig::None => Self::None,
            LossConfig::Bernoulli { p } => Self::Bernoulli { p: *p },
            LossConfig::GilbertElliott { p, r, loss_bad, loss_good } => {
                Self::GilbertElliott { p: *p, r: *r, loss_bad: *loss_bad, loss_good: *loss_good, bad: false }
            }
            LossConfig::Netem4state { p13, p31, p32, p23, p14 } => {
                Self::Netem4State { q: Netem4StateParams::with_defaults(*p13, *p31, *p32, *p23, *p14), state: 1 }
            }
            LossConfig::MarkovLomax { transition, lomax_shape, lomax_scale, max_burst_packets } => {
                Self::MarkovLomax(Box::new(MarkovLomax {
                    transition: *transition,
                    shape: *lomax_shape,
                    scale: *lomax_scale,
                    max_burst: *max_burst_packets,
                    state: 0,
                    burst_left: 0,
                }))
            }
        }
    }

    /// Decides the fate of the next packet: `true` = lost.
    pub fn lose(&mut self, rng: &mut ChaCha8Rng) -> bool {
        match self {
            Self::None => false,
            Self::Bernoulli { p } => rng.random::<f64>() < *p,
            Self::GilbertElliott { p, r, loss_bad, loss_good, bad } => {
                let was_bad = *bad;
                let u: f64 = rng.random();
                if was_bad {
                    if u < *r {
                        *bad = false;
                    }
                } else if u < *p {
                    *bad = true;
                }
                let loss_p = if was_bad { *loss_bad } else { *loss_good };
                rng.random::<f64>() < loss_p
            }
            Self::Netem4State { q, state } => {
                let u: f64 = rng.random();
                match *state {
                    1 => {
                        if u < q.p14 {
                            *state = 4;
                            true
                        } else if u < q.p13 + q.p14 {
                            *state = 3;
                            true
                        } else {
                            false
                        }
                    }
                    2 => {
                        if u < q.p23 {
                            *state = 3;
                            true
                        } else {
                            false
                        }
                    }
                    3 => {
                        if u < q.p32 {
                            *state = 2;
                            false
                        } else if u < q.p31 + q.p32 {
                            *state = 1;
                            false
                        } else {
                            true
                        }
                    }
                    _ => {
                        *state = 1;
                        false
                    }
                }
            }
            Self::MarkovLomax(m) => {
                if m.burst_left > 0 {
                    m.burst_left -= 1;
                    return true;
                }
                let u: f64 = rng.random();
                let mut acc = 0.0;
                let mut next = 3;
                for (j, p) in m.transition[m.state].iter().enumerate() {
                    acc += p;
                    if u < acc {
                        next = j;
                        break;
                    }
                }
                m.state = next;
                let x = lomax_sample(rng.random(), m.shape[next], m.scale[next]);
                let n = if x.is_finite() { (x.floor() as u64).min(m.max_burst) } else { m.max_burst };
                if n == 0 {
                    false
                } else {
                    m.burst_left = n - 1;
                    true
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn loss_rate(cfg: &LossConfig, n: u64, seed: u64) -> f64 {
        let mut p = LossProcess::new(cfg);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n).filter(|_| p.lose(&mut rng)).count() as f64 / n as f64
    }

    #[test]
    fn lomax_inverse_transform_matches_its_cdf() {
        for &(nu, lambda) in &[(1.5, 4.0), (3.0, 0.05), (2.0, 1.0)] {
            for &u in &[0.0, 0.1, 0.5, 0.9, 0.999] {
                let x = lomax_sample(u, nu, lambda);
                let cdf = 1.0 - (lambda / (x + lambda)).powf(nu);
                assert!((cdf - u).abs() < 1e-9, "ν={nu} λ={lambda} u={u}");
            }
        }
    }

    #[test]
    fn lomax_empirical_mean_is_lambda_over_nu_minus_one() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for &(nu, lambda) in &[(3.0, 2.0), (4.0, 0.5), (2.5, 6.0)] {
            let n = 1_000_000;
            let mean: f64 = (0..n).map(|_| lomax_sample(rng.random(), nu, lambda)).sum::<f64>() / n as f64;
            let expect = lambda / (nu - 1.0);
            assert!((mean - expect).abs() / expect < 0.02, "ν={nu} λ={lambda}: mean {mean}, expected {expect}");
        }
    }

    #[test]
    fn netem_4state_matches_its_stationary_loss() {
        for (p13, p31, p32, p23, p14) in
            [(0.02, 0.3, 0.1, 0.05, 0.01), (0.05, 0.5, 0.2, 0.3, 0.0), (0.01, 0.1, 0.0, 1.0, 0.02)]
        {
            let cfg = LossConfig::Netem4state { p13, p31: Some(p31), p32: Some(p32), p23: Some(p23), p14: Some(p14) };
            let closed = Netem4StateParams::with_defaults(p13, Some(p31), Some(p32), Some(p23), Some(p14))
                .stationary_loss()
                .unwrap();
            let measured = loss_rate(&cfg, 2_000_000, 3);
            assert!((measured - closed).abs() < 0.005, "{p13} {p31} {p32} {p23} {p14}: {measured} vs {closed}");
        }
    }

    #[test]
    fn gilbert_elliott_matches_its_stationary_loss() {
        // π_bad = p / (p + r); loss = π_bad·loss_bad + π_good·loss_good.
        let (p, r, lb, lg) = (0.02, 0.2, 0.8, 0.01);
        let cfg = LossConfig::GilbertElliott { p, r, loss_bad: lb, loss_good: lg };
        let pi_bad = p / (p + r);
        let expect = pi_bad * lb + (1.0 - pi_bad) * lg;
        let measured = loss_rate(&cfg, 2_000_000, 5);
        assert!((measured - expect).abs() < 0.005, "{measured} vs {expect}");
    }
}
