//! # teleop-protocol
//!
//! The pure vocabulary every process of the stack speaks. No I/O: nothing here touches a
//! socket, a file or a clock, so the recovery core and the impairment models can depend on it.
//!
//! - [`wire`]: wire protocol v2 (surgeon commands, robot feedback, mode events, reset
//!   requests) and its length-checked, never-panicking binary codec;
//! - [`keys`]: the Zenoh key expressions of a session (strings only; no Zenoh dependency);
//! - [`pose`]: arm poses and incremental commands (nalgebra, SI units, `base_from_tool`);
//! - [`task`]: the peg-transfer task model (motion primitives);
//! - [`frame`]: the task (pegboard) frame and its registration to each PSM's base;
//! - [`RateLimiter`]: log throttling that takes `now`.

// Per-arm code indexes parallel `[_; ARM_COUNT]` arrays; index loops read clearer there.
#![allow(clippy::needless_range_loop)]

pub mod frame;
pub mod keys;
pub mod pose;
pub mod status;
pub mod task;
pub mod wire;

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
