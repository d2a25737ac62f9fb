//! Predictor interfaces and the classical predictors.
//!
//! - [`ShortTermPredictor`]: fills lost packets in short-term recovery, one surgeon-rate
//!   command at a time, and takes every real command, late ones included. Here: [`Hold`]
//!   (no motion: what happens without recovery) and, as [`SequentialPredictor`]s that
//!   [`crate::in_sequence::InSequence`] feeds in sequence order, [`ConstantVelocity`] (the
//!   mean of the last real commands) and [`KalmanPredictor`] (a constant-acceleration Kalman
//!   filter per command axis); the quaternion UKF is in [`crate::ukf`]. Learned predictors
//!   implement the same traits in a crate above this one.
//! - [`LongTermPlanner`]: drives the arm to the safe state once the link is gone.
//!   [`DecelerateToStop`] ramps the last velocity down to zero and reports the safe state when
//!   stopped; the movement-primitive library will implement the same trait.
//!
//! Which of them a configuration names is decided by the registry in `patient-stack`.
//!
//! A predictor may fail (`Err`); the controller then falls back to the next safer behaviour.

use std::collections::VecDeque;

use nalgebra::{UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use teleop_protocol::pose::{ArmDelta, ArmPose, BimanualDelta};
use teleop_protocol::wire::ARM_COUNT;
use thiserror::Error;

use crate::context::MotionContext;

#[derive(Debug, Error, Clone, PartialEq)]
pub enum PredictorError {
    #[error("predictor produced a non-finite command")]
    NonFinite,
    #[error("predictor failed: {0}")]
    Failed(String),
}

/// Where [`ShortTermPredictor::observe`] put a real command.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Observation {
    /// In its slot of the sequence (new, or late in place of its prediction).
    Placed,
    /// Late beyond what the predictor can still revise; the controller counts it.
    OutsideWindow,
}

/// Predicts surgeon commands during short-term recovery. The controller calls it with every
/// real command it executes or reconciles, in arrival order: a late command (its slot was
/// predicted) comes after newer ones, and the predictor places it by `seq`.
pub trait ShortTermPredictor: Send {
    fn name(&self) -> &'static str;
    /// Observes the real surgeon command of `seq`, new or late.
    fn observe(&mut self, seq: u64, command: &BimanualDelta) -> Observation;
    /// Predicts the command of `seq`, newer than every sequence number seen so far.
    fn predict(&mut self, seq: u64) -> Result<BimanualDelta, PredictorError>;
    /// Forgets the history (after an E-Stop reset).
    fn reset(&mut self);
    /// Offers a learned model's predicted horizon (`crate::horizon`); returns whether it was
    /// kept. Predictors that do not use horizons refuse it.
    fn offer_horizon(&mut self, _horizon: crate::horizon::Horizon) -> bool {
        false
    }
    /// What a horizon-driven predictor did with its horizons; `None` for the others.
    fn horizon_counters(&self) -> Option<crate::horizon::HorizonCounters> {
        None
    }
}

/// A predictor that is a recursion over the command stream in sequence order: one step per
/// command, real ([`observe`](Self::observe)) or predicted ([`predict_next`](Self::predict_next)).
/// [`crate::in_sequence::InSequence`] turns it into a [`ShortTermPredictor`] that also takes
/// late commands, by rewind and replay, so it must be cheap to clone.
pub trait SequentialPredictor: Clone + Send {
    fn name(&self) -> &'static str;
    /// The next step is this real command.
    fn observe(&mut self, command: &BimanualDelta);
    /// The next step is predicted: its command.
    fn predict_next(&mut self) -> Result<BimanualDelta, PredictorError>;
    /// Forgets the history.
    fn reset(&mut self);
}

/// What a long-term planner starts from.
#[derive(Clone, Copy, Debug)]
pub struct PlannerStart {
    pub now_ns: u64,
    /// Recent tool velocity of each arm, m/s, in the base frame.
    pub velocity_m_s: [Vector3<f64>; ARM_COUNT],
    /// The latest recognized activity (`crate::context`), however old: the planner judges
    /// its age against `now_ns`.
    pub context: Option<MotionContext>,
}

/// What a long-term planner planned and did, for the session summary (`long_term.plan`).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct PlanReport {
    /// The planner's name.
    pub planner: &'static str,
    pub started_ns: u64,
    /// When the plan ended (its last step done, or a fault).
    pub ended_ns: Option<u64>,
    pub steps: Vec<PlannedStepReport>,
    /// When the plan made off the control thread was adopted (`None` for a plan made at once
    /// at `started_ns`, or none adopted).
    pub adopted_ns: Option<u64>,
    /// Why the plan could not be made and the planner decelerated to a stop instead.
    pub fallback_reason: Option<String>,
    /// What the plan was made from: the planner's task state and the MPs it used.
    pub from: Option<String>,
}

