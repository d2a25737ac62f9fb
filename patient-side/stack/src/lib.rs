//! # patient-stack
//!
//! The patient stack as a configuration assembles it, one layer above the pure core and the
//! robot:
//!
//! - [`config`]: the TOML configuration (`configs/patient.toml` documents every key);
//! - [`registry`]: the one list of short-term predictor and switching-timer kinds;
//! - [`build_controller`]: the controller a configuration describes;
//! - [`long_term`]: the DMP library, the primitives planner and the safe-state judge;
//! - [`tick`]: one control iteration (the inputs applied in one order, controller,
//!   re-anchoring, Cartesian reference, setpoint), the same for the live node and the harness;
//! - [`runtime`]: the one loop that drives the tick from a clock, an input source and a
//!   robot, with the live node, resim and the harness as its adapters;
//! - [`frames`]: frames and record formats shared by the node's and the harness's recordings.

// Per-arm code indexes parallel `[_; ARM_COUNT]` arrays; index loops read clearer there.
#![allow(clippy::needless_range_loop)]

pub mod config;
pub mod frames;
pub mod long_term;
pub mod registry;
pub mod runtime;
pub mod tick;

use config::PatientConfig;
use patient_core::controller::RecoveryController;
use patient_core::predictor::LongTermPlanner;

/// Builds the controller a configuration describes, with the kinds it names from the
/// [`registry`], for arms at the configuration's home joints.
pub fn build_controller(cfg: &PatientConfig, session_id: u32) -> RecoveryController {
    build_controller_at(cfg, session_id, &long_term::Site::of_home_joints(cfg))
}

/// [`build_controller`] for arms whose envelopes are centred on `site`.
pub fn build_controller_at(cfg: &PatientConfig, session_id: u32, site: &long_term::Site) -> RecoveryController {
    build_controller_with(cfg, session_id, (cfg.long_term.kind.build)(cfg, site))
}

/// [`build_controller`] with a long-term planner of the caller's (the harness's per-fold
/// libraries).
pub fn build_controller_with(
    cfg: &PatientConfig,
    session_id: u32,
    long_term: Box<dyn LongTermPlanner>,
) -> RecoveryController {
    RecoveryController::new(
        cfg.controller.clone(),
        session_id,
        registry::build_timer(&cfg.timer),
        (cfg.predictor.short_term.build)(&cfg.predictor),
        long_term,
    )
}
