//! The patient-side configuration (`configs/patient.toml` documents every key and default).

use std::path::Path;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use patient_core::controller::ControllerConfig;
use patient_core::in_sequence::DEFAULT_LATE_WINDOW_PACKETS;
use patient_core::predictor::KalmanConfig;
use patient_core::timer::AdaptiveTimerConfig;
use patient_core::ukf::UkfConfig;

use crate::registry::{self, ShortTermKind, TimerKind};
use patient_robot::arm::RobotConfig;
use patient_robot::psm::ARM_JOINTS;

#[derive(Debug, Error)]
pub enum ConfigError {
    #[error("patient config {path}: {message}")]
    Read { path: String, message: String },
    #[error("patient config{where_}: {message}")]
    Parse { where_: String, message: String },
    #[error("patient config: `{key}` {message}")]
    Invalid { key: String, message: String },
}

/// `[timer]`
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TimerConfig {
    /// A name in [`registry::TIMER_KINDS`]: "mean" | "median" | "median_std" | "adaptive".
    pub kind: &'static TimerKind,
    /// Floor on the margin: `T_switch ≥ M̂ + min_margin_ms` (see `patient_core::timer`).
    pub min_margin_ms: f64,
    pub adaptive: AdaptiveTimerConfig,
}

impl Default for TimerConfig {
    fn default() -> Self {
        Self { kind: &registry::MEDIAN_STD, min_margin_ms: 1.0, adaptive: AdaptiveTimerConfig::default() }
    }
}

/// `[predictor]`
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PredictorConfig {
    /// A name in [`registry::SHORT_TERM_KINDS`]: "hold" (no recovery) | "constant_velocity" |
    /// "kalman" | "ukf".
    pub short_term: &'static ShortTermKind,
    /// Real commands averaged by the constant-velocity predictor.
    pub constant_velocity_history: usize,
    /// Time the long-term planner takes to bring the arm to rest, milliseconds.
    pub long_term_stop_ms: f64,
    /// How far back, in sequence numbers, a late real command still reaches the predictor's
    /// state (rewind and replay, `patient_core::in_sequence`); each replay costs at most this
    /// many filter steps; 0 feeds no late command back.
    pub late_window_packets: u64,
    pub kalman: KalmanConfig,
    pub ukf: UkfConfig,
}

impl Default for PredictorConfig {
    fn default() -> Self {
        Self {
            short_term: &registry::CONSTANT_VELOCITY,
            constant_velocity_history: 5,
            long_term_stop_ms: 300.0,
            late_window_packets: DEFAULT_LATE_WINDOW_PACKETS,
            kalman: KalmanConfig::default(),
            ukf: UkfConfig::default(),
        }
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
        let bad = |key: &str, message: &str| Err(ConfigError::Invalid { key: key.into(), message: message.into() });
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
        if let Err((key, rule)) = self.timer.adaptive.validate() {
            return bad(key, rule);
        }
        if self.robot.pd_period_us == 0 || self.robot.pd_period_us > 10_000 {
            return bad("robot.pd_period_us", "must be in 1..=10000 microseconds");
        }
        if !positive(self.robot.pd_bandwidth_hz) {
            return bad("robot.pd_bandwidth_hz", "must be > 0 Hz");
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
        if c.monitor.window_packets < 2 {
            return bad("controller.monitor.window_packets", "must be at least 2");
        }
        if !positive(c.monitor.nominal_period_ms) {
            return bad("controller.monitor.nominal_period_ms", "must be > 0 milliseconds");
        }
        if !(positive(c.limits.max_delta_position_m)
            && positive(c.limits.max_delta_rotation_rad)
            && positive(c.limits.max_delta_gripper_rad))
        {
            return bad("controller.limits", "every limit must be > 0");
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
