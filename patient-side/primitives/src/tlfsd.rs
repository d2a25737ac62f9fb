//! Learning from successful and failed demonstrations (TLFSD, Hertel & Ahmadzadeh 2021, the
//! paper's [46]), in the channels of [`crate::shape`].
//!
//! **Encoding.** The successful demonstrations of an MP, as points `(phase, channels)`, are
//! encoded as a Gaussian mixture ([`TlfsdConfig::components`] full-covariance components, EM
//! from a split of the phase into equal parts, so no seed); Gaussian mixture regression then
//! gives the mean trajectory and its variance at every phase: the *success tube*. The failed
//! demonstrations, when there are at least [`TlfsdConfig::min_failures`], give a *failure tube*
//! the same way.
//!
//! **Reproduction** from a start to a goal is the path `x` (one channel vector per frame, the
//! first and last fixed to the start's and the goal's channels) that minimises
//!
//! `Σₖ Σⱼ (xₖⱼ − μˢₖⱼ)² / vˢₖⱼ  +  λ Σₖ Σⱼ (Δ²xₖⱼ)² / (h⁴ v̄ⱼ)  +  γ Σₖ exp(−½ Σⱼ (xₖⱼ − μᶠₖⱼ)² / (vᶠₖⱼ + vˢₖⱼ))`:
//!
//! stay where the successes were (weighted by how consistent they were there), be smooth
//! (second differences over the phase step `h`, in units of each channel's mean variance
//! `v̄ⱼ`), and keep away from where the failures went (a bounded reward for divergence, as the
//! original's). The quadratic part is solved exactly per channel; the failure term by a damped
//! fixed-point iteration on its gradient ([`TlfsdConfig::iterations`]).
//!
//! **Data.** The synthetic set marks failed MPs in `outcomes/` (`teleop_data`'s module docs on
//! the generator); a data set without outcome labels trains TLFSD on successes only, which is
//! then the success tube with its endpoints and smoothness, and the model says so
//! ([`Tlfsd::failures`] = 0).

use nalgebra::{DMatrix, DVector, SMatrix, SVector};
use serde::{Deserialize, Serialize};
use teleop_protocol::pose::ArmPose;

use crate::shape::{Channels, ModelKind, PathModel, References, ShapeData, ShapeFrame, CHANNELS};
use crate::{PrimitiveError, Result};

/// Dimensions of a mixture point: the phase and the channels.
const D: usize = CHANNELS + 1;
type Point = SVector<f64, D>;
type Cov = SMatrix<f64, D, D>;

/// TLFSD's constants (module docs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TlfsdConfig {
    /// Mixture components per tube.
    pub components: usize,
    pub em_iterations: usize,
    /// `λ`, the smoothness weight (phase⁴).
    pub smoothness: f64,
    /// `γ`, the weight of keeping away from the failures, per frame.
    pub failure_weight: f64,
    /// Fewer failed demonstrations than this make no failure tube.
    pub min_failures: usize,
    /// Fixed-point iterations of the failure term.
    pub iterations: usize,
}

impl Default for TlfsdConfig {
    fn default() -> Self {
        Self {
            components: 6,
            em_iterations: 40,
            smoothness: 1e-4,
            failure_weight: 8.0,
            min_failures: 3,
            iterations: 25,
        }
    }
}

/// A mean trajectory and its variance, at evenly spaced phases.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Tube {
    pub mean: Vec<Channels>,
    pub variance: Vec<Channels>,
}

impl Tube {
    /// The tube at phase `t` (linear between its samples).
    fn at(&self, t: f64) -> (Channels, Channels) {
        let last = self.mean.len() - 1;
        let x = t.clamp(0.0, 1.0) * last as f64;
        let i = (x.floor() as usize).min(last.saturating_sub(1));
        let a = x - i as f64;
        let j = (i + 1).min(last);
        let lerp = |v: &[Channels]| std::array::from_fn(|c| v[i][c] * (1.0 - a) + v[j][c] * a);
        (lerp(&self.mean), lerp(&self.variance))
    }

