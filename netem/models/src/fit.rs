//! Fitting the Markov/Lomax chain to a target loss rate (and optionally a mean burst
//! length): Monte-Carlo simulation of the chain plus differential evolution (DE/rand/1/bin)
//! over the eight Lomax parameters (ν_i, λ_i), searched in log space, with the transition
//! matrix held at [`default_transition`].
//!
//! Every candidate is simulated on the same packets with the same seed (common random
//! numbers), so the objective is smooth enough for DE. A candidate that meets the tolerance
//! on `packets_per_eval` packets is verified on `verify_packets` packets with another seed;
//! the fit ends when verification holds. Deterministic by seed.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use thiserror::Error;

use crate::pipeline::simulate;
use crate::profile::{LossConfig, MarkovSemantics, Profile};

/// The transition matrix held fixed while fitting (rows/columns: Good, Bad, Intermediate1,
/// Intermediate2). Good is sticky (mean sojourn ≈ 17 steps); each other state returns to
/// Good with probability 0.4 per step. The Lomax parameters, not the matrix, shape the loss.
pub fn default_transition() -> [[f64; 4]; 4] {
    [[0.94, 0.02, 0.02, 0.02], [0.40, 0.50, 0.05, 0.05], [0.40, 0.05, 0.50, 0.05], [0.40, 0.05, 0.05, 0.50]]
}

#[derive(Clone, Debug)]
pub struct FitOptions {
    /// Target loss rate, fraction in (0, 1).
    pub target_loss: f64,
    /// Target mean burst length, packets (≥ 1), if any.
    pub mean_burst: Option<f64>,
    pub seed: u64,
    pub transition: [[f64; 4]; 4],
    /// The reading of eq. 7–8 the fitted profile is for (its `[loss] semantics`).
    pub semantics: MarkovSemantics,
    /// `paper_code` only: the per-state burst-start probability, held fixed while the
    /// Pareto parameters are fitted.
    pub burst_start_probability: Option<[f64; 4]>,
    /// Cap on one burst, packets (a burst of 2 s or more is an outage, modelled separately).
    pub max_burst_packets: u64,
    pub packets_per_eval: u64,
    pub verify_packets: u64,
    /// Required |measured − target| on the verification run, absolute.
    pub tolerance: f64,
    pub population: usize,
    pub max_generations: usize,
}

impl FitOptions {
    pub fn new(target_loss: f64, mean_burst: Option<f64>, seed: u64) -> Self {
        Self {
            target_loss,
            mean_burst,
            seed,
            transition: default_transition(),
            semantics: MarkovSemantics::Ours,
            burst_start_probability: None,
            max_burst_packets: 1000,
            packets_per_eval: 200_000,
            verify_packets: 1_000_000,
            tolerance: 0.005,
            population: 24,
            max_generations: 200,
        }
    }
}

#[derive(Clone, Debug)]
pub struct FitOutcome {
    /// The fitted profile (loss only, seed = the fit's seed).
    pub profile: Profile,
    /// Measured on the verification run.
    pub measured_loss: f64,
    pub measured_mean_burst: f64,
    pub generations: usize,
    pub evaluations: usize,
}

#[derive(Debug, Error)]
pub enum FitError {
    #[error("--target-loss must be in (0, 1), got {0}")]
    BadTarget(f64),
    #[error("--mean-burst must be ≥ 1 packet, got {0}")]
    BadBurst(f64),
    #[error("no fit within {tolerance} of {target} after {generations} generations (best measured {best})")]
    NoConvergence { target: f64, tolerance: f64, generations: usize, best: f64 },
}

const LN_SHAPE: (f64, f64) = (0.048_790_164_169_432, 2.484_906_649_788_000_4); // ln 1.05, ln 12
const LN_SCALE: (f64, f64) = (-6.907_755_278_982_137, 4.094_344_562_222_1); // ln 0.001, ln 60

fn profile_of(x: &[f64; 8], o: &FitOptions, seed: u64) -> Profile {
    let mut shape = [0.0; 4];
    let mut scale = [0.0; 4];
    for i in 0..4 {
        shape[i] = x[i].exp();
        scale[i] = x[4 + i].exp();
    }
    Profile {
        seed,
        loss: LossConfig::MarkovLomax {
            transition: o.transition,
            lomax_shape: shape,
            lomax_scale: scale,
            max_burst_packets: o.max_burst_packets,
            semantics: o.semantics,
            burst_start_probability: o.burst_start_probability,
        },
        ..Default::default()
    }
}

