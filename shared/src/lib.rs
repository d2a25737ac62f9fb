//! # teleop-shared
//!
//! The vocabulary every process of the stack speaks:
//!
//! - [`protocol`]: wire protocol v1 (surgeon commands, robot feedback, mode events, reset
//!   requests) and its length-checked, never-panicking binary codec;
//! - [`keys`]: the Zenoh key expressions of a session;
//! - [`pose`]: arm poses and incremental commands (nalgebra, SI units, `base_from_tool`);
//! - [`task`]: the peg-transfer task model (motion primitives);
//! - [`compass`]: the COMPASS/DESK kinematics loader;
//! - [`console_csv`]: recorded surgeon-console sessions (dVTrainer CSV);
//! - [`dataset`]: a data set of trials: LOSO folds, per-MP segments, slerp resampling, command maxima;
//! - [`labels`]: COMPASS motion-primitive label files, per-frame and per-arm labels;
//! - [`synthetic`]: the synthetic peg-transfer demonstration generator (the embedded default data set);
//! - [`recording`]: MCAP recording (Foxglove schemas) and reading;
//! - [`clock`]: monotonic and virtual clocks, precise sleeping;
//! - [`net`]: Zenoh session set-up (peer mode, multicast scouting off, explicit endpoints);
//! - `cli` (feature `cli`): the node binaries' shared Zenoh flags and logging set-up.

// Per-arm code indexes parallel `[_; ARM_COUNT]` arrays; index loops read clearer there.
#![allow(clippy::needless_range_loop)]

#[cfg(feature = "cli")]
pub mod cli;
pub mod clock;
pub mod compass;
pub mod console_csv;
pub mod dataset;
pub mod keys;
pub mod labels;
pub mod net;
pub mod pose;
pub mod protocol;
pub mod recording;
pub mod synthetic;
pub mod task;

/// Logs at most once per `period` per call site, counting what it suppressed. Node code uses it
/// for warnings that bad input could otherwise turn into a flood.
#[derive(Debug)]
pub struct RateLimiter {
    period_ns: u64,
    last_ns: Option<u64>,
    suppressed: u64,
}

impl RateLimiter {
    pub const fn new(period_ns: u64) -> Self {
        Self { period_ns, last_ns: None, suppressed: 0 }
    }

    /// Returns `Some(suppressed_since_last)` when a message may be logged now.
    pub fn allow(&mut self, now_ns: u64) -> Option<u64> {
        match self.last_ns {
            Some(last) if now_ns.saturating_sub(last) < self.period_ns => {
                self.suppressed += 1;
                None
            }
            _ => {
                self.last_ns = Some(now_ns);
                Some(std::mem::take(&mut self.suppressed))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::RateLimiter;

    #[test]
    fn rate_limiter_suppresses_and_counts() {
        let mut r = RateLimiter::new(1_000);
        assert_eq!(r.allow(0), Some(0));
        assert_eq!(r.allow(10), None);
        assert_eq!(r.allow(500), None);
        assert_eq!(r.allow(1_000), Some(2));
    }
}
