//! Probabilistic movement primitives (Paraschos et al. 2013; the paper's eq. 6), conditioned
//! on the start and the goal.
//!
//! Each channel of a demonstration ([`crate::shape`]) is `y(t) = Φ(t)ᵀ w + ε` with
//! [`ProMpConfig::basis`] normalised Gaussian bases over the phase (the paper: 7 per axis).
//! Every demonstration's weights are fitted by ridge least squares; their mean `μ_w` and, per
//! channel, their covariance are the model: "one Gaussian per each axis", as the paper has
//! it. `Σ_w` is block-diagonal, each channel's block its own: a full covariance across the
//! channels let a jaw a little off its demonstrated value (whose spread is tiny) move the
//! position through the cross-covariance, and a retreat to rest conditioned that way dived
//! 30 mm through the board. To generate, the distribution is conditioned on two via-points, the start's
//! channels at phase 0 and the goal's at phase 1, each with [`ProMpConfig::observation_std`]:
//! `μ' = μ + Σ Hᵀ (H Σ Hᵀ + Σ_y)⁻¹ (y − H μ)`, and the path is the conditioned mean `Φ μ'`.

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};
use teleop_protocol::pose::ArmPose;

use crate::shape::{Channels, ModelKind, PathModel, References, ShapeData, ShapeFrame, CHANNELS};
use crate::{PrimitiveError, Result};

/// A ProMP's constants (module docs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ProMpConfig {
    /// Gaussian bases per channel (the paper: 7).
    pub basis: usize,
    /// Each basis' standard deviation over the spacing of the centres.
    pub width: f64,
    /// Ridge regularisation of each demonstration's weight fit.
    pub ridge: f64,
    /// The via-points' standard deviation: position (in the movement frame, metres), rotation
    /// (radians), jaw (radians).
    pub observation_std: [f64; 3],
}

impl Default for ProMpConfig {
    fn default() -> Self {
        Self { basis: 7, width: 0.6, ridge: 1e-6, observation_std: [1e-4, 1e-3, 1e-3] }
    }
}

/// A learned ProMP (module docs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProMp {
    pub cfg: ProMpConfig,
    pub duration_s: f64,
    pub refs: References,
    /// `μ_w`, channel-major (`CHANNELS × basis`).
    pub mean_w: Vec<f64>,
    /// `Σ_w`, column-major (block-diagonal: one block per channel).
    pub cov_w: Vec<f64>,
    pub demonstrations: usize,
}

/// The normalised basis at phase `t`.
fn features(cfg: &ProMpConfig, t: f64) -> Vec<f64> {
    let n = cfg.basis;
    let sigma = cfg.width / (n - 1) as f64;
    let raw: Vec<f64> =
        (0..n).map(|i| (-(t - i as f64 / (n - 1) as f64).powi(2) / (2.0 * sigma * sigma)).exp()).collect();
    let sum = raw.iter().sum::<f64>().max(1e-300);
    raw.into_iter().map(|v| v / sum).collect()
}

impl ProMp {
    /// Learns the weight distribution of `data` (module docs).
    pub fn learn(cfg: ProMpConfig, data: &ShapeData) -> Result<Self> {
        let positive = |v: f64| v > 0.0 && v.is_finite();
        if cfg.basis < 2
            || !positive(cfg.width)
            || !(cfg.ridge == 0.0 || positive(cfg.ridge))
            || !cfg.observation_std.iter().all(|s| positive(*s))
        {
            return Err(PrimitiveError::Config(format!("a ProMP needs basis ≥ 2 and positive widths, got {cfg:?}")));
        }
        let (b, f) = (cfg.basis, data.frames);
        let phi = DMatrix::from_fn(f, b, |k, i| features(&cfg, ShapeData::phase(k, f))[i]);
        let mut gram = phi.transpose() * &phi;
        for i in 0..b {
            gram[(i, i)] += cfg.ridge;
        }
        let solver = gram.cholesky().ok_or(PrimitiveError::Singular)?;
        let weights: Vec<DVector<f64>> = data
            .demos
            .iter()
            .map(|demo| {
                let mut w = DVector::zeros(CHANNELS * b);
                for c in 0..CHANNELS {
                    let y = DVector::from_fn(f, |k, _| demo[k][c]);
                    w.rows_mut(c * b, b).copy_from(&solver.solve(&(phi.transpose() * y)));
                }
                w
            })
            .collect();
        let n = weights.len() as f64;
        let mean = weights.iter().fold(DVector::zeros(CHANNELS * b), |acc, w| acc + w) / n;
        let mut cov = DMatrix::zeros(CHANNELS * b, CHANNELS * b);
        for w in &weights {
            let d = w - &mean;
            cov += &d * d.transpose();
        }
        cov /= (n - 1.0).max(1.0);
        for i in 0..CHANNELS * b {
            for j in 0..CHANNELS * b {
                if i / b != j / b {
                    cov[(i, j)] = 0.0;
                }
            }
        }
        // A floor under the diagonal keeps Σ_w invertible with few or identical demonstrations.
        let floor = 1e-6 * cov.diagonal().mean().max(1e-12);
        for i in 0..CHANNELS * b {
            cov[(i, i)] += floor;
        }
        Ok(Self {
            cfg,
            duration_s: data.duration_s,
            refs: data.refs,
            mean_w: mean.iter().copied().collect(),
            // Column-major, as nalgebra stores it (Σ_w is symmetric either way).
            cov_w: cov.iter().copied().collect(),
            demonstrations: data.demos.len(),
        })
    }

