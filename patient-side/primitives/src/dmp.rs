//! Cartesian dynamic movement primitives (paper eqs. 2–4, after Ude et al. 2014).
//!
//! One DMP per MP holds a forcing term for the tool position and the gripper (a linear DMP
//! on four axes) and one for the orientation (a DMP on the unit quaternions):
//!
//! - position and gripper: `τ v̇ = α (β (g − y) − v) + f(θ)`, `τ ẏ = v`;
//! - orientation: `τ η̇ = α (β log(q_g ∗ q⁻¹) − η) + f_q(θ)`, `τ q̇ = ½ η ∗ q`, with `log` the
//!   rotation vector (axis × angle) of a unit quaternion, so `η / τ` is the angular velocity;
//! - phase: `τ θ̇ = −α_θ θ`;
//! - forcing: `f(θ) = Σ wᵢ ψᵢ(θ) θ / Σ ψᵢ(θ)`, `ψᵢ(θ) = exp(−hᵢ (θ − cᵢ)²)`.
//!
//! The paper's constants are the defaults ([`DmpConfig`]): 100 Gaussian bases whose centres
//! are spread uniformly in *time* over the MP's median duration (so `cᵢ = exp(−α_θ tᵢ / τ)`),
//! `αβ = 3000` with critical damping (`β = α / 4`, so `α = 2 √3000 ≈ 109.5`), `α_θ = 4`.
//!
//! **Learning.** The demonstrations of an MP are resampled to their median length (linear
//! interpolation, slerp for orientation; the paper's step), their velocities and
//! accelerations taken by central differences, and the forcing term each one needs is
//! regressed on the bases by ridge least squares over all demonstrations together (one
//! solve, shared by the seven axes).
//!
//! **Invariance.** The same MP moves in many directions (Touch(Grasper, Peg) reaches six
//! poles from two sides; a wrist turns either way), and a forcing term averaged over them
//! would cancel out and leave only the spring, which reaches the goal far too early. So each
//! demonstration's forcing term is learned in a *movement frame*: rotated by the smallest
//! rotation that takes its displacement (goal − start; for orientation the rotation vector
//! `log(q_g ∗ q₀⁻¹)`) onto the MP's reference displacement, and divided by its length over
//! the reference's; a rollout rotates and scales it back onto its own displacement. This is
//! the classic DMP's goal scaling made rotation-invariant; scaling each axis by `g − y₀`
//! instead fails on axes the MP barely moves along, where that factor is near zero. A
//! displacement shorter than [`MIN_DISPLACEMENT_M`] (or [`MIN_ROTATION_RAD`]) has no
//! direction and keeps the world frame, unscaled. The gripper is not scaled.
//!
//! **Running.** [`CartesianDmp::start`] gives a [`DmpRollout`] from any start pose and
//! velocity (so a hand-over from short-term recovery has no jump in pose or velocity) to any
//! goal; [`DmpRollout::step`] integrates it by `dt` (semi-implicit Euler, in sub-steps of at
//! most [`MAX_SUBSTEP_S`] so that a coarse `dt` stays stable).

use nalgebra::{DMatrix, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use teleop_protocol::pose::ArmPose;

use crate::{PrimitiveError, Result};

/// The integrator's largest step, seconds: `α dt / τ` must stay well below 1 (at 1 ms and a
/// 1 s MP it is 0.11).
pub const MAX_SUBSTEP_S: f64 = 1e-3;

/// Axes of the linear part: position x, y, z and the gripper.
const LINEAR_AXES: usize = 4;

/// Below this displacement a movement has no direction: world frame, unscaled (metres).
pub const MIN_DISPLACEMENT_M: f64 = 1e-3;
/// The same for orientation (radians).
pub const MIN_ROTATION_RAD: f64 = 0.02;

/// A DMP's constants (module docs; the paper's values by default).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DmpConfig {
    /// Gaussian basis functions of each forcing term.
    pub basis: usize,
    /// `α β` of the transformation system (critically damped: `β = α / 4`).
    pub alpha_beta: f64,
    /// Decay of the phase `θ`.
    pub alpha_theta: f64,
    /// Ridge regularisation of the weight regression, relative to the mean diagonal.
    pub ridge: f64,
}

impl Default for DmpConfig {
    fn default() -> Self {
        Self { basis: 100, alpha_beta: 3000.0, alpha_theta: 4.0, ridge: 1e-8 }
    }
}

impl DmpConfig {
    /// `α`, from `α β` with `β = α / 4`.
    pub fn alpha(&self) -> f64 {
        2.0 * self.alpha_beta.sqrt()
    }

    pub fn beta(&self) -> f64 {
        self.alpha() / 4.0
    }

    pub fn validate(&self) -> Result<()> {
        let ok = self.basis >= 2
            && self.alpha_beta > 0.0
            && self.alpha_beta.is_finite()
            && self.alpha_theta > 0.0
            && self.alpha_theta.is_finite()
            && self.ridge >= 0.0
            && self.ridge.is_finite();
        if ok {
            Ok(())
        } else {
            Err(PrimitiveError::Config(format!(
                "basis ≥ 2, alpha_beta > 0, alpha_theta > 0 and ridge ≥ 0 (finite), got {self:?}"
            )))
        }
    }
}

/// One demonstration: the tool poses of one arm through one MP, at `rate_hz`.
#[derive(Clone, Copy, Debug)]
pub struct Demonstration<'a> {
    pub poses: &'a [ArmPose],
    pub rate_hz: f64,
}