/// One step of a plan.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PlannedStepReport {
    /// The MP's label.
    pub mp: &'static str,
    /// The arm (index) that does it.
    pub arm: usize,
    /// The model that generates it (`dmp`, `min_jerk`).
    pub model: &'static str,
    /// The step's goal position in the task frame, metres.
    pub goal_m: [f64; 3],
    /// How long the step ran, seconds (`None` while under way or not begun).
    pub ran_s: Option<f64>,
    /// Whether it settled on its goal (false: it ran out of time and the plan went on).
    pub settled: Option<bool>,
}

/// One control iteration of a long-term plan.
#[derive(Clone, Copy, Debug)]
pub struct PlannerStep {
    pub delta: BimanualDelta,
    /// True once the safe state is reached; the controller then enters E-Stop.
    pub safe_state_reached: bool,
}

/// A long-term plan being made off the control thread: the planner's snapshot of what it
/// plans from, run once on a worker (the live node's planner thread; in virtual time, at
/// once, its result handed over after the modelled latency). Making the plan is a pure
/// function of the snapshot, so resim, which makes it again, gets the same plan.
pub trait PlanJob: Send {
    fn run(self: Box<Self>) -> PlanOutcome;
}

/// A plan made by a [`PlanJob`], for the planner that asked for it ([`LongTermPlanner::adopt`]
/// downcasts it to its own type).
pub type PlanOutcome = Box<dyn std::any::Any + Send>;

/// How a planner began Long-Term Recovery ([`LongTermPlanner::begin`]).
pub enum PlanBegin {
    /// It planned at once; its steps run from this tick.
    Started,
    /// Its plan is this job, to run off the control thread; until its outcome is adopted the
    /// planner's steps decelerate the arms from their velocity at the start.
    Deferred(Box<dyn PlanJob>),
}

/// Generates motion to the safe state during long-term recovery.
pub trait LongTermPlanner: Send {
    fn name(&self) -> &'static str;
    /// Plans now and starts the plan at `start.now_ns` (the whole plan on the calling thread).
    fn start(&mut self, start: &PlannerStart) -> Result<(), PredictorError>;
    /// Begins Long-Term Recovery (the controller calls this at `T_max`). The default plans at
    /// once ([`start`](Self::start)); a planner whose plan costs more than a control period
    /// returns it as a job ([`PlanBegin::Deferred`]) and is handed the job's outcome later.
    fn begin(&mut self, start: &PlannerStart) -> Result<PlanBegin, PredictorError> {
        self.start(start).map(|()| PlanBegin::Started)
    }
    /// The outcome of the job [`begin`](Self::begin) returned: the plan runs from `now_ns`,
    /// from where the arms are then. A planner that never defers refuses it.
    fn adopt(&mut self, _outcome: PlanOutcome, _now_ns: u64) -> Result<(), PredictorError> {
        Err(PredictorError::Failed(format!("{} plans at once: it has no plan to adopt", self.name())))
    }
    fn step(&mut self, now_ns: u64) -> Result<PlannerStep, PredictorError>;
    /// The executed tool poses (setpoints, task frame) after every iteration, in every mode,
    /// with the latest recognized activity: a planner that tracks the task reads them. The
    /// default ignores them.
    fn observe_executed(&mut self, _now_ns: u64, _poses: &[ArmPose; ARM_COUNT], _context: Option<&MotionContext>) {}
    /// The last plan, for planners that plan.
    fn report(&self) -> Option<PlanReport> {
        None
    }
    /// Whether the grasper of `arm` holds a peg, for planners that track the task (the
    /// controller then predicts no opening of its jaw). The default tracks nothing.
    fn holds_peg(&self, _arm: usize) -> bool {
        false
    }
}

/// `[predictor.kalman]`
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct KalmanConfig {
    /// Variance of the per-packet change of acceleration (process noise), in (command unit)²
    /// per packet² — metres for position axes, radians for the gripper.
    pub process_noise: f64,
    /// Variance of a measured command (tremor, quantisation).
    pub measurement_noise: f64,
    /// Per predicted packet the acceleration is multiplied by this (open-loop damping, so a
    /// long gap cannot extrapolate quadratically); 1 = none.
    pub open_loop_acceleration_decay: f64,
}

