//! Loss processes: each decides, packet by packet, whether the packet is lost.
//!
//! - Bernoulli: independent loss with probability `p`.
//! - Gilbert–Elliott: tc-netem's `loss_gilb_ell`. The state changes first (Good → Bad with
//!   `p`, Bad → Good with `r`), then the packet is lost with the *previous* state's loss
//!   probability, as the kernel does.
//! - netem 4-state: tc-netem's `loss_4state` (states 1 = transmitted in gap, 2 = transmitted
//!   in burst, 3 = lost in burst, 4 = isolated loss in gap), one uniform draw per packet.
//! - Markov/Lomax (the paper's eq. 7–8), in one of three readings (`[loss] semantics`,
//!   [`MarkovSemantics`]); `X = λ_s((1−U)^(−1/ν_s) − 1)` is a Lomax draw in state `s`:
//!   - `ours`: whenever no burst is in progress, the chain steps and `X` is drawn in the new
//!     state; `n = ⌊X⌋` (capped): `n = 0` delivers the packet, `n ≥ 1` drops it and the next
//!     `n − 1`. So `P(burst starts | s) = (λ_s / (1 + λ_s))^{ν_s}`, and bursts may follow
//!     each other back to back.
//!   - `netfi` (NetFI's `GE_Pareto_BLL`): the chain steps on every packet; with no burst
//!     pending `n = ⌊X⌋` is drawn in the current state; the packets are dropped `n` times,
//!     then exactly one passes (`n = 0`: this one passes).
//!   - `paper_code` (the paper's `network/interception.py`): the chain steps on every packet;
//!     with no burst pending the packet starts one with probability `p_s` and is dropped, and
//!     so are the next `⌊X + λ_s⌋` (a Pareto type I draw with shape `ν_s`, scale `λ_s`).

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::profile::{LossConfig, MarkovSemantics, Netem4StateParams};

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
    pub semantics: MarkovSemantics,
    /// `paper_code`: per-state burst-start probability.
    pub burst_start: [f64; 4],
    pub state: usize,
    pub burst_left: u64,
    /// `netfi`: the packet after a burst passes.
    pub pass_next: bool,
}

impl MarkovLomax {
    /// One step of the chain.
    fn step(&mut self, rng: &mut ChaCha8Rng) {
        let u: f64 = rng.random();
        let mut acc = 0.0;
        let mut next = 3;
        for (j, p) in self.transition[self.state].iter().enumerate() {
            acc += p;
            if u < acc {
                next = j;
                break;
            }
        }
        self.state = next;
    }

    /// `⌊X⌋` (capped) of a Lomax draw in the current state, plus `shift_by_scale · λ_s`
    /// inside the floor (a Pareto type I draw).
    fn burst_draw(&self, rng: &mut ChaCha8Rng, pareto_type_one: bool) -> u64 {
        let s = self.state;
        let lomax = lomax_sample(rng.random(), self.shape[s], self.scale[s]);
        let x = if pareto_type_one { lomax + self.scale[s] } else { lomax };
        if x.is_finite() {
            (x.floor() as u64).min(self.max_burst)
        } else {
            self.max_burst
        }
    }

    fn lose(&mut self, rng: &mut ChaCha8Rng) -> bool {
        match self.semantics {
            MarkovSemantics::Ours => {
                if self.burst_left > 0 {
                    self.burst_left -= 1;
                    return true;
                }
                self.step(rng);
                match self.burst_draw(rng, false) {
                    0 => false,
                    n => {
                        self.burst_left = n - 1;
                        true
                    }
                }
            }
            MarkovSemantics::Netfi => {
                self.step(rng);
                if self.burst_left == 0 && !self.pass_next {
                    self.burst_left = self.burst_draw(rng, false);
                    self.pass_next = true;
                }
                if self.burst_left > 0 {
                    self.burst_left -= 1;
                    true
                } else {
                    self.pass_next = false;
                    false
                }
            }
            MarkovSemantics::PaperCode => {
                self.step(rng);
                if self.burst_left > 0 {
                    self.burst_left -= 1;
                    return true;
                }
                if rng.random::<f64>() < self.burst_start[self.state] {
                    self.burst_left = self.burst_draw(rng, true);
                    return true;
                }
                false
            }
        }
    }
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
            LossConfig::MarkovLomax {
                transition,
                lomax_shape,
                lomax_scale,
                max_burst_packets,
                semantics,
                burst_start_probability,
            } => Self::MarkovLomax(Box::new(MarkovLomax {
                transition: *transition,
                shape: *lomax_shape,
                scale: *lomax_scale,
                max_burst: *max_burst_packets,
                semantics: *semantics,
                burst_start: burst_start_probability.unwrap_or([0.0; 4]),
                state: 0,
                burst_left: 0,
                pass_next: false,
            })),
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
            Self::MarkovLomax(m) => m.lose(rng),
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

