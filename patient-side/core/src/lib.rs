//! # patient-core
//!
//! The sans-IO recovery core of the activity-aware framework. Nothing here reads a clock,
//! touches the network or a file: every function takes `now`, so the live node and the
//! virtual-time harness run exactly this code.
//!
//! - [`monitor`]: the network monitor (inter-arrival median, mean, std; `s_last`, `t_last`);
//! - [`timer`]: switching timers (`T_switch`, `T_expected`);
//! - [`predictor`]: short-term predictor and long-term planner interfaces, with the
//!   constant-velocity, hold, Kalman and decelerate-to-stop implementations;
//! - [`horizon`]: short-term recovery from a learned model's predicted horizon, with the
//!   Kalman filter behind it;
//! - [`in_sequence`]: feeds a recursive predictor every real command in sequence order, late
//!   ones by rewind and replay;
//! - [`ukf`]: the paper's baseline predictor (Kalman position, quaternion-UKF orientation);
//! - [`context`]: the controller's `MotionContext` slot (the recognized MP per arm);
//! - [`controller`]: the four-mode recovery controller of the paper's Fig. 3;
//! - [`tick_inputs`]: everything one control iteration takes in, which is also its record.
//!
//! Which predictor or timer a configuration names is decided one layer up, in
//! `patient-stack`'s registry, so that learned predictors can register beside these.

// Per-arm code indexes parallel `[_; ARM_COUNT]` arrays; index loops read clearer there.
#![allow(clippy::needless_range_loop)]

pub mod context;
pub mod controller;
pub mod horizon;
pub mod in_sequence;
pub mod monitor;
pub mod predictor;
pub mod tick_inputs;
pub mod timer;
pub mod ukf;
