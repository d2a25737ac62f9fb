//! # patient-stack
//!
//! The patient stack as a configuration assembles it, one layer above the pure core and the
//! robot:
//!
//! - [`config`]: the TOML configuration (`configs/patient.toml` documents every key);
//! - [`registry`]: the one list of short-term predictor and switching-timer kinds;
//! - [`build_controller`]: the controller a configuration describes;
//! - [`tick`]: one control iteration (controller, re-anchoring, Cartesian reference,
//!   setpoint), the same for the live node and the harness;
//! - [`frames`]: frames and record formats shared by the node's and the harness's recordings.

// Per-arm code indexes parallel `[_; ARM_COUNT]` arrays; index loops read clearer there.
#![allow(clippy::needless_range_loop)]

pub mod config;
pub mod frames;
pub mod registry;
pub mod tick;

use config::PatientConfig;
use patient_core::controller::RecoveryController;
use patient_core::predictor::DecelerateToStop;

/// Builds the controller a configuration describes, with the kinds it names from the
/// [`registry`].
pub fn build_controller(cfg: &PatientConfig, session_id: u32) -> RecoveryController {
    RecoveryController::new(
        cfg.controller.clone(),
        session_id,
        registry::build_timer(&cfg.timer),
        (cfg.predictor.short_term.build)(&cfg.predictor),
        Box::new(DecelerateToStop::new(cfg.predictor.long_term_stop_ms)),
    )
}