    /// A chain that stays in Good, with Good's burst parameters (ν, λ) under `semantics`.
    fn one_state(nu: f64, lambda: f64, semantics: MarkovSemantics, start: Option<f64>) -> LossConfig {
        LossConfig::MarkovLomax {
            transition: [[1.0, 0.0, 0.0, 0.0]; 4],
            lomax_shape: [nu; 4],
            lomax_scale: [lambda; 4],
            max_burst_packets: 1000,
            semantics,
            burst_start_probability: start.map(|p| [p; 4]),
        }
    }

    /// `E[min(⌊X⌋, cap)] = Σ_{k=1..cap} P(X ≥ k)` for X = Lomax(ν, λ) + shift.
    fn mean_floor(nu: f64, lambda: f64, shift: f64, cap: u64) -> f64 {
        (1..=cap)
            .map(|k| {
                let x = k as f64 - shift;
                if x <= 0.0 {
                    1.0
                } else {
                    (lambda / (x + lambda)).powf(nu)
                }
            })
            .sum()
    }

    #[test]
    fn each_semantics_matches_its_closed_form_on_a_one_state_chain() {
        for (nu, lambda) in [(2.5, 1.5), (3.0, 4.0), (1.8, 0.4)] {
            let en = mean_floor(nu, lambda, 0.0, 1000);
            // ours: a draw consumes max(n, 1) packets and loses n of them.
            let p0 = 1.0 - (lambda / (1.0 + lambda)).powf(nu);
            let ours = en / (en + p0);
            // netfi: a draw loses n packets, then one passes.
            let netfi = en / (en + 1.0);
            // paper_code: after a pass, each packet starts a burst with probability p; a burst
            // loses 1 + ⌊Pareto I⌋ packets; between bursts (1 − p) / p packets pass.
            let p = 0.05;
            let burst = 1.0 + mean_floor(nu, lambda, lambda, 1000);
            let paper = burst / (burst + (1.0 - p) / p);
            for (semantics, start, want) in [
                (MarkovSemantics::Ours, None, ours),
                (MarkovSemantics::Netfi, None, netfi),
                (MarkovSemantics::PaperCode, Some(p), paper),
            ] {
                let got = loss_rate(&one_state(nu, lambda, semantics, start), 2_000_000, 9);
                assert!((got - want).abs() < 0.01 * want.max(0.1), "{semantics:?} ν={nu} λ={lambda}: {got} vs {want}");
            }
        }
    }

    /// The shipped 25 % profile (fitted under `ours`) read under NetFI's rule loses about
    /// 17 %: a burst can no longer follow a burst.
    #[test]
    fn the_shipped_25_percent_profile_loses_less_under_netfi() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/netem/loss-25.toml");
        let profile = crate::profile::Profile::load(std::path::Path::new(path)).unwrap();
        let LossConfig::MarkovLomax { transition, lomax_shape, lomax_scale, max_burst_packets, .. } = profile.loss
        else {
            panic!("loss-25.toml is not markov_lomax")
        };
        let with = |semantics| LossConfig::MarkovLomax {
            transition,
            lomax_shape,
            lomax_scale,
            max_burst_packets,
            semantics,
            burst_start_probability: None,
        };
        let ours = loss_rate(&with(MarkovSemantics::Ours), 1_000_000, 2);
        let netfi = loss_rate(&with(MarkovSemantics::Netfi), 1_000_000, 2);
        assert!((ours - 0.25).abs() < 0.01, "ours {ours}");
        assert!((0.14..0.20).contains(&netfi), "netfi {netfi}");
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
