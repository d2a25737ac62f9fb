//! # patient-side
//!
//! The activity-aware recovery framework that runs next to the robot, as sans-IO parts the
//! live node (`patient-side run`) and the evaluation harness share:
//!
//! - [`monitor`]: the network monitor (inter-arrival median, mean, std; `s_last`, `t_last`);
//! - [`timer`]: switching timers (`T_switch`, `T_expected`);
//! - [`predictor`]: short-term predictor and long-term planner interfaces, with the
//!   walking skeleton's constant-velocity and decelerate-to-stop implementations;
//! - [`ukf`]: the paper's baseline predictor (Kalman position, quaternion-UKF orientation);
//! - [`controller`]: the four-mode recovery controller of the paper's Fig. 3;
//! - [`psm`]: dVRK PSM kinematics (modified DH, IK, joint limits);
//! - [`arm`]: the simulated arm (1 kHz joint PD) and the Cartesian safety envelope;
//! - [`frames`]: frames and record formats shared by the node's and the harness's recordings;
//! - [`metrics`]: executed path against the surgeon's intended path;
//! - [`config`]: the TOML configuration;
//! - [`eval`]: the evaluation harness (the paper's experiments in virtual time).
//!
//! Nothing here reads a clock or touches the network: every function takes `now`.

// Per-arm code indexes parallel `[_; ARM_COUNT]` arrays; index loops read clearer there.
#![allow(clippy::needless_range_loop)]

pub mod arm;
pub mod config;
pub mod controller;
pub mod eval;
pub mod frames;
pub mod metrics;
pub mod monitor;
pub mod predictor;
pub mod psm;
pub mod timer;
pub mod ukf;

use config::PatientConfig;
use controller::RecoveryController;
use predictor::{ConstantVelocity, DecelerateToStop, Hold, KalmanPredictor, ShortTermKind, ShortTermPredictor};

/// Builds the controller a configuration describes.
pub fn build_controller(cfg: &PatientConfig, session_id: u32) -> RecoveryController {
    let short: Box<dyn ShortTermPredictor> = match cfg.predictor.short_term {
        ShortTermKind::Hold => Box::new(Hold),
        ShortTermKind::ConstantVelocity => Box::new(ConstantVelocity::new(cfg.predictor.constant_velocity_history)),
        ShortTermKind::Kalman => Box::new(KalmanPredictor::new(cfg.predictor.kalman.clone())),
        ShortTermKind::Ukf => Box::new(ukf::UkfPredictor::new(cfg.predictor.ukf.clone(), cfg.predictor.kalman.clone())),
    };
    RecoveryController::new(
        cfg.controller.clone(),
        session_id,
        timer::make_timer(&cfg.timer),
        short,
        Box::new(DecelerateToStop::new(cfg.predictor.long_term_stop_ms)),
    )
}