/// A learned Cartesian DMP (module docs).
#[derive(Clone, Debug, PartialEq)]
pub struct CartesianDmp {
    pub cfg: DmpConfig,
    /// `τ`: the demonstrations' median duration, seconds.
    pub duration_s: f64,
    centers: Vec<f64>,
    widths: Vec<f64>,
    /// Forcing weights of position x, y, z and the gripper.
    linear_weights: [Vec<f64>; LINEAR_AXES],
    /// Forcing weights of the orientation's rotation-vector axes.
    rotation_weights: [Vec<f64>; 3],
    /// The reference displacements of the movement frames (module docs): position, metres,
    /// and orientation, a rotation vector.
    position_reference: Vector3<f64>,
    rotation_reference: Vector3<f64>,
    /// The demonstrations' mean start and end poses (the end: a goal learned from data).
    pub mean_start: ArmPose,
    pub mean_goal: ArmPose,
}

/// A pose as plain numbers (position, quaternion x y z w, jaw), for files.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PoseFile {
    pub position_m: [f64; 3],
    pub orientation_xyzw: [f64; 4],
    pub gripper_rad: f64,
}

impl From<&ArmPose> for PoseFile {
    fn from(p: &ArmPose) -> Self {
        let q = p.orientation.coords;
        Self { position_m: p.position_m.into(), orientation_xyzw: [q.x, q.y, q.z, q.w], gripper_rad: p.gripper_rad }
    }
}

impl PoseFile {
    fn pose(&self) -> ArmPose {
        let [x, y, z, w] = self.orientation_xyzw;
        ArmPose {
            position_m: Vector3::from(self.position_m),
            orientation: {
                // A unit quaternion written out reads back bit for bit (renormalising it
                // would move it by an ulp); anything else is normalised.
                let q = nalgebra::Quaternion::new(w, x, y, z);
                if (q.norm() - 1.0).abs() < 1e-12 {
                    UnitQuaternion::new_unchecked(q)
                } else {
                    UnitQuaternion::new_normalize(q)
                }
            },
            gripper_rad: self.gripper_rad,
        }
    }
}

/// A learned DMP as plain numbers: what a library file holds, bit for bit.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DmpFile {
    pub cfg: DmpConfig,
    pub duration_s: f64,
    pub centers: Vec<f64>,
    pub widths: Vec<f64>,
    pub linear_weights: [Vec<f64>; LINEAR_AXES],
    pub rotation_weights: [Vec<f64>; 3],
    pub position_reference: [f64; 3],
    pub rotation_reference: [f64; 3],
    pub mean_start: PoseFile,
    pub mean_goal: PoseFile,
}

impl From<&CartesianDmp> for DmpFile {
    fn from(d: &CartesianDmp) -> Self {
        Self {
            cfg: d.cfg.clone(),
            duration_s: d.duration_s,
            centers: d.centers.clone(),
            widths: d.widths.clone(),
            linear_weights: d.linear_weights.clone(),
            rotation_weights: d.rotation_weights.clone(),
            position_reference: d.position_reference.into(),
            rotation_reference: d.rotation_reference.into(),
            mean_start: (&d.mean_start).into(),
            mean_goal: (&d.mean_goal).into(),
        }
    }
}

impl TryFrom<DmpFile> for CartesianDmp {
    type Error = PrimitiveError;

    /// Refuses a file whose arrays disagree with its basis count or hold a non-finite value.
    fn try_from(f: DmpFile) -> Result<Self> {
        f.cfg.validate()?;
        let n = f.cfg.basis;
        let arrays = [&f.centers, &f.widths].into_iter().chain(&f.linear_weights).chain(&f.rotation_weights);
        let lengths_ok = arrays.clone().all(|a| a.len() == n);
        let finite = arrays.flatten().chain(&f.position_reference).chain(&f.rotation_reference).all(|v| v.is_finite());
        let poses_ok = [f.mean_start, f.mean_goal].iter().all(|p| p.pose().is_finite());
        if !(lengths_ok && finite && poses_ok && f.duration_s > 0.0 && f.duration_s.is_finite()) {
            return Err(PrimitiveError::Config(format!(
                "a DMP file needs {n} finite values per array, a positive duration and finite poses"
            )));
        }
        Ok(Self {
            cfg: f.cfg,
            duration_s: f.duration_s,
            centers: f.centers,
            widths: f.widths,
            linear_weights: f.linear_weights,
            rotation_weights: f.rotation_weights,
            position_reference: Vector3::from(f.position_reference),
            rotation_reference: Vector3::from(f.rotation_reference),
            mean_start: f.mean_start.pose(),
            mean_goal: f.mean_goal.pose(),
        })
    }
}

/// A demonstration resampled and differentiated: what the regression reads.
struct Kinematics {
    poses: Vec<ArmPose>,
    linear_velocity: Vec<[f64; LINEAR_AXES]>,
    linear_acceleration: Vec<[f64; LINEAR_AXES]>,
    angular_velocity: Vec<Vector3<f64>>,
    angular_acceleration: Vec<Vector3<f64>>,
}

fn linear(p: &ArmPose) -> [f64; LINEAR_AXES] {
    [p.position_m.x, p.position_m.y, p.position_m.z, p.gripper_rad]
}

/// The rotation vector taking `from` to `to` (`log(to ∗ from⁻¹)`), the short way round.
pub(crate) fn rotation_between(from: &UnitQuaternion<f64>, to: &UnitQuaternion<f64>) -> Vector3<f64> {
    (to * from.inverse()).scaled_axis()
}