    fn is_finite(&self) -> bool {
        !self.mean.is_empty()
            && self.mean.len() == self.variance.len()
            && self.mean.iter().chain(&self.variance).flatten().all(|v| v.is_finite())
    }
}

/// A learned TLFSD model (module docs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Tlfsd {
    pub cfg: TlfsdConfig,
    pub duration_s: f64,
    pub refs: References,
    pub success: Tube,
    pub failure: Option<Tube>,
    pub successes: usize,
    pub failures: usize,
}

impl Tlfsd {
    /// Encodes the tubes of `data` (module docs).
    pub fn learn(cfg: TlfsdConfig, data: &ShapeData) -> Result<Self> {
        let finite_non_negative = |v: f64| v.is_finite() && v >= 0.0;
        if cfg.components == 0
            || !finite_non_negative(cfg.smoothness)
            || cfg.smoothness == 0.0
            || !finite_non_negative(cfg.failure_weight)
        {
            return Err(PrimitiveError::Config(format!("TLFSD needs components ≥ 1 and smoothness > 0, got {cfg:?}")));
        }
        let set = |ok: bool| -> Vec<&Vec<Channels>> {
            data.demos.iter().zip(&data.succeeded).filter(|(_, s)| **s == ok).map(|(d, _)| d).collect()
        };
        let (good, bad) = (set(true), set(false));
        // Without a success, the failures are all there is to imitate.
        let imitate = if good.is_empty() { &bad } else { &good };
        let success = tube(imitate, data.frames, &cfg);
        let failure = (!good.is_empty() && bad.len() >= cfg.min_failures).then(|| tube(&bad, data.frames, &cfg));
        Ok(Self {
            cfg,
            duration_s: data.duration_s,
            refs: data.refs,
            success,
            failure,
            successes: good.len(),
            failures: bad.len(),
        })
    }

    pub fn validate(&self) -> Result<()> {
        let ok = self.success.is_finite()
            && self.failure.as_ref().is_none_or(Tube::is_finite)
            && self.refs.is_finite()
            && self.duration_s > 0.0
            && self.duration_s.is_finite();
        if ok {
            Ok(())
        } else {
            Err(PrimitiveError::Config("a TLFSD model needs finite tubes of equal length and a duration".into()))
        }
    }

    /// The optimal path in channels, `frames` long, from `a` to `z` (module docs).
    fn reproduce(&self, a: &Channels, z: &Channels, frames: usize) -> Vec<Channels> {
        let n = frames.max(3);
        let h = 1.0 / (n - 1) as f64;
        let phases: Vec<f64> = (0..n).map(|k| k as f64 * h).collect();
        let (mu, var): (Vec<Channels>, Vec<Channels>) = phases.iter().map(|t| self.success.at(*t)).unzip();
        let fail: Option<Vec<(Channels, Channels)>> =
            self.failure.as_ref().map(|f| phases.iter().map(|t| f.at(*t)).collect());
        let solvers: Vec<Option<ChannelSolver>> =
            (0..CHANNELS).map(|c| ChannelSolver::new(&mu, &var, c, self.cfg.smoothness / h.powi(4))).collect();
        let mut x: Vec<Channels> = vec![[0.0; CHANNELS]; n];
        let mut push = vec![[0.0; CHANNELS]; n];
        let rounds = if fail.is_some() { self.cfg.iterations.max(1) } else { 1 };
        for round in 0..rounds {
            let damping = if round == 0 { 1.0 } else { 0.5 };
            for (c, solver) in solvers.iter().enumerate() {
                let column: Vec<f64> = match solver {
                    Some(s) => s.solve(a[c], z[c], &push, c),
                    None => (0..n).map(|k| a[c] + (z[c] - a[c]) * k as f64 * h).collect(),
                };
                for k in 0..n {
                    x[k][c] = if round == 0 { column[k] } else { x[k][c] * (1.0 - damping) + column[k] * damping };
                }
            }
            if let Some(f) = &fail {
                for k in 0..n {
                    // The bump's reach: both tubes' spread (the failures' own is often narrower
                    // than the room the successes leave).
                    let reach: Channels = std::array::from_fn(|c| f[k].1[c] + var[k][c]);
                    let d2: f64 = (0..CHANNELS).map(|c| (x[k][c] - f[k].0[c]).powi(2) / reach[c]).sum();
                    let bump = self.cfg.failure_weight * (-0.5 * d2).exp();
                    // −½ ∂/∂x of γ exp(−½ d²): pushes away from the failure mean.
                    push[k] = std::array::from_fn(|c| 0.5 * bump * (x[k][c] - f[k].0[c]) / reach[c]);
                }
            }
        }
        x
    }
}

