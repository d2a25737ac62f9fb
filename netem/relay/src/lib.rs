//! # netem-relay
//!
//! The node shell around the [`netem`] models: it subscribes to the console's commands over
//! Zenoh, runs each packet through a [`netem::Pipeline`], and republishes the delivered ones
//! on time.
//!
//! - [`relay`]: the relay shell shared by `netem-relay run` and `bench` (statistics, traces,
//!   recording, the counted drop causes);
//! - [`scheduler`]: the dedicated release thread that sends delayed packets on time.

pub mod relay;
pub mod scheduler;
