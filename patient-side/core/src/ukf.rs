//! The paper's baseline predictor (§IV-C2): a Kalman filter on position (and gripper) with an
//! Unscented Kalman filter for orientation on the unit-quaternion manifold.
//!
//! Per arm, the orientation filter's state is the tool orientation `q` (a unit quaternion),
//! its angular velocity `ω` and angular acceleration `α` (rotation vectors per packet). The
//! 9-D covariance lives in the tangent space: a sigma point is `q ⊞ δθ = exp(δθ) ⊗ q`, and
//! differences are `q_a ⊟ q_b = log(q_a ⊗ q_b⁻¹)`. Process: `q ← exp(ω) ⊗ q`, `ω ← ω + α`,
//! `α ← decay·α` (decay 1 while observing, `open_loop_acceleration_decay` through a gap).
//! Measurement: the orientation reached by integrating the executed commands (real where
//! received, the filter's own prediction where lost), so the innovation compares the real
//! rotation with the predicted one on the manifold. The quaternion mean of the sigma points
//! is the iterated tangent-space mean. Sigma points: the unscented transform with α = 1,
//! β = 0, κ = 0 (2n equally weighted points, no centre point): every weight is positive, so
//! covariances stay positive semi-definite.
//!
//! Position and gripper use [`KalmanPredictor`]'s constant-acceleration filter (the linear
//! part, where the unscented and the ordinary Kalman filter coincide).

