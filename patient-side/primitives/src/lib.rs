//! The movement-primitive library of long-term recovery (paper III-D): models that generate a
//! whole MP's trajectory from a start pose to a goal pose, learned from demonstrations.
//!
//! - [`dmp`]: Cartesian DMPs after Ude et al. (2014), as the paper uses them: position and
//!   gripper as a linear DMP, orientation on the unit quaternions through the log and exp
//!   maps, in movement frames, with a repulsion term for obstacles;
//! - [`shape`]: what the other path models share: demonstrations as channels in the DMP's
//!   movement frame, and [`shape::PathModel`], a start and a goal to a whole path;
//! - [`promp`]: probabilistic movement primitives conditioned on the start and the goal;
//! - [`tlfsd`]: learning from successful and failed demonstrations (mixture tubes and an
//!   optimised reproduction); the CNMP is in `patient-learned` (candle);
//! - [`library`]: every model per MP learned from labelled segments, the model chosen for
//!   each, and the file format;
//! - [`task_state`]: which peg is where and who holds it, from the executed poses and jaws;
//! - [`safe_state`]: the geometric safe state, checked from the executed poses;
//! - [`planner`]: long-term recovery that completes the transfer under way with the library
//!   (a `patient_core::predictor::LongTermPlanner`), falling back to a stop when no plan can
//!   be made.
//!
//! Sans-IO: everything steps with the caller's `now` or `dt`, so the same code serves the
//! 1 kHz loop and virtual time. The crate is pure (no I/O crate; `.ci/check-layers`).

// Per-axis code indexes parallel arrays; index loops read clearer there.
#![allow(clippy::needless_range_loop)]

pub mod dmp;

/// What can go wrong learning or running a primitive.
#[derive(Debug, thiserror::Error)]
pub enum PrimitiveError {
    #[error("no demonstrations to learn from")]
    NoDemonstrations,
    #[error("demonstration {index}: {reason}")]
    BadDemonstration { index: usize, reason: String },
    #[error("configuration: {0}")]
    Config(String),
    #[error("the regression for the forcing term has no solution (degenerate demonstrations)")]
    Singular,
}

pub type Result<T> = std::result::Result<T, PrimitiveError>;
pub mod library;
pub mod planner;
pub mod promp;
pub mod safe_state;
pub mod shape;
pub mod task_state;
pub mod tlfsd;
