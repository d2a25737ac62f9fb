//! The patient-side configuration (`configs/patient.toml` documents every key and default).

use std::path::Path;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use patient_core::controller::ControllerConfig;
use patient_core::horizon::HorizonConfig;
use patient_core::in_sequence::DEFAULT_LATE_WINDOW_PACKETS;
use patient_core::predictor::KalmanConfig;
use patient_core::timer::AdaptiveTimerConfig;
use patient_core::ukf::UkfConfig;

use crate::registry::{self, ShortTermKind, TimerKind};
use patient_robot::arm::RobotConfig;
use patient_robot::psm::ARM_JOINTS;
use teleop_protocol::frame::{RegistrationConfig, TaskFrame};

#[derive(Debug, Error)]
pub enum ConfigError {
    #[error("patient config {path}: {message}")]
    Read { path: String, message: String },
    #[error("patient config{where_}: {message}")]
    Parse { where_: String, message: String },
    /// `where_` is " PATH" once the file is known (as for `Parse`).
    #[error("patient config{where_}: `{key}` {message}")]
    Invalid { where_: String, key: String, message: String },
}

/// `[timer]`
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TimerConfig {
    /// A name in [`registry::TIMER_KINDS`]: "mean" | "median" | "median_std" |
    /// "median_c_sigma" | "adaptive" | "never_fire".
    pub kind: &'static TimerKind,
    /// Floor on the margin: `T_switch ≥ M̂ + min_margin_ms` (see `patient_core::timer`).
    pub min_margin_ms: f64,
    pub median_c_sigma: MedianCSigmaConfig,
    pub adaptive: AdaptiveTimerConfig,
}

impl Default for TimerConfig {
    fn default() -> Self {
        Self {
            kind: &registry::MEDIAN_STD,
            min_margin_ms: 1.0,
            median_c_sigma: MedianCSigmaConfig::default(),
            adaptive: AdaptiveTimerConfig::default(),
        }
    }
}

/// `[timer.median_c_sigma]`: `T_switch = M̂ + c·σ̂`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MedianCSigmaConfig {
    /// The margin in standard deviations, `c ≥ 0` (1 is Median+Std).
    pub c: f64,
}

impl Default for MedianCSigmaConfig {
    fn default() -> Self {
        Self { c: 2.0 }
    }
}

/// `[predictor]`
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PredictorConfig {
    /// A name in [`registry::SHORT_TERM_KINDS`]: "hold" (no recovery) | "constant_velocity" |
    /// "kalman" | "ukf" | "transformer" | "transformer_no_mp".
    pub short_term: &'static ShortTermKind,
    /// Real commands averaged by the constant-velocity predictor.
    pub constant_velocity_history: usize,
    /// Time the long-term planner takes to bring the arm to rest, milliseconds.
    pub long_term_stop_ms: f64,
    /// How far back, in sequence numbers, a late real command still reaches the predictor's
    /// state (rewind and replay, `patient_core::in_sequence`); each replay costs at most this
    /// many filter steps; 0 feeds no late command back.
    pub late_window_packets: u64,
    /// The live node's model for a horizon-driven `short_term` (`transformer`,
    /// `transformer_no_mp`): [`PredictorConfig::SHIPPED`] (the embedded `predictor_all` or
    /// `predictor_no_mp_all`) or the path of a saved model without its extension (from
    /// `train predictor --fold all`). The harness uses fold models instead (`eval`).
    pub horizon_model: String,
    pub kalman: KalmanConfig,
    pub ukf: UkfConfig,
    pub transformer: HorizonConfig,
}

impl PredictorConfig {
    /// `horizon_model`: the model embedded in the binary (`models/predictor/`).
    pub const SHIPPED: &'static str = "shipped";
}

impl Default for PredictorConfig {
    fn default() -> Self {
        Self {
            short_term: &registry::CONSTANT_VELOCITY,
            constant_velocity_history: 5,
            long_term_stop_ms: 300.0,
            late_window_packets: DEFAULT_LATE_WINDOW_PACKETS,
            horizon_model: Self::SHIPPED.into(),
            kalman: KalmanConfig::default(),
            ukf: UkfConfig::default(),
            transformer: HorizonConfig::default(),
        }
    }
}