/// The quadratic part of one channel's cost, factorised once: `M_II x_I = r_I − M_IB x_B + p_I`.
struct ChannelSolver {
    m: DMatrix<f64>,
    weighted_mean: DVector<f64>,
    interior: nalgebra::Cholesky<f64, nalgebra::Dyn>,
}

impl ChannelSolver {
    fn new(mu: &[Channels], var: &[Channels], c: usize, smoothness: f64) -> Option<Self> {
        let n = mu.len();
        let mean_var = var.iter().map(|v| v[c]).sum::<f64>() / n as f64;
        let mut m = DMatrix::zeros(n, n);
        let mut r = DVector::zeros(n);
        for k in 0..n {
            let w = 1.0 / var[k][c];
            m[(k, k)] += w;
            r[k] = w * mu[k][c];
        }
        let s = smoothness / mean_var;
        for k in 1..n - 1 {
            let idx = [k - 1, k, k + 1];
            let coef = [1.0, -2.0, 1.0];
            for (i, a) in idx.iter().zip(coef) {
                for (j, b) in idx.iter().zip(coef) {
                    m[(*i, *j)] += s * a * b;
                }
            }
        }
        let interior = m.view((1, 1), (n - 2, n - 2)).into_owned().cholesky()?;
        Some(Self { m, weighted_mean: r, interior })
    }

    fn solve(&self, a: f64, z: f64, push: &[Channels], c: usize) -> Vec<f64> {
        let n = self.weighted_mean.len();
        let rhs = DVector::from_fn(n - 2, |i, _| {
            let k = i + 1;
            self.weighted_mean[k] - self.m[(k, 0)] * a - self.m[(k, n - 1)] * z + push[k][c]
        });
        let inner = self.interior.solve(&rhs);
        std::iter::once(a).chain(inner.iter().copied()).chain(std::iter::once(z)).collect()
    }
}

impl PathModel for Tlfsd {
    fn kind(&self) -> ModelKind {
        ModelKind::Tlfsd
    }

    fn path(&self, start: &ArmPose, goal: &ArmPose, frames: usize) -> Vec<ArmPose> {
        let (frame, a, z) = ShapeFrame::with_endpoints(start, goal, &self.refs);
        let mut out: Vec<ArmPose> = self.reproduce(&a, &z, frames).iter().map(|c| frame.pose(c)).collect();
        out.truncate(frames.max(1));
        out
    }
}

/// The tube of `demos` on a `frames` grid: a mixture over `(phase, channels)` and its
/// regression (module docs).
fn tube(demos: &[&Vec<Channels>], frames: usize, cfg: &TlfsdConfig) -> Tube {
    let points: Vec<Point> = demos
        .iter()
        .flat_map(|d| {
            d.iter().enumerate().map(|(k, c)| {
                let mut p = Point::zeros();
                p[0] = ShapeData::phase(k, d.len());
                for i in 0..CHANNELS {
                    p[i + 1] = c[i];
                }
                p
            })
        })
        .collect();
    let gmm = Mixture::fit(&points, cfg.components.min(frames), cfg.em_iterations);
    let (mean, variance) = (0..frames).map(|k| gmm.regress(ShapeData::phase(k, frames))).unzip();
    Tube { mean, variance }
}

