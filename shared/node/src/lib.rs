//! # teleop-node
//!
//! What the three node shells share and the pure crates must not depend on:
//!
//! - [`net`]: Zenoh session set-up (peer mode, multicast scouting off, explicit endpoints);
//! - [`clock`]: the monotonic wall clock and precise sleeping of the live loops;
//! - [`cli`]: the binaries' shared Zenoh flags and logging set-up.

pub mod cli;
pub mod clock;
pub mod net;
pub mod progress;