impl CartesianDmp {
    /// Learns one DMP from the demonstrations of an MP (module docs).
    pub fn learn(cfg: DmpConfig, demos: &[Demonstration]) -> Result<Self> {
        cfg.validate()?;
        if demos.is_empty() {
            return Err(PrimitiveError::NoDemonstrations);
        }
        for (index, d) in demos.iter().enumerate() {
            let reason = if d.poses.len() < 3 {
                Some(format!("{} poses; a DMP needs at least 3", d.poses.len()))
            } else if !(d.rate_hz > 0.0 && d.rate_hz.is_finite()) {
                Some(format!("rate {} Hz", d.rate_hz))
            } else if !d.poses.iter().all(ArmPose::is_finite) {
                Some("a pose is not finite".into())
            } else {
                None
            };
            if let Some(reason) = reason {
                return Err(PrimitiveError::BadDemonstration { index, reason });
            }
        }
        let mut lengths: Vec<usize> = demos.iter().map(|d| d.poses.len()).collect();
        lengths.sort_unstable();
        let frames = lengths[lengths.len() / 2];
        let mut rates: Vec<f64> = demos.iter().map(|d| d.rate_hz).collect();
        rates.sort_by(f64::total_cmp);
        let rate_hz = rates[rates.len() / 2];
        let duration_s = (frames - 1) as f64 / rate_hz;
        let (centers, widths) = basis(&cfg, duration_s);
        let kin: Vec<Kinematics> = demos.iter().map(|d| kinematics(&resample(d.poses, frames), rate_hz)).collect();
        let ends = |k: &Kinematics| (k.poses[0], k.poses[k.poses.len() - 1]);
        let position_reference = reference(kin.iter().map(ends).map(|(a, b)| b.position_m - a.position_m));
        let rotation_reference =
            reference(kin.iter().map(ends).map(|(a, b)| rotation_between(&a.orientation, &b.orientation)));
        let mut dmp = Self {
            position_reference,
            rotation_reference,
            cfg,
            duration_s,
            centers,
            widths,
            linear_weights: Default::default(),
            rotation_weights: Default::default(),
            mean_start: mean_pose(demos.iter().map(|d| d.poses[0])),
            mean_goal: mean_pose(demos.iter().map(|d| d.poses[d.poses.len() - 1])),
        };
        dmp.fit(&kin, rate_hz)?;
        Ok(dmp)
    }

    /// The ridge regression of the seven forcing terms over every demonstration frame.
    fn fit(&mut self, kin: &[Kinematics], rate_hz: f64) -> Result<()> {
        let (alpha, beta, tau) = (self.cfg.alpha(), self.cfg.beta(), self.duration_s);
        let rows: usize = kin.iter().map(|k| k.poses.len()).sum();
        let n = self.cfg.basis;
        let mut phi = DMatrix::<f64>::zeros(rows, n);
        let mut targets = DMatrix::<f64>::zeros(rows, LINEAR_AXES + 3);
        let mut r = 0;
        for k in kin {
            let (start, goal) = (k.poses[0], k.poses[k.poses.len() - 1]);
            let (g_lin, g_q) = (linear(&goal), goal.orientation);
            let frame = self.frames(&start, &goal);
            for (t, pose) in k.poses.iter().enumerate() {
                let theta = (-self.cfg.alpha_theta * (t as f64 / rate_hz) / tau).exp();
                for (i, v) in self.features(theta).into_iter().enumerate() {
                    phi[(r, i)] = v;
                }
                let y = linear(pose);
                let f: [f64; LINEAR_AXES] = std::array::from_fn(|a| {
                    let v = tau * k.linear_velocity[t][a];
                    tau * tau * k.linear_acceleration[t][a] - alpha * (beta * (g_lin[a] - y[a]) - v)
                });
                let f_p = frame.local_position(&Vector3::new(f[0], f[1], f[2]));
                let spring = rotation_between(&pose.orientation, &g_q);
                let f_q = frame.local_rotation(
                    &(k.angular_acceleration[t] * (tau * tau) - (spring * beta - k.angular_velocity[t] * tau) * alpha),
                );
                for a in 0..3 {
                    targets[(r, a)] = f_p[a];
                    targets[(r, LINEAR_AXES + a)] = f_q[a];
                }
                targets[(r, 3)] = f[3];
                r += 1;
            }
        }
        let mut gram = phi.transpose() * &phi;
        let scale = gram.diagonal().mean().max(f64::MIN_POSITIVE);
        for i in 0..n {
            gram[(i, i)] += self.cfg.ridge * scale;
        }
        let chol = gram.cholesky().ok_or(PrimitiveError::Singular)?;
        let w = chol.solve(&(phi.transpose() * targets));
        for a in 0..LINEAR_AXES {
            self.linear_weights[a] = w.column(a).iter().copied().collect();
        }
        for a in 0..3 {
            self.rotation_weights[a] = w.column(LINEAR_AXES + a).iter().copied().collect();
        }
        Ok(())
    }

    /// The movement frames of a movement from `start` to `goal` (module docs).
    fn frames(&self, start: &ArmPose, goal: &ArmPose) -> MovementFrames {
        MovementFrames {
            position: movement_frame(
                &(goal.position_m - start.position_m),
                &self.position_reference,
                MIN_DISPLACEMENT_M,
            ),
            rotation: movement_frame(
                &rotation_between(&start.orientation, &goal.orientation),
                &self.rotation_reference,
                MIN_ROTATION_RAD,
            ),
        }
    }

    /// `ψᵢ(θ) θ / Σ ψ(θ)` for every basis.
    fn features(&self, theta: f64) -> Vec<f64> {
        let mut out = Vec::with_capacity(self.centers.len());
        self.features_into(theta, &mut out);
        out
    }