/// A Gaussian mixture over standardised points.
struct Mixture {
    offset: Point,
    scale: Point,
    weights: Vec<f64>,
    means: Vec<Point>,
    covs: Vec<Cov>,
}

/// Added to every covariance's diagonal (standardised units): keeps components proper.
const COV_FLOOR: f64 = 1e-4;

impl Mixture {
    fn fit(raw: &[Point], k: usize, iterations: usize) -> Self {
        let n = raw.len().max(1) as f64;
        let offset = raw.iter().fold(Point::zeros(), |a, p| a + p) / n;
        let scale = (raw.iter().fold(Point::zeros(), |a, p| a + (p - offset).component_mul(&(p - offset))) / n)
            .map(|v| v.sqrt().max(1e-9));
        let pts: Vec<Point> = raw.iter().map(|p| (p - offset).component_div(&scale)).collect();
        // Start: equal parts of the phase.
        let mut resp: Vec<Vec<f64>> = pts
            .iter()
            .map(|p| {
                let t = (p[0] * scale[0] + offset[0]).clamp(0.0, 1.0);
                let part = ((t * k as f64) as usize).min(k - 1);
                (0..k).map(|j| f64::from(u8::from(j == part))).collect()
            })
            .collect();
        let mut m = Self {
            offset,
            scale,
            weights: vec![1.0 / k as f64; k],
            means: vec![Point::zeros(); k],
            covs: vec![Cov::identity(); k],
        };
        for it in 0..=iterations {
            m.maximise(&pts, &resp);
            if it < iterations {
                resp = m.expect(&pts);
            }
        }
        m
    }

    fn maximise(&mut self, pts: &[Point], resp: &[Vec<f64>]) {
        let k = self.weights.len();
        for j in 0..k {
            let total: f64 = resp.iter().map(|r| r[j]).sum::<f64>().max(1e-12);
            let mean = pts.iter().zip(resp).fold(Point::zeros(), |a, (p, r)| a + p * r[j]) / total;
            let cov =
                pts.iter().zip(resp).fold(Cov::zeros(), |a, (p, r)| a + (p - mean) * (p - mean).transpose() * r[j])
                    / total
                    + Cov::identity() * COV_FLOOR;
            self.weights[j] = total / pts.len().max(1) as f64;
            self.means[j] = mean;
            self.covs[j] = cov;
        }
    }

    fn expect(&self, pts: &[Point]) -> Vec<Vec<f64>> {
        let parts: Vec<Option<(nalgebra::Cholesky<f64, nalgebra::Const<D>>, f64)>> = self
            .covs
            .iter()
            .zip(&self.weights)
            .map(|(c, w)| {
                let ch = c.cholesky()?;
                let log_det: f64 = ch.l().diagonal().iter().map(|v| 2.0 * v.ln()).sum();
                Some((ch, w.max(1e-300).ln() - 0.5 * log_det))
            })
            .collect();
        pts.iter()
            .map(|p| {
                let logs: Vec<f64> = parts
                    .iter()
                    .zip(&self.means)
                    .map(|(part, mean)| match part {
                        Some((ch, base)) => {
                            let d = p - mean;
                            base - 0.5 * d.dot(&ch.solve(&d))
                        }
                        None => f64::NEG_INFINITY,
                    })
                    .collect();
                let top = logs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                let e: Vec<f64> = logs.iter().map(|l| (l - top).exp()).collect();
                let sum = e.iter().sum::<f64>().max(1e-300);
                e.into_iter().map(|v| v / sum).collect()
            })
            .collect()
    }

