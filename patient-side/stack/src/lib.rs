//! # patient-stack
//!
//! The patient stack as a configuration assembles it, one layer above the pure core and the
//! robot:
//!
//! - [`config`]: the TOML configuration (`configs/patient.toml` documents every key);
//! - [`build_controller`]: the controller a configuration describes;
//! - [`frames`]: frames and record formats shared by the node's and the harness's recordings.

// Per-arm code indexes parallel `[_; ARM_COUNT]` arrays; index loops read clearer there.
#![allow(clippy::needless_range_loop)]

pub mod config;
pub mod frames;

use config::PatientConfig;
use patient_core::controller::RecoveryController;
use patient_core::predictor::{
    ConstantVelocity, DecelerateToStop, Hold, KalmanPredictor, ShortTermKind, ShortTermPredictor,
};

/// Builds the controller a configuration describes.
pub fn build_controller(cfg: &PatientConfig, session_id: u32) -> RecoveryController {
    let short: Box<dyn ShortTermPredictor> = match cfg.predictor.short_term {
        ShortTermKind::Hold => Box::new(Hold),
        ShortTermKind::ConstantVelocity => Box::new(ConstantVelocity::new(cfg.predictor.constant_velocity_history)),
        ShortTermKind::Kalman => Box::new(KalmanPredictor::new(cfg.predictor.kalman.clone())),
        ShortTermKind::Ukf => {
            Box::new(patient_core::ukf::UkfPredictor::new(cfg.predictor.ukf.clone(), cfg.predictor.kalman.clone()))
        }
    };
    RecoveryController::new(
        cfg.controller.clone(),
        session_id,
        patient_core::timer::make_timer(&cfg.timer),
        short,
        Box::new(DecelerateToStop::new(cfg.predictor.long_term_stop_ms)),
    )
}
