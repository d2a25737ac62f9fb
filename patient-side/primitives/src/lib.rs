//! The movement-primitive library of long-term recovery (paper III-D): models that generate a
//! whole MP's trajectory from a start pose to a goal pose, learned from demonstrations.
//!
//! So far: Cartesian DMPs ([`dmp`]), after Ude et al. (2014) as the paper uses them, with
//! position and gripper as a linear DMP and orientation on the unit quaternions through the
//! log and exp maps. Sans-IO: a [`dmp::DmpRollout`] steps with the caller's `dt`, so the same
//! code serves the 1 kHz loop and virtual time. The crate is pure (no I/O crate;
//! `.ci/check-layers`).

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
pub mod safe_state;
pub mod task_state;