    /// [`Self::features`] into `out`, which keeps its allocation (the 1 kHz loop's path).
    fn features_into(&self, theta: f64, out: &mut Vec<f64>) {
        out.clear();
        out.extend(self.centers.iter().zip(&self.widths).map(|(c, h)| (-h * (theta - c).powi(2)).exp()));
        let sum = out.iter().sum::<f64>().max(1e-300);
        out.iter_mut().for_each(|p| *p = *p * theta / sum);
    }

    /// [`Self::features_into`] leaving out the bases whose Gaussian is below `e⁻¹⁶` at `theta`
    /// (about a tenth of them are left at the defaults): for quick estimates, not execution.
    fn features_near_into(&self, theta: f64, out: &mut Vec<f64>) {
        out.clear();
        out.extend(self.centers.iter().zip(&self.widths).map(|(c, h)| {
            let x = h * (theta - c).powi(2);
            if x > 16.0 {
                0.0
            } else {
                (-x).exp()
            }
        }));
        let sum = out.iter().sum::<f64>().max(1e-300);
        out.iter_mut().for_each(|p| *p = *p * theta / sum);
    }

    /// The state of a movement from `start` (moving at `start_velocity`) to `goal` over the
    /// learned duration, for a caller that owns it and steps it with this DMP
    /// ([`DmpState::step`]).
    pub fn start_state(&self, start: &ArmPose, start_velocity: &PoseVelocity, goal: &ArmPose) -> DmpState {
        self.start_state_over(start, start_velocity, goal, self.duration_s)
    }

    /// [`Self::start_state`] over `duration_s` instead of the learned duration (temporal
    /// scaling: the same path, slower or faster).
    pub fn start_state_over(
        &self,
        start: &ArmPose,
        start_velocity: &PoseVelocity,
        goal: &ArmPose,
        duration_s: f64,
    ) -> DmpState {
        let tau = duration_s;
        let lin_v = [
            start_velocity.linear_m_s.x,
            start_velocity.linear_m_s.y,
            start_velocity.linear_m_s.z,
            start_velocity.gripper_rad_s,
        ];
        DmpState {
            frames: self.frames(start, goal),
            y: linear(start),
            v: lin_v.map(|x| x * tau),
            q: start.orientation,
            eta: start_velocity.angular_rad_s * tau,
            theta: 1.0,
            goal_linear: linear(goal),
            goal_orientation: goal.orientation,
            elapsed_s: 0.0,
            tau_s: tau,
            features: Vec::with_capacity(self.centers.len()),
            approximate: false,
        }
    }

    /// A movement from `origin` to `goal` resumed `elapsed_s` into it, at `now` moving at
    /// `velocity`: the movement frames are the whole movement's and the phase is where that
    /// much time takes it, so the DMP completes the MP under way with the remainder of its
    /// learned shape rather than starting the whole shape again from `now`.
    pub fn resume_state(
        &self,
        origin: &ArmPose,
        now: &ArmPose,
        velocity: &PoseVelocity,
        goal: &ArmPose,
        elapsed_s: f64,
        duration_s: f64,
    ) -> DmpState {
        let mut s = self.start_state_over(now, velocity, goal, duration_s);
        s.frames = self.frames(origin, goal);
        let elapsed_s = elapsed_s.clamp(0.0, duration_s);
        s.theta = (-self.cfg.alpha_theta * elapsed_s / duration_s).exp();
        s.elapsed_s = elapsed_s;
        s
    }

    /// A rollout from `start` (moving at `start_velocity`) to `goal`, over the learned
    /// duration.
    pub fn start(&self, start: &ArmPose, start_velocity: &PoseVelocity, goal: &ArmPose) -> DmpRollout<'_> {
        DmpRollout { dmp: self, state: self.start_state(start, start_velocity, goal) }
    }

    /// The whole trajectory from `start` at rest to `goal`, one pose every `1 / rate_hz`
    /// seconds, until the learned duration has passed and the tool is within `tolerance_m` of
    /// the goal and nearly at rest (at most twice the duration).
    pub fn generate(&self, start: &ArmPose, goal: &ArmPose, rate_hz: f64, tolerance_m: f64) -> Vec<ArmPose> {
        let dt = 1.0 / rate_hz;
        let mut r = self.start(start, &PoseVelocity::default(), goal);
        let mut out = vec![*start];
        while r.state.elapsed_s < 2.0 * self.duration_s {
            out.push(r.step(dt));
            if r.state.elapsed_s >= self.duration_s && r.settled(tolerance_m) {
                break;
            }
        }
        out
    }
}

impl crate::shape::PathModel for CartesianDmp {
    fn kind(&self) -> crate::shape::ModelKind {
        crate::shape::ModelKind::Dmp
    }

    /// [`CartesianDmp::generate`] at the rate that spans the learned duration in `frames`,
    /// resampled to `frames` (a rollout runs until it settles, which may be a little longer).
    fn path(&self, start: &ArmPose, goal: &ArmPose, frames: usize) -> Vec<ArmPose> {
        let frames = frames.max(2);
        let rate_hz = (frames - 1) as f64 / self.duration_s;
        resample(&self.generate(start, goal, rate_hz, 1e-4), frames)
    }
}

/// A tool's velocity: linear (m/s), angular (rad/s, world frame) and the gripper's (rad/s).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PoseVelocity {
    pub linear_m_s: Vector3<f64>,
    pub angular_rad_s: Vector3<f64>,
    pub gripper_rad_s: f64,
}

/// A repulsion from obstacles: the extra acceleration (m/s²) at a tool position and velocity.
pub trait Repulsion {
    fn acceleration(&self, position_m: &Vector3<f64>, velocity_m_s: &Vector3<f64>) -> Vector3<f64>;
}

/// No obstacles.
pub struct NoObstacles;