impl Default for KalmanConfig {
    fn default() -> Self {
        Self { process_noise: 1e-16, measurement_noise: 1e-9, open_loop_acceleration_decay: 0.99 }
    }
}

/// Number of filtered axes per arm: Δp x, y, z and Δg.
const KF_AXES: usize = 4;

/// One axis: state (v, a) = (command per packet, its change per packet), covariance P.
#[derive(Clone, Copy, Debug)]
struct AxisFilter {
    x: [f64; 2],
    p: [[f64; 2]; 2],
}

impl AxisFilter {
    fn new() -> Self {
        Self { x: [0.0, 0.0], p: [[1e-6, 0.0], [0.0, 1e-6]] }
    }

    /// x ← F x, P ← F P Fᵀ + Q with F = [[1, 1], [0, decay]], Q = diag(0, q).
    fn predict(&mut self, q: f64, decay: f64) {
        let [v, a] = self.x;
        self.x = [v + a, decay * a];
        let p = self.p;
        let p00 = p[0][0] + p[0][1] + p[1][0] + p[1][1];
        let p01 = decay * (p[0][1] + p[1][1]);
        let p11 = decay * decay * p[1][1] + q;
        self.p = [[p00, p01], [p01, p11]];
    }

    /// Update with a measured command z (H = [1, 0]).
    fn update(&mut self, z: f64, r: f64) {
        let s = self.p[0][0] + r;
        if !(s > 0.0 && s.is_finite()) {
            return;
        }
        let k = [self.p[0][0] / s, self.p[1][0] / s];
        let y = z - self.x[0];
        self.x = [self.x[0] + k[0] * y, self.x[1] + k[1] * y];
        let p = self.p;
        self.p =
            [[(1.0 - k[0]) * p[0][0], (1.0 - k[0]) * p[0][1]], [p[1][0] - k[1] * p[0][0], p[1][1] - k[1] * p[0][1]]];
    }
}

/// The Kalman-filter baseline: on each arm's Δp x, y, z and Δg, a constant-acceleration
/// filter whose measurement is the command itself (a velocity, in per-packet units). It
/// filters the *command*, not an integrated position, so packets lost for good do not bias
/// it. Predicting through a gap runs the filter open loop with the acceleration decaying by
/// `open_loop_acceleration_decay` per packet. Orientation repeats the last rotation delta
/// (the quaternion UKF is a separate predictor).
#[derive(Clone, Debug)]
pub struct KalmanPredictor {
    cfg: KalmanConfig,
    axes: [[AxisFilter; KF_AXES]; ARM_COUNT],
    last_rotation: [UnitQuaternion<f64>; ARM_COUNT],
    /// A command has been observed (the state holds something to propagate). Every packet,
    /// observed or predicted, is one process step.
    observed: bool,
}

impl KalmanPredictor {
    pub fn new(cfg: KalmanConfig) -> Self {
        Self {
            cfg,
            axes: [[AxisFilter::new(); KF_AXES]; ARM_COUNT],
            last_rotation: [UnitQuaternion::identity(); ARM_COUNT],
            observed: false,
        }
    }
}

impl SequentialPredictor for KalmanPredictor {
    fn name(&self) -> &'static str {
        "kalman"
    }
    fn observe(&mut self, command: &BimanualDelta) {
        for a in 0..ARM_COUNT {
            let d = &command.arms[a];
            let z = [d.delta_position_m.x, d.delta_position_m.y, d.delta_position_m.z, d.delta_gripper_rad];
            for (f, z) in self.axes[a].iter_mut().zip(z) {
                if self.observed {
                    f.predict(self.cfg.process_noise, 1.0);
                }
                f.update(z, self.cfg.measurement_noise);
            }
            self.last_rotation[a] = d.delta_orientation;
        }
        self.observed = true;
    }
    fn predict_next(&mut self) -> Result<BimanualDelta, PredictorError> {
        let mut out = BimanualDelta::zero();
        for a in 0..ARM_COUNT {
            for f in self.axes[a].iter_mut() {
                f.predict(self.cfg.process_noise, self.cfg.open_loop_acceleration_decay);
            }
            let v: [f64; KF_AXES] = std::array::from_fn(|i| self.axes[a][i].x[0]);
            out.arms[a] = ArmDelta {
                delta_position_m: Vector3::new(v[0], v[1], v[2]),
                delta_orientation: self.last_rotation[a],
                delta_gripper_rad: v[3],
            };
        }
        if out.is_finite() {
            Ok(out)
        } else {
            Err(PredictorError::NonFinite)
        }
    }
    fn reset(&mut self) {
        *self = Self::new(self.cfg.clone());
    }
}