fn cost(x: &[f64; 8], o: &FitOptions) -> (f64, f64, f64) {
    let r = simulate(&profile_of(x, o, o.seed), o.packets_per_eval, 1_000_000);
    let e_loss = (r.loss_rate - o.target_loss) / o.target_loss;
    let e_burst = o.mean_burst.map_or(0.0, |b| (r.mean_burst_length - b) / b);
    (e_loss * e_loss + 0.25 * e_burst * e_burst, r.loss_rate, r.mean_burst_length)
}

fn meets(o: &FitOptions, loss: f64, burst: f64, tol: f64) -> bool {
    (loss - o.target_loss).abs() <= tol && o.mean_burst.is_none_or(|b| ((burst - b) / b).abs() <= 0.1)
}

/// Runs the fit; `progress(generation, best_loss)` is called once per generation.
pub fn fit(o: &FitOptions, mut progress: impl FnMut(usize, f64)) -> Result<FitOutcome, FitError> {
    if !(o.target_loss > 0.0 && o.target_loss < 1.0) {
        return Err(FitError::BadTarget(o.target_loss));
    }
    if let Some(b) = o.mean_burst {
        if !(b >= 1.0 && b.is_finite()) {
            return Err(FitError::BadBurst(b));
        }
    }
    let mut rng = ChaCha8Rng::seed_from_u64(o.seed ^ 0xD1B5_4A32_D192_ED03);
    let bounds = |i: usize| if i < 4 { LN_SHAPE } else { LN_SCALE };
    let n = o.population.max(8);
    let mut pop: Vec<[f64; 8]> = (0..n)
        .map(|_| std::array::from_fn(|i| bounds(i).0 + rng.random::<f64>() * (bounds(i).1 - bounds(i).0)))
        .collect();
    let mut scores: Vec<(f64, f64, f64)> = pop.iter().map(|x| cost(x, o)).collect();
    let mut evaluations = n;
    let mut best_measured = f64::NAN;
    for generation in 1..=o.max_generations {
        for i in 0..n {
            let pick = |rng: &mut ChaCha8Rng| loop {
                let k = rng.random_range(0..n);
                if k != i {
                    return k;
                }
            };
            let (a, b, c) = (pick(&mut rng), pick(&mut rng), pick(&mut rng));
            let forced = rng.random_range(0..8);
            let mut trial = pop[i];
            for d in 0..8 {
                if d == forced || rng.random::<f64>() < 0.9 {
                    let v = pop[a][d] + 0.6 * (pop[b][d] - pop[c][d]);
                    let (lo, hi) = bounds(d);
                    trial[d] = if v < lo || v > hi { lo + rng.random::<f64>() * (hi - lo) } else { v };
                }
            }
            let s = cost(&trial, o);
            evaluations += 1;
            if s.0 <= scores[i].0 {
                pop[i] = trial;
                scores[i] = s;
            }
        }
        let (bi, best) = scores
            .iter()
            .enumerate()
            .min_by(|x, y| x.1 .0.total_cmp(&y.1 .0))
            .map(|(i, s)| (i, *s))
            .unwrap_or((0, scores[0]));
        progress(generation, best.1);
        best_measured = best.1;
        if meets(o, best.1, best.2, o.tolerance / 2.0) {
            let check = simulate(&profile_of(&pop[bi], o, o.seed.wrapping_add(1)), o.verify_packets, 1_000_000);
            evaluations += 1;
            if meets(o, check.loss_rate, check.mean_burst_length, o.tolerance) {
                return Ok(FitOutcome {
                    profile: profile_of(&pop[bi], o, o.seed),
                    measured_loss: check.loss_rate,
                    measured_mean_burst: check.mean_burst_length,
                    generations: generation,
                    evaluations,
                });
            }
        }
    }
    Err(FitError::NoConvergence {
        target: o.target_loss,
        tolerance: o.tolerance,
        generations: o.max_generations,
        best: best_measured,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fits_a_target_and_is_deterministic() {
        let mut o = FitOptions::new(0.10, None, 3);
        o.packets_per_eval = 20_000;
        o.verify_packets = 100_000;
        o.tolerance = 0.01;
        o.population = 12;
        let a = fit(&o, |_, _| {}).expect("fit");
        assert!((a.measured_loss - 0.10).abs() <= 0.01, "{}", a.measured_loss);
        let b = fit(&o, |_, _| {}).expect("fit");
        assert_eq!(a.profile, b.profile, "same seed, same fit");
        // The fitted profile measures the same on a fresh run.
        let check = simulate(&a.profile, 200_000, 1_000_000);
        assert!((check.loss_rate - 0.10).abs() <= 0.015, "{}", check.loss_rate);
        assert!(matches!(fit(&FitOptions::new(1.5, None, 0), |_, _| {}), Err(FitError::BadTarget(_))));
    }
}