impl Repulsion for NoObstacles {
    fn acceleration(&self, _: &Vector3<f64>, _: &Vector3<f64>) -> Vector3<f64> {
        Vector3::zeros()
    }
}

/// A DMP's integration state from one start to one goal (sans-IO: the caller passes `dt` and
/// the DMP it was started by). It allocates nothing after [`CartesianDmp::start_state`].
#[derive(Clone, Debug)]
pub struct DmpState {
    frames: MovementFrames,
    y: [f64; LINEAR_AXES],
    /// `τ ẏ`.
    v: [f64; LINEAR_AXES],
    q: UnitQuaternion<f64>,
    /// `τ ω`.
    eta: Vector3<f64>,
    theta: f64,
    goal_linear: [f64; LINEAR_AXES],
    goal_orientation: UnitQuaternion<f64>,
    pub elapsed_s: f64,
    /// `τ`: the learned duration, or the one it was started over.
    tau_s: f64,
    /// The basis activations' buffer.
    features: Vec<f64>,
    /// Leaves out the negligible bases (for quick estimates; [`DmpState::approximate`]).
    approximate: bool,
}

impl DmpState {
    /// Advances by `dt` seconds with `dmp` (the one that started it), the tool pushed by
    /// `repulsion`, and returns the pose reached.
    pub fn step(&mut self, dmp: &CartesianDmp, dt_s: f64, repulsion: &dyn Repulsion) -> ArmPose {
        let substeps = (dt_s / MAX_SUBSTEP_S).ceil().max(1.0) as usize;
        let h = dt_s / substeps as f64;
        for _ in 0..substeps {
            self.substep(dmp, h, repulsion);
        }
        self.elapsed_s += dt_s;
        self.pose()
    }

    fn substep(&mut self, d: &CartesianDmp, h: f64, repulsion: &dyn Repulsion) {
        let (alpha, beta, tau) = (d.cfg.alpha(), d.cfg.beta(), self.tau_s);
        if self.approximate {
            d.features_near_into(self.theta, &mut self.features);
        } else {
            d.features_into(self.theta, &mut self.features);
        }
        let features = &self.features;
        let force = |w: &[f64]| w.iter().zip(features).map(|(w, f)| w * f).sum::<f64>();
        let f_p = self.frames.world_position(&Vector3::from_fn(|a, _| force(&d.linear_weights[a])));
        let f_lin = [f_p.x, f_p.y, f_p.z, force(&d.linear_weights[3])];
        let position = Vector3::new(self.y[0], self.y[1], self.y[2]);
        let push = repulsion.acceleration(&position, &(Vector3::new(self.v[0], self.v[1], self.v[2]) / tau));
        for a in 0..LINEAR_AXES {
            let obstacle = if a < 3 { tau * push[a] } else { 0.0 };
            let dv = (alpha * (beta * (self.goal_linear[a] - self.y[a]) - self.v[a]) + f_lin[a]) / tau + obstacle;
            self.v[a] += dv * h;
            self.y[a] += self.v[a] / tau * h;
        }
        let f_q = self.frames.world_rotation(&Vector3::from_fn(|a, _| force(&d.rotation_weights[a])));
        let spring = rotation_between(&self.q, &self.goal_orientation);
        self.eta += ((spring * beta - self.eta) * alpha + f_q) / tau * h;
        self.q = UnitQuaternion::from_scaled_axis(self.eta / tau * h) * self.q;
        self.theta -= d.cfg.alpha_theta * self.theta / tau * h;
    }

    /// The pose now.
    pub fn pose(&self) -> ArmPose {
        ArmPose {
            position_m: Vector3::new(self.y[0], self.y[1], self.y[2]),
            orientation: self.q,
            gripper_rad: self.y[3],
        }
    }

    /// The same state, integrated with only the bases that matter at each phase: about ten
    /// times cheaper and within `e⁻¹⁶` relative of the exact forcing term, for estimates
    /// (the planner's speed check) rather than execution.
    pub fn approximate(mut self) -> Self {
        self.approximate = true;
        self
    }

    /// The duration it runs over, seconds.
    pub fn duration_s(&self) -> f64 {
        self.tau_s
    }

    /// The velocity now.
    pub fn velocity(&self) -> PoseVelocity {
        let tau_s = self.tau_s;
        PoseVelocity {
            linear_m_s: Vector3::new(self.v[0], self.v[1], self.v[2]) / tau_s,
            angular_rad_s: self.eta / tau_s,
            gripper_rad_s: self.v[3] / tau_s,
        }
    }

    /// The goal's position.
    pub fn goal_position(&self) -> Vector3<f64> {
        Vector3::new(self.goal_linear[0], self.goal_linear[1], self.goal_linear[2])
    }

    /// Within `tolerance_m` of the goal (position) and moving slower than `tolerance_m` per
    /// second.
    pub fn settled(&self, tolerance_m: f64) -> bool {
        (self.pose().position_m - self.goal_position()).norm() < tolerance_m
            && self.velocity().linear_m_s.norm() < tolerance_m
    }
}

/// A [`DmpState`] with the DMP it runs.
#[derive(Clone, Debug)]
pub struct DmpRollout<'a> {
    dmp: &'a CartesianDmp,
    pub state: DmpState,
}

impl DmpRollout<'_> {
    /// Advances by `dt` seconds and returns the pose reached.
    pub fn step(&mut self, dt_s: f64) -> ArmPose {
        self.state.step(self.dmp, dt_s, &NoObstacles)
    }

    /// The pose now.
    pub fn pose(&self) -> ArmPose {
        self.state.pose()
    }

    /// The velocity now.
    pub fn velocity(&self) -> PoseVelocity {
        self.state.velocity()
    }

    /// Within `tolerance_m` of the goal (position) and moving slower than `tolerance_m` per
    /// second.
    pub fn settled(&self, tolerance_m: f64) -> bool {
        self.state.settled(tolerance_m)
    }
}