    /// Refuses a model whose arrays disagree with its basis count or hold a non-finite value.
    pub fn validate(&self) -> Result<()> {
        let n = CHANNELS * self.cfg.basis;
        let ok = self.mean_w.len() == n
            && self.cov_w.len() == n * n
            && self.mean_w.iter().chain(&self.cov_w).all(|v| v.is_finite())
            && self.refs.is_finite()
            && self.duration_s > 0.0
            && self.duration_s.is_finite();
        if ok {
            Ok(())
        } else {
            Err(PrimitiveError::Config(format!("a ProMP needs {n} finite weights, {n}² covariances, a duration")))
        }
    }

    /// The conditioned mean weights for a path from `start` to `goal` channels.
    fn conditioned(&self, start: &Channels, goal: &Channels) -> Option<DVector<f64>> {
        let b = self.cfg.basis;
        let n = CHANNELS * b;
        let mean = DVector::from_column_slice(&self.mean_w);
        let cov = DMatrix::from_column_slice(n, n, &self.cov_w);
        let (f0, f1) = (features(&self.cfg, 0.0), features(&self.cfg, 1.0));
        let mut h = DMatrix::zeros(2 * CHANNELS, n);
        let mut y = DVector::zeros(2 * CHANNELS);
        let mut noise = DMatrix::zeros(2 * CHANNELS, 2 * CHANNELS);
        for c in 0..CHANNELS {
            for i in 0..b {
                h[(2 * c, c * b + i)] = f0[i];
                h[(2 * c + 1, c * b + i)] = f1[i];
            }
            (y[2 * c], y[2 * c + 1]) = (start[c], goal[c]);
            let std = self.cfg.observation_std[(c / 3).min(2)];
            noise[(2 * c, 2 * c)] = std * std;
            noise[(2 * c + 1, 2 * c + 1)] = std * std;
        }
        let s = &h * &cov * h.transpose() + noise;
        let gain = &cov * h.transpose() * s.cholesky()?.inverse();
        Some(&mean + gain * (y - &h * &mean))
    }
}

impl PathModel for ProMp {
    fn kind(&self) -> ModelKind {
        ModelKind::Promp
    }

    fn path(&self, start: &ArmPose, goal: &ArmPose, frames: usize) -> Vec<ArmPose> {
        let (frame, a, z) = ShapeFrame::with_endpoints(start, goal, &self.refs);
        let b = self.cfg.basis;
        let w = self.conditioned(&a, &z).unwrap_or_else(|| DVector::from_column_slice(&self.mean_w));
        (0..frames.max(2))
            .map(|k| {
                let phi = features(&self.cfg, ShapeData::phase(k, frames.max(2)));
                let c: Channels = std::array::from_fn(|ch| (0..b).map(|i| phi[i] * w[ch * b + i]).sum());
                frame.pose(&c)
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dmp::Demonstration;
    use nalgebra::{UnitQuaternion, Vector3};
    use teleop_protocol::pose::min_jerk;

    /// SYNTHETIC reaches of `length` along x with a lift of `lift` in the middle.
    pub(crate) fn reach(length: f64, lift: f64, frames: usize) -> Vec<ArmPose> {
        (0..frames)
            .map(|k| {
                let s = min_jerk(k as f64 / (frames - 1) as f64);
                ArmPose {
                    position_m: Vector3::new(length * s, 0.0, lift * (std::f64::consts::PI * s).sin()),
                    orientation: UnitQuaternion::from_euler_angles(0.0, 0.0, 0.2 * s),
                    gripper_rad: 0.5,
                }
            })
            .collect()
    }

    #[test]
    fn the_conditioned_mean_reaches_a_new_goal_with_the_demonstrated_lift() {
        let demos: Vec<Vec<ArmPose>> = (0..6).map(|i| reach(0.03 + 0.002 * i as f64, 0.01, 31)).collect();
        let d: Vec<(Demonstration, bool)> =
            demos.iter().map(|p| (Demonstration { poses: p, rate_hz: 30.0 }, true)).collect();
        let m = ProMp::learn(ProMpConfig::default(), &ShapeData::new(&d).unwrap()).unwrap();
        m.validate().unwrap();
        let start = ArmPose::identity();
        let mut goal = start;
        goal.position_m = Vector3::new(0.0, 0.05, 0.0);
        goal.orientation = UnitQuaternion::from_euler_angles(0.0, 0.0, 0.2);
        goal.gripper_rad = 0.5;
        let path = m.path(&start, &goal, 31);
        assert!((path[0].position_m - start.position_m).norm() < 1e-3, "{:?}", path[0].position_m);
        assert!((path[30].position_m - goal.position_m).norm() < 1e-3, "{:?}", path[30].position_m);
        let top = path.iter().map(|p| p.position_m.z).fold(f64::MIN, f64::max);
        assert!((top - 0.01 * 0.05 / 0.035).abs() < 3e-3, "the lift scales with the reach: {top}");
        let mut bad = m.clone();
        bad.cov_w.pop();
        assert!(bad.validate().is_err());
    }
}