/// The PD loop runs at least this many times faster than its closed-loop bandwidth: a
/// critically damped PD discretised at rate `r` behaves as designed only for bandwidths well
/// below `r / 2π`; 10 keeps the discretisation error small (20 Hz at 1 kHz is 50×).
pub const PD_RATE_PER_BANDWIDTH: f64 = 10.0;

/// `[task_frame]`: the pegboard frame's registration to each PSM's base
/// (`teleop_protocol::frame`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TaskFrameConfig {
    /// PSM1 (arm 0, the right grasper of the synthetic set).
    pub psm1: RegistrationConfig,
    /// PSM2 (arm 1, the left grasper).
    pub psm2: RegistrationConfig,
}

impl Default for TaskFrameConfig {
    /// The synthetic board's rest pose of each grasper (`teleop_data::synthetic::rest_pose`:
    /// (±0.030, 0, 0.050) m, tool rolled by π and yawed by ∓0.3 rad) on the simulated PSM's
    /// home pose (forward kinematics of the default `home_joints`: (0, 0, −0.1237) m, rolled
    /// by −π and yawed by π/2), board axes parallel to the bases': `t = home − rest`, `R = I`,
    /// `C = Rz(−(π/2 ± 0.3))`. A test checks the match.
    fn default() -> Self {
        let arm = |x: f64, yaw: f64| RegistrationConfig {
            base_from_task_translation_m: [x, 0.0, -0.1737],
            base_from_task_rpy_rad: [0.0; 3],
            tool_correction_rpy_rad: [0.0, 0.0, yaw],
        };
        Self {
            psm1: arm(-0.030, -(std::f64::consts::FRAC_PI_2 + 0.3)),
            psm2: arm(0.030, -(std::f64::consts::FRAC_PI_2 - 0.3)),
        }
    }
}

impl TaskFrameConfig {
    /// The registrations, ready to map poses.
    pub fn task_frame(&self) -> TaskFrame {
        TaskFrame::from_config(&[self.psm1, self.psm2])
    }
}

/// `[recognizer]`: the live node's MP recognizer (`patient-learned`), run off the control
/// thread on the measured poses in the task frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RecognizerSettings {
    /// [`RecognizerSettings::SHIPPED`], the path of a saved model without its extension
    /// (`DIR/recognizer_all` for `DIR/recognizer_all.safetensors` and `.json`), or
    /// [`RecognizerSettings::OFF`].
    pub model: String,
}

impl RecognizerSettings {
    /// The shipped model embedded in the binary (`models/recognizer/recognizer_all`).
    pub const SHIPPED: &'static str = "shipped";
    /// No recognizer: the `MotionContext` slot stays empty.
    pub const OFF: &'static str = "off";
}

impl Default for RecognizerSettings {
    fn default() -> Self {
        Self { model: Self::SHIPPED.into() }
    }
}

/// The whole patient configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PatientConfig {
    /// Recovery-controller iteration period, microseconds.
    pub control_period_us: u64,
    /// Feedback (and pose recording) rate, Hz.
    pub feedback_rate_hz: f64,
    pub timer: TimerConfig,
    pub predictor: PredictorConfig,
    pub controller: ControllerConfig,
    pub robot: RobotConfig,
    pub task_frame: TaskFrameConfig,
    pub task: TaskConfig,
    pub long_term: LongTermConfig,
    pub recognizer: RecognizerSettings,
}

/// `[long_term]`: Long-Term Recovery, once the link is gone for `T_max`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LongTermConfig {
    /// A name in [`registry::LONG_TERM_KINDS`]: "decelerate_to_stop" | "primitives".
    pub kind: &'static registry::LongTermKind,
    /// The DMP library of "primitives": [`LongTermConfig::SHIPPED`] (embedded,
    /// `models/primitives/library_all.json`) or the path of a library file
    /// (`patient-side train primitives`).
    pub library: String,
    /// `[long_term.primitives]`: how the plan runs (`patient_primitives::planner`).
    pub primitives: patient_primitives::planner::PlannerConfig,
}

impl LongTermConfig {
    pub const SHIPPED: &'static str = "shipped";
}

impl Default for LongTermConfig {
    fn default() -> Self {
        Self {
            kind: &registry::PRIMITIVES,
            library: Self::SHIPPED.into(),
            primitives: patient_primitives::planner::PlannerConfig::default(),
        }
    }
}