/// A movement frame: the rotation taking a movement's displacement onto the reference, and
/// the displacement's length over the reference's.
#[derive(Clone, Copy, Debug)]
pub(crate) struct MovementFrame {
    to_reference: UnitQuaternion<f64>,
    scale: f64,
}

/// The frames of a movement's position and orientation.
#[derive(Clone, Copy, Debug)]
pub(crate) struct MovementFrames {
    pub(crate) position: MovementFrame,
    pub(crate) rotation: MovementFrame,
}

impl MovementFrames {
    pub(crate) fn local_position(&self, f: &Vector3<f64>) -> Vector3<f64> {
        self.position.to_reference * f / self.position.scale
    }
    pub(crate) fn local_rotation(&self, f: &Vector3<f64>) -> Vector3<f64> {
        self.rotation.to_reference * f / self.rotation.scale
    }
    pub(crate) fn world_position(&self, f: &Vector3<f64>) -> Vector3<f64> {
        self.position.to_reference.inverse() * f * self.position.scale
    }
    pub(crate) fn world_rotation(&self, f: &Vector3<f64>) -> Vector3<f64> {
        self.rotation.to_reference.inverse() * f * self.rotation.scale
    }
}

/// The frame of `displacement` against `reference` (identity and 1 when either is shorter
/// than `min`).
pub(crate) fn movement_frame(displacement: &Vector3<f64>, reference: &Vector3<f64>, min: f64) -> MovementFrame {
    let (n, r) = (displacement.norm(), reference.norm());
    if n < min || r < min {
        return MovementFrame { to_reference: UnitQuaternion::identity(), scale: 1.0 };
    }
    let to_reference = UnitQuaternion::rotation_between(displacement, reference).unwrap_or_else(|| {
        // Opposite directions: half a turn about any axis perpendicular to them.
        let any = if reference.x.abs() < 0.9 * r { Vector3::x() } else { Vector3::y() };
        UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(reference.cross(&any)), std::f64::consts::PI)
    });
    MovementFrame { to_reference, scale: n / r }
}

/// The reference displacement of a set of movements: the mean length, along the mean
/// direction of the displacements each turned to agree in sign with the longest one (so
/// movements to either side do not cancel).
pub(crate) fn reference(displacements: impl Iterator<Item = Vector3<f64>>) -> Vector3<f64> {
    let d: Vec<Vector3<f64>> = displacements.collect();
    let Some(longest) = d.iter().copied().max_by(|a, b| a.norm().total_cmp(&b.norm())) else {
        return Vector3::zeros();
    };
    let mean_length = d.iter().map(|v| v.norm()).sum::<f64>() / d.len() as f64;
    let direction: Vector3<f64> = d.iter().map(|v| if v.dot(&longest) < 0.0 { -v } else { *v }).sum();
    direction.try_normalize(1e-12).map_or(Vector3::zeros(), |u| u * mean_length)
}

/// Basis centres (uniform in time over `duration_s`, mapped to the phase) and widths (each
/// Gaussian falls to about half at its neighbours).
fn basis(cfg: &DmpConfig, duration_s: f64) -> (Vec<f64>, Vec<f64>) {
    let n = cfg.basis;
    let centers: Vec<f64> =
        (0..n).map(|i| (-cfg.alpha_theta * (i as f64 / (n - 1) as f64 * duration_s) / duration_s).exp()).collect();
    let widths = (0..n)
        .map(|i| {
            let gap = if i + 1 < n { centers[i] - centers[i + 1] } else { centers[i - 1] - centers[i] };
            (2.0f64).ln() / gap.powi(2)
        })
        .collect();
    (centers, widths)
}

/// `poses` resampled to `frames` frames, uniformly in time (lerp and slerp).
pub fn resample(poses: &[ArmPose], frames: usize) -> Vec<ArmPose> {
    if poses.len() == frames {
        return poses.to_vec();
    }
    let last = poses.len() - 1;
    (0..frames)
        .map(|k| {
            let x = k as f64 * last as f64 / (frames - 1) as f64;
            let i = (x.floor() as usize).min(last - 1);
            poses[i].interpolate(&poses[i + 1], x - i as f64)
        })
        .collect()
}

/// Central differences (one-sided at the ends) of the resampled poses.
fn kinematics(poses: &[ArmPose], rate_hz: f64) -> Kinematics {
    let n = poses.len();
    let diff = |i: usize| (i.saturating_sub(1), (i + 1).min(n - 1));
    let span = |(a, b): (usize, usize)| (b - a) as f64 / rate_hz;
    let linear_velocity: Vec<[f64; LINEAR_AXES]> = (0..n)
        .map(|i| {
            let (a, b) = diff(i);
            let (ya, yb) = (linear(&poses[a]), linear(&poses[b]));
            std::array::from_fn(|k| (yb[k] - ya[k]) / span((a, b)))
        })
        .collect();
    let linear_acceleration = (0..n)
        .map(|i| {
            let (a, b) = diff(i);
            std::array::from_fn(|k| (linear_velocity[b][k] - linear_velocity[a][k]) / span((a, b)))
        })
        .collect();
    let angular_velocity: Vec<Vector3<f64>> = (0..n)
        .map(|i| {
            let (a, b) = diff(i);
            rotation_between(&poses[a].orientation, &poses[b].orientation) / span((a, b))
        })
        .collect();
    let angular_acceleration = (0..n)
        .map(|i| {
            let (a, b) = diff(i);
            (angular_velocity[b] - angular_velocity[a]) / span((a, b))
        })
        .collect();
    Kinematics { poses: poses.to_vec(), linear_velocity, linear_acceleration, angular_velocity, angular_acceleration }
}

