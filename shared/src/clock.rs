//! Clocks. Sans-IO cores never read a clock: they take `now_ns` as an argument. Node shells
//! read a [`MonotonicClock`]; the evaluation harness advances a [`VirtualClock`].

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

/// A source of "now" in nanoseconds since an epoch of the clock's choosing.
pub trait Clock: Send + Sync {
    fn now_ns(&self) -> u64;
}

/// Monotonic wall time since the clock was created.
#[derive(Clone, Copy, Debug)]
pub struct MonotonicClock {
    epoch: Instant,
}

impl MonotonicClock {
    pub fn new() -> Self {
        Self { epoch: Instant::now() }
    }

    /// The instant at which `now_ns` will return `t_ns`.
    pub fn instant_at(&self, t_ns: u64) -> Instant {
        self.epoch + std::time::Duration::from_nanos(t_ns)
    }
}

impl Default for MonotonicClock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock for MonotonicClock {
    fn now_ns(&self) -> u64 {
        self.epoch.elapsed().as_nanos() as u64
    }
}

/// A clock advanced by hand (virtual time, tests).
#[derive(Debug, Default)]
pub struct VirtualClock {
    now_ns: AtomicU64,
}

impl VirtualClock {
    pub fn new(start_ns: u64) -> Self {
        Self { now_ns: AtomicU64::new(start_ns) }
    }
    pub fn advance_ns(&self, dt_ns: u64) {
        self.now_ns.fetch_add(dt_ns, Ordering::SeqCst);
    }
    pub fn set_ns(&self, t_ns: u64) {
        self.now_ns.store(t_ns, Ordering::SeqCst);
    }
}

impl Clock for VirtualClock {
    fn now_ns(&self) -> u64 {
        self.now_ns.load(Ordering::SeqCst)
    }
}

/// Unix time in nanoseconds (for sender timestamps; never used for control decisions).
pub fn unix_time_ns() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0)
}

/// Sleeps until `deadline`, sleeping coarsely and then spinning for the last `spin_ns`, so a
/// loop's wake-up error stays in the tens of microseconds without burning a core.
pub fn sleep_until(deadline: Instant, spin_ns: u64) {
    let spin = std::time::Duration::from_nanos(spin_ns);
    loop {
        let now = Instant::now();
        if now >= deadline {
            return;
        }
        let left = deadline - now;
        if left > spin {
            std::thread::sleep(left - spin);
        } else {
            std::hint::spin_loop();
            std::thread::yield_now();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn virtual_clock_advances_only_by_hand() {
        let c = VirtualClock::new(10);
        assert_eq!(c.now_ns(), 10);
        c.advance_ns(5);
        assert_eq!(c.now_ns(), 15);
        c.set_ns(100);
        assert_eq!(c.now_ns(), 100);
    }

    #[test]
    fn monotonic_clock_does_not_go_back() {
        let c = MonotonicClock::new();
        let a = c.now_ns();
        let b = c.now_ns();
        assert!(b >= a);
        let deadline = c.instant_at(a + 2_000_000);
        sleep_until(deadline, 200_000);
        assert!(c.now_ns() >= a + 2_000_000);
    }
}