/// No motion.
pub struct Hold;

impl ShortTermPredictor for Hold {
    fn name(&self) -> &'static str {
        "hold"
    }
    fn observe(&mut self, _: u64, _: &BimanualDelta) -> Observation {
        Observation::Placed
    }
    fn predict(&mut self, _: u64) -> Result<BimanualDelta, PredictorError> {
        Ok(BimanualDelta::zero())
    }
    fn reset(&mut self) {}
}

/// Constant-velocity extrapolation: the mean position and gripper delta of the last
/// `history` real commands, and the last real rotation delta.
#[derive(Debug)]
pub struct ConstantVelocity {
    history: usize,
    recent: VecDeque<BimanualDelta>,
}

impl Clone for ConstantVelocity {
    fn clone(&self) -> Self {
        Self { history: self.history, recent: self.recent.clone() }
    }
    /// Reuses the buffer: [`crate::in_sequence::InSequence`] copies states on the 1 kHz path.
    fn clone_from(&mut self, source: &Self) {
        self.history = source.history;
        self.recent.clone_from(&source.recent);
    }
}

impl ConstantVelocity {
    pub fn new(history: usize) -> Self {
        Self { history: history.max(1), recent: VecDeque::with_capacity(history.max(1)) }
    }
}

impl SequentialPredictor for ConstantVelocity {
    fn name(&self) -> &'static str {
        "constant_velocity"
    }
    fn observe(&mut self, command: &BimanualDelta) {
        if self.recent.len() == self.history {
            self.recent.pop_front();
        }
        self.recent.push_back(*command);
    }
    fn predict_next(&mut self) -> Result<BimanualDelta, PredictorError> {
        let Some(last) = self.recent.back() else { return Ok(BimanualDelta::zero()) };
        let n = self.recent.len() as f64;
        let mut out = BimanualDelta::zero();
        for a in 0..ARM_COUNT {
            let dp: Vector3<f64> = self.recent.iter().map(|c| c.arms[a].delta_position_m).sum::<Vector3<f64>>() / n;
            let dg = self.recent.iter().map(|c| c.arms[a].delta_gripper_rad).sum::<f64>() / n;
            out.arms[a] = ArmDelta {
                delta_position_m: dp,
                delta_orientation: last.arms[a].delta_orientation,
                delta_gripper_rad: dg,
            };
        }
        if out.is_finite() {
            Ok(out)
        } else {
            Err(PredictorError::NonFinite)
        }
    }
    fn reset(&mut self) {
        self.recent.clear();
    }
}

/// Ramps the tool velocity linearly to zero over `stop_duration_ns`, then holds; the safe
/// state is "stopped". (Until the movement-primitive library lands, "current transfer
/// complete" cannot be planned, so stopping in place is the safe state.)
pub struct DecelerateToStop {
    stop_duration_ns: u64,
    start_ns: u64,
    last_ns: u64,
    v0: [Vector3<f64>; ARM_COUNT],
}

impl DecelerateToStop {
    pub fn new(stop_duration_ms: f64) -> Self {
        Self {
            stop_duration_ns: (stop_duration_ms.max(0.0) * 1e6) as u64,
            start_ns: 0,
            last_ns: 0,
            v0: [Vector3::zeros(); ARM_COUNT],
        }
    }

    fn speed_factor(&self, t_ns: u64) -> f64 {
        if self.stop_duration_ns == 0 {
            return 0.0;
        }
        let elapsed = t_ns.saturating_sub(self.start_ns) as f64;
        (1.0 - elapsed / self.stop_duration_ns as f64).max(0.0)
    }
}