/// The mean of poses: arithmetic for position and gripper, the normalised sum of
/// sign-aligned quaternions for orientation (close to the Karcher mean for nearby ones).
pub(crate) fn mean_pose(poses: impl Iterator<Item = ArmPose>) -> ArmPose {
    let (mut p, mut g, mut q, mut n) = (Vector3::zeros(), 0.0f64, nalgebra::Vector4::zeros(), 0.0f64);
    let mut first: Option<nalgebra::Vector4<f64>> = None;
    for pose in poses {
        p += pose.position_m;
        g += pose.gripper_rad;
        let c = pose.orientation.coords;
        let reference = *first.get_or_insert(c);
        q += if c.dot(&reference) < 0.0 { -c } else { c };
        n += 1.0;
    }
    let orientation = UnitQuaternion::try_new(nalgebra::Quaternion::from(q), 1e-12).unwrap_or_default();
    ArmPose { position_m: p / n.max(1.0), orientation, gripper_rad: g / n.max(1.0) }
}

#[cfg(test)]
mod tests {
    use super::*;

    use teleop_protocol::pose::min_jerk;

    /// A reach of 40 mm along x with a 10 mm sideways arc, a 0.6 rad turn about z and the
    /// gripper closing, over `frames` frames at 30 Hz.
    fn demo(frames: usize, start: Vector3<f64>) -> Vec<ArmPose> {
        (0..frames)
            .map(|k| {
                let s = k as f64 / (frames - 1) as f64;
                let m = min_jerk(s);
                ArmPose {
                    position_m: start + Vector3::new(0.04 * m, 0.01 * (std::f64::consts::PI * m).sin(), -0.005 * m),
                    orientation: UnitQuaternion::from_euler_angles(0.1, 0.0, 0.6 * m),
                    gripper_rad: 0.5 * (1.0 - m),
                }
            })
            .collect()
    }

    fn learn(demos: &[Vec<ArmPose>]) -> CartesianDmp {
        let d: Vec<Demonstration> = demos.iter().map(|p| Demonstration { poses: p, rate_hz: 30.0 }).collect();
        CartesianDmp::learn(DmpConfig::default(), &d).unwrap()
    }

    #[test]
    fn it_reproduces_its_demonstration() {
        let shown = demo(46, Vector3::new(0.0, 0.0, -0.1));
        let dmp = learn(std::slice::from_ref(&shown));
        assert!((dmp.duration_s - 1.5).abs() < 1e-12);
        let made = dmp.generate(&shown[0], &shown[45], 30.0, 1e-4);
        assert!(made.len() >= 46, "{} poses", made.len());
        let sq: f64 = shown.iter().zip(&made).map(|(a, b)| (a.position_m - b.position_m).norm_squared()).sum();
        let rmse_mm = (sq / 46.0).sqrt() * 1e3;
        assert!(rmse_mm < 0.5, "position RMSE {rmse_mm:.3} mm over a 40 mm reach");
        let worst_rad =
            shown.iter().zip(&made).map(|(a, b)| a.orientation.angle_to(&b.orientation)).fold(0.0, f64::max);
        assert!(worst_rad < 0.01, "orientation off by {worst_rad} rad");
        let worst_grip =
            shown.iter().zip(&made).map(|(a, b)| (a.gripper_rad - b.gripper_rad).abs()).fold(0.0, f64::max);
        assert!(worst_grip < 0.01, "gripper off by {worst_grip} rad");
    }

    #[test]
    fn it_carries_the_shape_to_a_new_goal_and_ends_there() {
        let shown = demo(46, Vector3::zeros());
        let dmp = learn(std::slice::from_ref(&shown));
        let mut goal = shown[45];
        goal.position_m += Vector3::new(0.02, -0.01, 0.0);
        goal.orientation = UnitQuaternion::from_euler_angles(0.1, 0.0, 0.9);
        let made = dmp.generate(&shown[0], &goal, 30.0, 1e-4);
        let end = made[made.len() - 1];
        assert!((end.position_m - goal.position_m).norm() < 1e-4, "ends {:?}", end.position_m);
        assert!(end.orientation.angle_to(&goal.orientation) < 1e-3);
        // The sideways arc survives: halfway, the tool is well off the straight line.
        let mid = made[made.len() / 2].position_m;
        let line = goal.position_m - shown[0].position_m;
        let off = (mid - shown[0].position_m).cross(&line).norm() / line.norm();
        assert!(off > 0.005, "the arc is gone: {off} m off the line");
        assert!(made.iter().all(ArmPose::is_finite));
    }