/// `[task]`: the task long-term recovery plans on.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TaskConfig {
    /// `[task.board]`: the pegboard in the task frame (`teleop_protocol::task::PegBoard`).
    pub board: teleop_protocol::task::PegBoard,
    /// `[task.tracker]`: grasps and releases read from the jaws (`patient_primitives::task_state`).
    pub tracker: patient_primitives::task_state::TrackerConfig,
    /// `[task.safe_state]`: the safe state's geometry (`patient_primitives::safe_state`).
    pub safe_state: patient_primitives::safe_state::SafeStateConfig,
}

impl Default for PatientConfig {
    fn default() -> Self {
        Self {
            control_period_us: 1000,
            feedback_rate_hz: 100.0,
            timer: TimerConfig::default(),
            predictor: PredictorConfig::default(),
            controller: ControllerConfig::default(),
            robot: RobotConfig::default(),
            task_frame: TaskFrameConfig::default(),
            task: TaskConfig::default(),
            long_term: LongTermConfig::default(),
            recognizer: RecognizerSettings::default(),
        }
    }
}

impl PatientConfig {
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| ConfigError::Read { path: path.display().to_string(), message: e.to_string() })?;
        Self::parse(&text).map_err(|e| match e {
            ConfigError::Parse { message, .. } => {
                ConfigError::Parse { where_: format!(" {}", path.display()), message }
            }
            ConfigError::Invalid { key, message, .. } => {
                ConfigError::Invalid { where_: format!(" {}", path.display()), key, message }
            }
            other => other,
        })
    }

    pub fn parse(text: &str) -> Result<Self, ConfigError> {
        let c: Self =
            toml::from_str(text).map_err(|e| ConfigError::Parse { where_: String::new(), message: e.to_string() })?;
        c.validate()?;
        Ok(c)
    }

    // Negated comparisons are deliberate: a NaN must fail validation.
    #[allow(clippy::neg_cmp_op_on_partial_ord)]
    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |key: &str, message: &str| {
            Err(ConfigError::Invalid { where_: String::new(), key: key.into(), message: message.into() })
        };
        let positive = |v: f64| v > 0.0 && v.is_finite();
        if self.control_period_us == 0 || self.control_period_us > 100_000 {
            return bad("control_period_us", "must be in 1..=100000 microseconds");
        }
        if !positive(self.feedback_rate_hz) || self.feedback_rate_hz > 1000.0 {
            return bad("feedback_rate_hz", "must be in (0, 1000] Hz");
        }
        if !(self.timer.min_margin_ms >= 0.0 && self.timer.min_margin_ms.is_finite()) {
            return bad("timer.min_margin_ms", "must be ≥ 0 milliseconds");
        }
        if !(self.timer.median_c_sigma.c >= 0.0 && self.timer.median_c_sigma.c.is_finite()) {
            return bad("timer.median_c_sigma.c", "must be ≥ 0 standard deviations");
        }
        if let Err((key, rule)) = self.timer.adaptive.validate() {
            return bad(key, rule);
        }
        if self.robot.pd_period_us == 0 || self.robot.pd_period_us > 10_000 {
            return bad("robot.pd_period_us", "must be in 1..=10000 microseconds");
        }
        let pd_rate_hz = 1e6 / self.robot.pd_period_us as f64;
        if !positive(self.robot.pd_bandwidth_hz) || self.robot.pd_bandwidth_hz > pd_rate_hz / PD_RATE_PER_BANDWIDTH {
            return bad(
                "robot.pd_bandwidth_hz",
                &format!(
                    "must be in (0, {:.0}] Hz: at most 1/{PD_RATE_PER_BANDWIDTH} of the PD loop's {pd_rate_hz:.0} Hz, \
                     or the discrete loop is not the critically damped one it claims to be",
                    pd_rate_hz / PD_RATE_PER_BANDWIDTH
                ),
            );
        }
        let home = &self.robot.home_joints;
        let l = &self.robot.limits;
        for i in 0..ARM_JOINTS {
            if !(home[i].is_finite() && l.position_min[i] <= home[i] && home[i] <= l.position_max[i]) {
                return bad(
                    &format!("robot.home_joints[{i}]"),
                    &format!(
                        "must be a number within robot.limits [{}, {}], got {}",
                        l.position_min[i], l.position_max[i], home[i]
                    ),
                );
            }
        }
        let c = &self.controller;
        if !positive(c.t_max_ms) {
            return bad("controller.t_max_ms", "must be > 0 milliseconds");
        }
        if !(c.handover_blend_ms >= 0.0 && c.handover_blend_ms.is_finite()) {
            return bad("controller.handover_blend_ms", "must be ≥ 0 milliseconds");
        }
        if !positive(c.velocity_time_constant_ms) {
            return bad("controller.velocity_time_constant_ms", "must be > 0 milliseconds");
        }
        if !positive(c.max_sequence_rate_hz) {
            return bad("controller.max_sequence_rate_hz", "must be a finite number > 0 Hz");
        }
        if c.monitor.window_packets < 2 {
            return bad("controller.monitor.window_packets", "must be at least 2");
        }
        if !positive(c.monitor.nominal_period_ms) {
            return bad("controller.monitor.nominal_period_ms", "must be > 0 milliseconds");
        }
        if let Some((key, message)) = c.monitor.invalid_key() {
            return bad(&format!("controller.monitor.{key}"), &message);
        }
        for (key, v) in [
            ("controller.limits.max_delta_position_m", c.limits.max_delta_position_m),
            ("controller.limits.max_delta_rotation_rad", c.limits.max_delta_rotation_rad),
            ("controller.limits.max_delta_gripper_rad", c.limits.max_delta_gripper_rad),
        ] {
            if !positive(v) {
                return bad(key, &format!("must be a finite number > 0, got {v}"));
            }
        }
        let k = &self.predictor.kalman;
        if !(k.process_noise >= 0.0
            && k.process_noise.is_finite()
            && k.measurement_noise > 0.0
            && k.measurement_noise.is_finite())
        {
            return bad("predictor.kalman", "process_noise must be ≥ 0 and measurement_noise > 0");
        }
        if !(0.0..=1.0).contains(&k.open_loop_acceleration_decay) {
            return bad("predictor.kalman.open_loop_acceleration_decay", "must be in [0, 1]");
        }
        if !(self.predictor.long_term_stop_ms >= 0.0 && self.predictor.long_term_stop_ms.is_finite()) {
            return bad("predictor.long_term_stop_ms", "must be ≥ 0 milliseconds");
        }
        for (key, r) in [("task_frame.psm1", &self.task_frame.psm1), ("task_frame.psm2", &self.task_frame.psm2)] {
            if !r.is_finite() {
                return bad(key, "every translation and angle must be a finite number");
            }
        }
        let h = &self.predictor.transformer;
        let limits = [h.max_age_ms, h.max_speed_m_s, h.max_excursion_m, h.rollout_after_ms];
        if !limits.into_iter().all(positive) {
            return bad(
                "predictor.transformer",
                "max_age_ms, max_speed_m_s, max_excursion_m and rollout_after_ms must be > 0",
            );
        }
        if !(h.handover_ms >= 0.0 && h.handover_ms.is_finite()) {
            return bad("predictor.transformer", "handover_ms must be ≥ 0 (0: no handover blend)");
        }
        if let Err(e) = self.task.board.validate() {
            return bad("task.board", &e);
        }
        if let Err(e) = self.task.tracker.validate() {
            return bad("task.tracker", &e);
        }
        if let Err(e) = self.task.safe_state.validate() {
            return bad("task.safe_state", &e);
        }
        if let Err(e) = self.long_term.primitives.validate() {
            return bad("long_term.primitives", &e);
        }
        if self.long_term.kind == &registry::PRIMITIVES {
            if let Err(e) = crate::long_term::library(&self.long_term.library) {
                return bad("long_term.library", &e.to_string());
            }
        }
        if self.predictor.horizon_model.trim().is_empty() {
            return bad("predictor.horizon_model", "must be \"shipped\" or a model path (without extension)");
        }
        if self.recognizer.model.trim().is_empty() {
            return bad("recognizer.model", "must be \"shipped\", \"off\" or a model path (without extension)");
        }
        let e = &self.robot.envelope;
        if !e.workspace_half_extent_m.iter().all(|v| positive(*v)) {
            return bad("robot.envelope.workspace_half_extent_m", "every extent must be > 0 metres");
        }
        if !(positive(e.max_speed_m_s) && positive(e.max_angular_speed_rad_s) && positive(e.max_gripper_speed_rad_s)) {
            return bad("robot.envelope", "speed limits must be > 0");
        }
        if !(e.gripper_min_rad < e.gripper_max_rad) {
            return bad("robot.envelope.gripper_min_rad", "must be below gripper_max_rad");
        }
        let l = &self.robot.limits;
        for i in 0..ARM_JOINTS {
            if !(l.position_min[i] <= l.position_max[i]) {
                return bad(&format!("robot.limits.position_min[{i}]"), "must not exceed position_max");
            }
            if !(positive(l.velocity_max[i]) && positive(l.effort_max[i])) {
                return bad(&format!("robot.limits[{i}]"), "velocity and effort limits must be > 0");
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_config_parses_and_equals_the_defaults() {
        let text = include_str!("../../../configs/patient.toml");
        let c = PatientConfig::parse(text).expect("configs/patient.toml must parse");
        assert_eq!(c, PatientConfig::default(), "configs/patient.toml documents the defaults");
    }

    #[test]
    fn errors_name_the_key() {
        let e = PatientConfig::parse("[controller]\nt_max_ms = -1\n").unwrap_err();
        assert!(e.to_string().contains("controller.t_max_ms"), "{e}");
        let e = PatientConfig::parse("[timer]\nkind = \"adaptiv\"\n").unwrap_err();
        assert!(e.to_string().contains("unknown switching timer `adaptiv`; known: mean, median"), "{e}");
        let e = PatientConfig::parse("[predictor]\nshort_term = \"kalmann\"\n").unwrap_err();
        assert!(e.to_string().contains("short_term"), "{e}");
        assert!(e.to_string().contains("known: hold, constant_velocity, kalman, ukf"), "{e}");
        let e = PatientConfig::parse("control_period_ms = 1\n").unwrap_err();
        assert!(e.to_string().contains("control_period_ms"), "{e}");
        let e = PatientConfig::parse("[robot.envelope]\ngripper_min_rad = 2.0\n").unwrap_err();
        assert!(e.to_string().contains("gripper_min_rad"), "{e}");
        let e = PatientConfig::parse("[timer.adaptive]\ngamma = 1.5\n").unwrap_err();
        assert!(e.to_string().contains("timer.adaptive.gamma"), "{e}");
        let e = PatientConfig::parse("[timer.adaptive]\naxis_maxima = [[1, 1, 1, 1, 1, 1], [1, 1, 1, 1, 1, 1, 1]]\n")
            .unwrap_err();
        assert!(e.to_string().contains("axis_maxima"), "{e}");
    }

    /// What a new user tried (issue 17): each is refused at start, naming the key.
    #[test]
    fn physically_impossible_settings_are_refused_with_the_key() {
        for (text, key) in [
            ("[robot]\nhome_joints = [0.0, 0.0, nan, 0.0, 0.0, 0.0, 0.4]\n", "robot.home_joints[2]"),
            ("[robot]\nhome_joints = [0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 0.4]\n", "robot.home_joints[2]"),
            ("[robot]\npd_bandwidth_hz = 5000.0\n", "robot.pd_bandwidth_hz"),
            ("[controller.limits]\nmax_delta_position_m = inf\n", "controller.limits.max_delta_position_m"),
            ("[controller]\nmax_sequence_rate_hz = 0.0\n", "controller.max_sequence_rate_hz"),
            (
                "[task_frame.psm2]\nbase_from_task_translation_m = [0.0, nan, 0.0]\nbase_from_task_rpy_rad = [0.0, 0.0, 0.0]\ntool_correction_rpy_rad = [0.0, 0.0, 0.0]\n",
                "task_frame.psm2",
            ),
            ("[task.board]
lift_m = nan
", "task.board"),
            ("[task.board]
target_poles_m = []
", "task.board"),
        ] {
            let e = PatientConfig::parse(text).unwrap_err().to_string();
            assert!(e.contains(key), "{text}: {e}");
        }
    }

    #[test]
    fn adaptive_timer_and_ukf_are_selectable() {
        let c = PatientConfig::parse(
            "[timer]\nkind = \"adaptive\"\n[timer.adaptive]\nc1 = 12.0\ngamma = 0.1\ndelta = 0.5\n\
             [predictor]\nshort_term = \"ukf\"\n",
        )
        .unwrap();
        assert_eq!(c.timer.kind, &registry::ADAPTIVE);
        assert_eq!(c.predictor.short_term, &registry::UKF);
        assert_eq!(c.timer.adaptive.c1, 12.0);
        let controller = crate::build_controller(&c, 1);
        assert_eq!(controller.timer_name(), "adaptive");
    }
}