impl LongTermPlanner for DecelerateToStop {
    fn name(&self) -> &'static str {
        "decelerate_to_stop"
    }
    fn start(&mut self, start: &PlannerStart) -> Result<(), PredictorError> {
        if start.velocity_m_s.iter().any(|v| v.iter().any(|c| !c.is_finite())) {
            return Err(PredictorError::NonFinite);
        }
        self.start_ns = start.now_ns;
        self.last_ns = start.now_ns;
        self.v0 = start.velocity_m_s;
        Ok(())
    }
    fn step(&mut self, now_ns: u64) -> Result<PlannerStep, PredictorError> {
        let dt_s = now_ns.saturating_sub(self.last_ns) as f64 / 1e9;
        // Trapezoid between the speed factors at the two ends of the step.
        let f = 0.5 * (self.speed_factor(self.last_ns) + self.speed_factor(now_ns));
        self.last_ns = now_ns;
        let mut delta = BimanualDelta::zero();
        for a in 0..ARM_COUNT {
            delta.arms[a] = ArmDelta {
                delta_position_m: self.v0[a] * (f * dt_s),
                delta_orientation: UnitQuaternion::identity(),
                delta_gripper_rad: 0.0,
            };
        }
        Ok(PlannerStep { delta, safe_state_reached: self.speed_factor(now_ns) == 0.0 })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn delta_x(x: f64) -> BimanualDelta {
        let mut d = BimanualDelta::zero();
        d.arms[0].delta_position_m.x = x;
        d
    }

    #[test]
    fn constant_velocity_repeats_recent_mean() {
        let mut p = ConstantVelocity::new(4);
        assert_eq!(p.predict_next().unwrap(), BimanualDelta::zero(), "no history: no motion");
        for x in [1.0, 2.0, 3.0, 4.0, 5.0] {
            p.observe(&delta_x(x * 1e-4));
        }
        let pred = p.predict_next().unwrap();
        assert!((pred.arms[0].delta_position_m.x - 3.5e-4).abs() < 1e-12);
        p.reset();
        assert_eq!(p.predict_next().unwrap(), BimanualDelta::zero());
    }

    #[test]
    fn kalman_tracks_accelerating_commands_and_stays_bounded_open_loop() {
        let mut k = KalmanPredictor::new(KalmanConfig::default());
        assert_eq!(k.predict_next().unwrap(), BimanualDelta::zero(), "no history: no motion");
        k.reset();
        // Commands growing linearly: 1e-6 m more per packet (constant acceleration).
        for s in 0..200u64 {
            k.observe(&delta_x(1e-5 + s as f64 * 1e-6));
        }
        let next = k.predict_next().unwrap().arms[0].delta_position_m.x;
        let truth = 1e-5 + 200.0 * 1e-6;
        assert!((next - truth).abs() / truth < 0.02, "predicted {next}, truth {truth}");
        // Constant velocity would lag by a whole acceleration step or more.
        let mut cv = ConstantVelocity::new(5);
        for s in 0..200u64 {
            cv.observe(&delta_x(1e-5 + s as f64 * 1e-6));
        }
        let cv_next = cv.predict_next().unwrap().arms[0].delta_position_m.x;
        assert!((cv_next - truth).abs() > 2.0 * (next - truth).abs(), "kalman {next} vs cv {cv_next}");
        // 1000 open-loop predictions (2 s at 500 Hz): damped, finite, bounded.
        let mut last = 0.0;
        for _ in 0..1000 {
            last = k.predict_next().unwrap().arms[0].delta_position_m.x;
        }
        assert!(last.is_finite() && last < truth + 100.0 * 1e-6 + 1e-9, "grew to {last}");
    }

    #[test]
    fn kalman_smooths_noisy_constant_commands() {
        let mut k = KalmanPredictor::new(KalmanConfig::default());
        let mut rng = 12345u64;
        let mut noise = || {
            rng = rng.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((rng >> 33) as f64 / (1u64 << 31) as f64 - 0.5) * 2e-5
        };
        let mut last_raw = 0.0;
        for _ in 0..500 {
            last_raw = 5e-5 + noise();
            k.observe(&delta_x(last_raw));
        }
        let p = k.predict_next().unwrap().arms[0].delta_position_m.x;
        assert!((p - 5e-5).abs() < 5e-6, "filtered {p}, raw last {last_raw}");
    }

    #[test]
    fn deceleration_travels_half_v0_t_and_stops() {
        let mut d = DecelerateToStop::new(100.0);
        let mut v = [Vector3::zeros(); ARM_COUNT];
        v[0] = Vector3::new(0.1, 0.0, 0.0);
        d.start(&PlannerStart { now_ns: 0, velocity_m_s: v, context: None }).unwrap();
        let mut x = 0.0;
        let mut reached_at = None;
        for k in 1..=150u64 {
            let st = d.step(k * 1_000_000).unwrap();
            x += st.delta.arms[0].delta_position_m.x;
            if st.safe_state_reached && reached_at.is_none() {
                reached_at = Some(k);
            }
        }
        assert!((x - 0.5 * 0.1 * 0.1).abs() < 1e-9, "distance {x}");
        assert_eq!(reached_at, Some(100));
        let mut bad = v;
        bad[1].y = f64::NAN;
        assert!(d.start(&PlannerStart { now_ns: 0, velocity_m_s: bad, context: None }).is_err());
    }
}