    #[test]
    fn reaches_in_every_direction_teach_one_shape_that_turns_to_a_new_direction() {
        // Minimum-jerk reaches of 40 mm along +x, −x, +y and −y, with turns of ±0.5 rad.
        let reach = |dir: Vector3<f64>, turn: f64| -> Vec<ArmPose> {
            (0..46)
                .map(|k| {
                    let m = min_jerk(k as f64 / 45.0);
                    ArmPose {
                        position_m: dir * 0.04 * m,
                        orientation: UnitQuaternion::from_euler_angles(0.0, 0.0, turn * m),
                        gripper_rad: 0.0,
                    }
                })
                .collect()
        };
        let demos = [
            reach(Vector3::x(), 0.5),
            reach(-Vector3::x(), -0.5),
            reach(Vector3::y(), -0.5),
            reach(-Vector3::y(), 0.5),
        ];
        let dmp = learn(&demos);
        // A diagonal reach of 30 mm with a 0.3 rad turn: the same minimum-jerk course.
        let dir = Vector3::new(1.0, 1.0, 0.0).normalize();
        let want: Vec<ArmPose> = (0..46)
            .map(|k| {
                let m = min_jerk(k as f64 / 45.0);
                ArmPose {
                    position_m: dir * 0.03 * m,
                    orientation: UnitQuaternion::from_euler_angles(0.0, 0.0, 0.3 * m),
                    gripper_rad: 0.0,
                }
            })
            .collect();
        let made = dmp.generate(&want[0], &want[45], 30.0, 1e-4);
        let sq: f64 = want.iter().zip(&made).map(|(a, b)| (a.position_m - b.position_m).norm_squared()).sum();
        let rmse_mm = (sq / 46.0).sqrt() * 1e3;
        assert!(rmse_mm < 0.5, "position RMSE {rmse_mm:.3} mm on a 30 mm reach in a new direction");
        let worst_rad = want.iter().zip(&made).map(|(a, b)| a.orientation.angle_to(&b.orientation)).fold(0.0, f64::max);
        assert!(worst_rad < 0.02, "orientation off by {worst_rad} rad");
    }

    #[test]
    fn demonstrations_are_resampled_to_their_median_length_and_give_a_mean_goal() {
        let a = demo(40, Vector3::zeros());
        let b = demo(50, Vector3::new(0.002, 0.0, 0.0));
        let c = demo(61, Vector3::new(-0.002, 0.0, 0.0));
        let dmp = learn(&[a.clone(), b.clone(), c]);
        assert!((dmp.duration_s - 49.0 / 30.0).abs() < 1e-12, "median length 50 frames");
        let expected = (a[39].position_m + b[49].position_m + Vector3::new(0.038, 0.0, -0.005)) / 3.0;
        assert!((dmp.mean_goal.position_m - expected).norm() < 1e-9, "{:?}", dmp.mean_goal.position_m);
        let made = dmp.generate(&b[0], &b[49], 30.0, 1e-4);
        let err = (made[25].position_m - b[25].position_m).norm();
        assert!(err < 1e-3, "halfway {err} m from the median demonstration");
    }

    #[test]
    fn a_rollout_starts_at_the_velocity_it_is_handed() {
        let shown = demo(46, Vector3::zeros());
        let dmp = learn(std::slice::from_ref(&shown));
        let v0 = PoseVelocity {
            linear_m_s: Vector3::new(0.0, 0.02, 0.0),
            angular_rad_s: Vector3::new(0.0, 0.0, -0.3),
            gripper_rad_s: 0.0,
        };
        let mut r = dmp.start(&shown[0], &v0, &shown[45]);
        r.step(1e-3);
        let v = r.velocity();
        assert!((v.linear_m_s.y - 0.02).abs() < 0.002, "{:?}", v.linear_m_s);
        assert!((v.angular_rad_s.z + 0.3).abs() < 0.03, "{:?}", v.angular_rad_s);
        assert!((r.pose().position_m - shown[0].position_m).norm() < 1e-4, "no jump in pose");
    }

    #[test]
    fn a_movement_resumed_halfway_follows_the_rest_of_its_shape() {
        let shown = demo(46, Vector3::zeros());
        let dmp = learn(std::slice::from_ref(&shown));
        let half = 23;
        let dt = 1.0 / 30.0;
        let v = PoseVelocity {
            linear_m_s: (shown[half + 1].position_m - shown[half - 1].position_m) / (2.0 * dt),
            ..PoseVelocity::default()
        };
        let mut resumed = dmp.resume_state(&shown[0], &shown[half], &v, &shown[45], half as f64 * dt, dmp.duration_s);
        let mut restarted = dmp.start_state(&shown[half], &v, &shown[45]);
        let (mut e_resumed, mut e_restarted) = (0.0f64, 0.0f64);
        for k in half + 1..46 {
            let a = resumed.step(&dmp, dt, &NoObstacles);
            let b = restarted.step(&dmp, dt, &NoObstacles);
            e_resumed = e_resumed.max((a.position_m - shown[k].position_m).norm());
            e_restarted = e_restarted.max((b.position_m - shown[k].position_m).norm());
        }
        assert!(e_resumed < 1e-3, "resumed: {e_resumed} m off the demonstration");
        assert!(e_resumed < 0.5 * e_restarted, "resumed {e_resumed} m, restarted {e_restarted} m");
    }

    #[test]
    fn bad_demonstrations_and_settings_are_refused_with_the_reason() {
        let good = demo(10, Vector3::zeros());
        let mut nan = good.clone();
        nan[3].position_m.x = f64::NAN;
        let cases: [(&[ArmPose], f64, &str); 3] =
            [(&nan, 30.0, "not finite"), (&good[..2], 30.0, "at least 3"), (&good, 0.0, "rate")];
        for (poses, rate_hz, want) in cases {
            let e = CartesianDmp::learn(DmpConfig::default(), &[Demonstration { poses, rate_hz }]).unwrap_err();
            assert!(e.to_string().contains(want), "{e}");
        }
        assert!(matches!(CartesianDmp::learn(DmpConfig::default(), &[]), Err(PrimitiveError::NoDemonstrations)));
        let bad = DmpConfig { basis: 1, ..DmpConfig::default() };
        let e = CartesianDmp::learn(bad, &[Demonstration { poses: &good, rate_hz: 30.0 }]).unwrap_err();
        assert!(e.to_string().contains("basis"), "{e}");
    }
}