use nalgebra::{SMatrix, SVector, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use teleop_protocol::pose::BimanualDelta;
use teleop_protocol::wire::ARM_COUNT;

use crate::predictor::{KalmanConfig, KalmanPredictor, PredictorError, SequentialPredictor};

const N: usize = 9;
type Vec9 = SVector<f64, N>;
type Mat9 = SMatrix<f64, N, N>;
type Mat3 = SMatrix<f64, 3, 3>;

/// `[predictor.ukf]`
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct UkfConfig {
    /// Variance of the per-packet change of angular acceleration, rad² (process noise).
    pub process_noise: f64,
    /// Variance of the measured orientation, rad² (tremor).
    pub measurement_noise: f64,
    /// Per predicted packet the angular acceleration is multiplied by this; 1 = none.
    pub open_loop_acceleration_decay: f64,
}

impl Default for UkfConfig {
    fn default() -> Self {
        Self { process_noise: 1e-14, measurement_noise: 1e-10, open_loop_acceleration_decay: 0.99 }
    }
}

#[derive(Clone, Copy, Debug)]
struct OrientationUkf {
    q: UnitQuaternion<f64>,
    omega: Vector3<f64>,
    alpha: Vector3<f64>,
    p: Mat9,
}

fn boxminus(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> Vector3<f64> {
    (a * b.inverse()).scaled_axis()
}

fn boxplus(q: &UnitQuaternion<f64>, d: &Vector3<f64>) -> UnitQuaternion<f64> {
    UnitQuaternion::from_scaled_axis(*d) * q
}

type Sigma = (UnitQuaternion<f64>, Vector3<f64>, Vector3<f64>);

impl OrientationUkf {
    fn new() -> Self {
        let mut p = Mat9::zeros();
        for i in 0..N {
            p[(i, i)] = 1e-8;
        }
        Self { q: UnitQuaternion::identity(), omega: Vector3::zeros(), alpha: Vector3::zeros(), p }
    }

    fn sigma_points(&self) -> Option<[Sigma; 2 * N]> {
        let scaled = self.p * N as f64;
        let l = nalgebra::Cholesky::new(0.5 * (scaled + scaled.transpose()))?.l();
        Some(std::array::from_fn(|i| {
            let col: Vec9 = l.column(i % N).into();
            let d = if i < N { col } else { -col };
            (
                boxplus(&self.q, &Vector3::new(d[0], d[1], d[2])),
                self.omega + Vector3::new(d[3], d[4], d[5]),
                self.alpha + Vector3::new(d[6], d[7], d[8]),
            )
        }))
    }

    /// Tangent-space mean of the sigma points' orientations, starting from `guess`.
    fn mean(points: &[Sigma; 2 * N], guess: UnitQuaternion<f64>) -> Sigma {
        let w = 1.0 / (2 * N) as f64;
        let mut q = guess;
        for _ in 0..3 {
            let e: Vector3<f64> = points.iter().map(|s| boxminus(&s.0, &q)).sum::<Vector3<f64>>() * w;
            q = boxplus(&q, &e);
            if e.norm() < 1e-15 {
                break;
            }
        }
        let omega = points.iter().map(|s| s.1).sum::<Vector3<f64>>() * w;
        let alpha = points.iter().map(|s| s.2).sum::<Vector3<f64>>() * w;
        (q, omega, alpha)
    }

    fn diff(s: &Sigma, m: &Sigma) -> Vec9 {
        let e = boxminus(&s.0, &m.0);
        let dw = s.1 - m.1;
        let da = s.2 - m.2;
        Vec9::from_column_slice(&[e.x, e.y, e.z, dw.x, dw.y, dw.z, da.x, da.y, da.z])
    }

    /// Unscented prediction over one packet; returns the propagated sigma points.
    fn predict(&mut self, q_noise: f64, decay: f64) -> Option<[Sigma; 2 * N]> {
        let pts = self.sigma_points()?;
        let prop: [Sigma; 2 * N] = pts.map(|(q, w, a)| (UnitQuaternion::from_scaled_axis(w) * q, w + a, a * decay));
        let guess = UnitQuaternion::from_scaled_axis(self.omega) * self.q;
        let m = Self::mean(&prop, guess);
        let wc = 1.0 / (2 * N) as f64;
        let mut p = Mat9::zeros();
        for s in &prop {
            let d = Self::diff(s, &m);
            p += d * d.transpose() * wc;
        }
        for i in 6..9 {
            p[(i, i)] += q_noise;
        }
        (self.q, self.omega, self.alpha) = m;
        self.p = p;
        Some(prop)
    }

    /// Update with a measured orientation, using the propagated sigma points.
    fn update(&mut self, prop: &[Sigma; 2 * N], measured: &UnitQuaternion<f64>, r: f64) {
        let m: Sigma = (self.q, self.omega, self.alpha);
        let wc = 1.0 / (2 * N) as f64;
        let z: Vec<Vector3<f64>> = prop.iter().map(|s| boxminus(&s.0, &m.0)).collect();
        let z_mean: Vector3<f64> = z.iter().sum::<Vector3<f64>>() * wc;
        let mut s = Mat3::identity() * r;
        let mut c = SMatrix::<f64, N, 3>::zeros();
        for (sp, zi) in prop.iter().zip(&z) {
            let dz = zi - z_mean;
            s += dz * dz.transpose() * wc;
            c += Self::diff(sp, &m) * dz.transpose() * wc;
        }
        let Some(s_inv) = s.try_inverse() else { return };
        let k = c * s_inv;
        let innovation = boxminus(measured, &m.0) - z_mean;
        let dx = k * innovation;
        if !dx.iter().all(|v| v.is_finite()) {
            return;
        }
        self.q = boxplus(&self.q, &Vector3::new(dx[0], dx[1], dx[2]));
        self.omega += Vector3::new(dx[3], dx[4], dx[5]);
        self.alpha += Vector3::new(dx[6], dx[7], dx[8]);
        let p = self.p - k * s * k.transpose();
        self.p = 0.5 * (p + p.transpose());
    }
}

/// Kalman (position, gripper) + quaternion UKF (orientation) predictor (module docs).
#[derive(Clone, Debug)]
pub struct UkfPredictor {
    cfg: UkfConfig,
    translation: KalmanPredictor,
    filters: [OrientationUkf; ARM_COUNT],
    /// Orientation reached by the executed commands (real and predicted).
    integrated: [UnitQuaternion<f64>; ARM_COUNT],
    started: bool,
}

impl UkfPredictor {
    pub fn new(cfg: UkfConfig, translation: KalmanConfig) -> Self {
        Self {
            cfg,
            translation: KalmanPredictor::new(translation),
            filters: [OrientationUkf::new(); ARM_COUNT],
            integrated: [UnitQuaternion::identity(); ARM_COUNT],
            started: false,
        }
    }
}

impl SequentialPredictor for UkfPredictor {
    fn name(&self) -> &'static str {
        "ukf"
    }
    fn observe(&mut self, command: &BimanualDelta) {
        self.translation.observe(command);
        for a in 0..ARM_COUNT {
            self.integrated[a] = command.arms[a].delta_orientation * self.integrated[a];
            let f = &mut self.filters[a];
            if !self.started {
                // The first command fixes the orientation; ω starts from its rotation.
                f.q = self.integrated[a];
                f.omega = command.arms[a].delta_orientation.scaled_axis();
                continue;
            }
            // Every packet, predicted ones included, is one process step: this one too.
            match f.predict(self.cfg.process_noise, 1.0) {
                Some(p) => f.update(&p, &self.integrated[a], self.cfg.measurement_noise),
                None => *f = OrientationUkf { q: self.integrated[a], ..OrientationUkf::new() },
            }
        }
        self.started = true;
    }
    fn predict_next(&mut self) -> Result<BimanualDelta, PredictorError> {
        let mut out = self.translation.predict_next()?;
        for a in 0..ARM_COUNT {
            let f = &mut self.filters[a];
            let before = f.q;
            if f.predict(self.cfg.process_noise, self.cfg.open_loop_acceleration_decay).is_none() {
                return Err(PredictorError::Failed("orientation covariance is not positive definite".into()));
            }
            let dq = f.q * before.inverse();
            out.arms[a].delta_orientation = dq;
            self.integrated[a] = dq * self.integrated[a];
        }
        if out.is_finite() {
            Ok(out)
        } else {
            Err(PredictorError::NonFinite)
        }
    }
    fn reset(&mut self) {
        self.translation.reset();
        self.filters = [OrientationUkf::new(); ARM_COUNT];
        self.integrated = [UnitQuaternion::identity(); ARM_COUNT];
        self.started = false;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rot_z(angle: f64) -> BimanualDelta {
        let mut d = BimanualDelta::zero();
        d.arms[0].delta_orientation = UnitQuaternion::from_euler_angles(0.0, 0.0, angle);
        d.arms[1].delta_orientation = UnitQuaternion::from_euler_angles(angle * 0.5, 0.0, 0.0);
        d
    }

    #[test]
    fn tracks_an_accelerating_rotation_where_repeating_the_last_lags() {
        let mut u = UkfPredictor::new(UkfConfig::default(), KalmanConfig::default());
        // Angular rate growing by 2e-6 rad per packet.
        for s in 0..300u64 {
            u.observe(&rot_z(1e-4 + s as f64 * 2e-6));
        }
        // Truth of the next 20 packets against the UKF's open-loop predictions.
        let mut worst: f64 = 0.0;
        for k in 0..20u64 {
            let truth = 1e-4 + (300 + k) as f64 * 2e-6;
            let p = u.predict_next().unwrap();
            let got = p.arms[0].delta_orientation.angle();
            worst = worst.max((got - truth).abs() / truth);
        }
        assert!(worst < 0.05, "relative error {worst}");
        // Repeating the last command would be off by 2e-6·20 / 7e-4 ≈ 6 % at the end.
    }

    #[test]
    fn stays_finite_and_bounded_over_a_long_gap_and_recovers() {
        let mut u = UkfPredictor::new(UkfConfig::default(), KalmanConfig::default());
        for _ in 0..100 {
            u.observe(&rot_z(2e-4));
        }
        let mut total = 0.0;
        for _ in 0..1000 {
            let p = u.predict_next().unwrap();
            assert!(p.is_finite());
            total += p.arms[0].delta_orientation.angle();
        }
        // Constant rate 2e-4 rad/packet: ≈ 0.2 rad over 1000 packets, no blow-up.
        assert!((total - 0.2).abs() < 0.05, "{total}");
        // Real packets return at a new rate: the filter follows them.
        for _ in 1100..1300 {
            u.observe(&rot_z(-1e-4));
        }
        let p = u.predict_next().unwrap();
        let (_, _, yaw) = p.arms[0].delta_orientation.euler_angles();
        assert!((yaw + 1e-4).abs() < 1e-5, "{yaw}");
        u.reset();
        assert_eq!(u.predict_next().unwrap().arms[0].delta_orientation.angle(), 0.0);
    }
}
