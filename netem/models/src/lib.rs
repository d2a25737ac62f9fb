//! # netem
//!
//! Network impairment models for teleoperation research, sans-IO and seeded. The
//! `netem-relay` crate applies them between the surgeon console and the patient side; the
//! evaluation harness runs them in virtual time. No I/O crate: a CI step checks it.
//!
//! - [`profile`]: the TOML form of an impairment profile, validated with errors that name
//!   the key;
//! - [`pipeline`]: the sans-IO, seeded per-packet pipeline (scheduled outages → loss →
//!   delay → reordering → slots), with pass-through, Bernoulli, Gilbert–Elliott, tc-netem's
//!   4-state and the paper's 4-state Markov / Lomax loss, six delay models, and delivery in
//!   slots as tc-netem's `slot` ([`slot`]); [`pipeline::simulate`] runs it in virtual time;
//! - [`stats`]: the relay's statistics (loss, bursts, delay in a fixed-memory histogram of
//!   `teleop-stats`).
//!
//! The models never read a clock: they take each packet's arrival time, so the same code
//! serves the live relay and offline simulation.

// Per-arm code indexes parallel `[_; ARM_COUNT]` arrays; index loops read clearer there.
#![allow(clippy::needless_range_loop)]

pub mod delay;
pub mod fit;
pub mod loss;
pub mod outage;
pub mod pipeline;
pub mod profile;
pub mod slot;
pub mod stats;
pub mod trace;

pub use pipeline::{Pipeline, Verdict};
pub use profile::Profile;
pub use stats::{DropCause, StatsReport};