    /// The regression's mean and variance of the channels at phase `t` (raw units).
    fn regress(&self, t: f64) -> (Channels, Channels) {
        let ts = (t - self.offset[0]) / self.scale[0];
        let mut h: Vec<f64> = self
            .means
            .iter()
            .zip(&self.covs)
            .zip(&self.weights)
            .map(|((m, c), w)| w * (-(ts - m[0]).powi(2) / (2.0 * c[(0, 0)])).exp() / c[(0, 0)].sqrt())
            .collect();
        let sum = h.iter().sum::<f64>();
        if sum > 0.0 {
            h.iter_mut().for_each(|v| *v /= sum);
        } else {
            // Far from every component: the nearest one in phase.
            let near =
                (0..h.len()).min_by(|a, b| (ts - self.means[*a][0]).abs().total_cmp(&(ts - self.means[*b][0]).abs()));
            h.iter_mut().enumerate().for_each(|(j, v)| *v = f64::from(u8::from(Some(j) == near)));
        }
        let mut mean = [0.0; CHANNELS];
        let mut second = [0.0; CHANNELS];
        for ((m, c), hj) in self.means.iter().zip(&self.covs).zip(&h) {
            for i in 0..CHANNELS {
                let cond = m[i + 1] + c[(i + 1, 0)] / c[(0, 0)] * (ts - m[0]);
                let var = c[(i + 1, i + 1)] - c[(i + 1, 0)].powi(2) / c[(0, 0)];
                mean[i] += hj * cond;
                second[i] += hj * (var + cond * cond);
            }
        }
        let s = |i: usize| self.scale[i + 1];
        let raw_mean = std::array::from_fn(|i| mean[i] * s(i) + self.offset[i + 1]);
        let raw_var = std::array::from_fn(|i| ((second[i] - mean[i] * mean[i]).max(COV_FLOOR)) * s(i) * s(i));
        (raw_mean, raw_var)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dmp::Demonstration;
    use nalgebra::Vector3;

    /// SYNTHETIC lifts: straight up 20 mm with a sideways sway of `sway` m at mid-course.
    fn lift(sway: f64, frames: usize) -> Vec<ArmPose> {
        (0..frames)
            .map(|k| {
                let s = teleop_protocol::pose::min_jerk(k as f64 / (frames - 1) as f64);
                let mut p = ArmPose::identity();
                p.position_m = Vector3::new(sway * (std::f64::consts::PI * s).sin(), 0.0, 0.02 * s);
                p
            })
            .collect()
    }

    fn learn(good: &[f64], bad: &[f64]) -> Tlfsd {
        let demos: Vec<(Vec<ArmPose>, bool)> =
            good.iter().map(|s| (lift(*s, 31), true)).chain(bad.iter().map(|s| (lift(*s, 31), false))).collect();
        let d: Vec<(Demonstration, bool)> =
            demos.iter().map(|(p, ok)| (Demonstration { poses: p, rate_hz: 30.0 }, *ok)).collect();
        Tlfsd::learn(TlfsdConfig::default(), &ShapeData::new(&d).unwrap()).unwrap()
    }

    fn max_sway(m: &Tlfsd) -> f64 {
        let start = ArmPose::identity();
        let mut goal = start;
        goal.position_m.z = 0.02;
        let path = m.path(&start, &goal, 31);
        assert!((path[30].position_m - goal.position_m).norm() < 1e-9, "the goal is a constraint");
        path.iter().map(|p| p.position_m.x).fold(f64::MIN, f64::max)
    }

    /// Successes sway 1–3 mm; failures swayed 2.8–3.2 mm, on one side of them. With the
    /// failures the reproduction sways less than from the successes alone.
    #[test]
    fn failures_push_the_reproduction_away_from_where_they_went() {
        let good = [0.001, 0.0015, 0.002, 0.0025, 0.003, 0.002, 0.0018, 0.0022];
        let alone = learn(&good, &[]);
        alone.validate().unwrap();
        assert_eq!((alone.successes, alone.failures, alone.failure.is_some()), (8, 0, false));
        let both = learn(&good, &[0.0028, 0.003, 0.0032, 0.0029, 0.0031]);
        assert!(both.failure.is_some());
        let (a, b) = (max_sway(&alone), max_sway(&both));
        assert!((a - 0.002).abs() < 6e-4, "the success mean: {a}");
        assert!(b < a - 1e-4 && b > 0.0, "away from the failures: {b} vs {a}");
    }
}
