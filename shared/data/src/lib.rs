//! # teleop-data
//!
//! Data sets of surgical demonstrations, real and synthetic, in one layout (COMPASS):
//!
//! - [`compass`]: the COMPASS/DESK kinematics loader;
//! - [`labels`]: COMPASS motion-primitive label files, per-frame and per-arm labels;
//! - [`console_csv`]: recorded surgeon-console sessions (dVTrainer CSV);
//! - [`jigsaws`]: JIGSAWS da Vinci kinematics of real surgeons with COMPASS MP labels and
//!   JIGSAWS gestures, in the data set's own MP vocabulary;
//! - [`netfi_log`]: the same sessions as the study's network emulator logged them (LZ4
//!   packet log with receive times);
//! - [`dataset`]: a data set of trials: LOSO folds, per-MP segments, slerp resampling, K11
//!   features, command maxima;
//! - [`durations`]: MP durations of a data set beside the paper's Table I and the four real
//!   DESK label files;
//! - [`interpolation`]: the one interpolation between frames (linear or cubic) of the
//!   console and the harness;
//! - [`sampler`]: the one command sampler (numbering, timing, deltas) of the console and
//!   the harness;
//! - [`synthetic`]: the synthetic peg-transfer demonstration generator (the embedded default
//!   data set), written in the COMPASS layout.
//!
//! It reads and writes files, but depends on no network, recording or CLI crate.

// Per-arm code indexes parallel `[_; ARM_COUNT]` arrays; index loops read clearer there.
#![allow(clippy::needless_range_loop)]

pub mod compass;
pub mod console_csv;
pub mod dataset;
pub mod durations;
pub mod interpolation;
pub mod jigsaws;
pub mod labels;
pub mod netfi_log;
pub mod sampler;
pub mod synthetic;
