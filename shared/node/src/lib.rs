//! # teleop-node
//!
//! What the three node shells share and the pure crates must not depend on:
//!
//! - [`net`]: Zenoh session set-up (peer mode, multicast scouting off, explicit endpoints);
//! - [`clock`]: the monotonic wall clock and precise sleeping of the live loops;
//! - [`cli`]: the binaries' shared Zenoh flags and logging set-up;
//! - [`acl`]: the routers' access-control list, made from the keys module;
//! - [`ingress`]: the one guard every received payload passes (size, decode, the key's
//!   kinds, counted and rate-limited warnings).

pub mod acl;
pub mod cli;
pub mod clock;
pub mod ingress;
pub mod net;
pub mod progress;
