//! # patient-eval
//!
//! The evaluation harness (`patient-side eval …`): the paper's experiments in virtual time,
//! deterministic by seed.
//!
//! Data flow of one run, all sans-IO and in one thread:
//!
//! ```text
//! data-set trial ──stream──> packets at the console rate ──netem::Pipeline──> arrivals
//!     │                                                                          │
//!     │ intended path                               RecoveryController (1 kHz) <─┘
//!     v                                                     │ consolidated command
//! path metrics (DTW RMSE per MP) <── measured tool pose <── envelope ── simulated PSMs
//!                                     detection metrics <── timer triggers vs. lost packets
//! ```
//!
//! - [`protocol`]: the paper and live protocols (which stream the network impairs);
//! - [`stream`]: a trial as the console streams it, and the network's verdicts;
//! - [`session`]: one closed-loop run in virtual time;
//! - [`horizon_feed`]: the learned predictor in virtual time, with its latency modelled;
//! - [`detection`]: TP/FP/FN of the switching timer, per gap between arrivals;
//! - [`path`]: DTW-aligned position and orientation RMSE per motion primitive;
//! - [`tuning`]: the adaptive timer's constants tuned on training data;
//! - [`predictor_tuning`]: the short-term predictors' constants tuned on training data, by
//!   the widening grid search of [`grid`];
//! - [`experiments`]: Fig. 7, Table II and Fig. 8 over leave-one-super-trial-out folds;
//! - [`primitives`]: the DMP library's whole-MP trajectories against the test segments;
//! - [`library_fit`]: every model of the primitive library per fold, and the choice per MP
//!   on validation trials inside the fold;
//! - [`table3`]: Table III, every library model per MP beside Kalman and the Transformer;
//! - [`table4`]: Table IV, end-to-end recovery against Transformer-only and DMP-only;
//! - [`figures`]: Figs. 9 and 10 (tool paths axis by axis);
//! - [`report`]: Markdown, CSV, JSON and PNG output;
//! - [`record`]: a run as an MCAP file for Foxglove (`--record-trial`);
//! - [`metrics`]: a live session's executed path against the surgeon's intended path
//!   (`patient-side summarize`).

// Per-arm code indexes parallel `[_; ARM_COUNT]` arrays; index loops read clearer there.
#![allow(clippy::needless_range_loop)]

pub mod detection;
pub mod experiments;
pub mod figures;
pub mod grid;
pub mod horizon_feed;
pub mod interruptions;
pub mod library_fit;
pub mod metrics;
pub mod path;
pub mod predictor_tuning;
pub mod primitives;
pub mod protocol;
pub mod record;
pub mod report;
pub mod session;
pub mod session_report;
pub mod stream;
pub mod table3;
pub mod table4;
pub mod tuning;
