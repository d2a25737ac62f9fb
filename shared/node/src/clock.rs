//! Wall clocks of the node shells. Sans-IO cores never read a clock: they take `now_ns` as an
//! argument. Node shells read a [`MonotonicClock`]; the evaluation harness keeps virtual time
//! as a plain counter of control iterations and needs no clock object.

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

/// Makes the calling thread a background thread: on Linux `SCHED_IDLE`, which runs only when
/// no normal thread wants its core, so a waking control loop always preempts it at once. For
/// work beside the 1 kHz loop that must never delay it (the MP recognizer); elsewhere a no-op.
pub fn make_current_thread_background() -> std::io::Result<()> {
    #[cfg(target_os = "linux")]
    {
        let param = libc::sched_param { sched_priority: 0 };
        // SAFETY: pid 0 is the calling thread; `param` is a valid, initialised struct.
        if unsafe { libc::sched_setscheduler(0, libc::SCHED_IDLE, &param) } != 0 {
            return Err(std::io::Error::last_os_error());
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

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

    #[cfg(target_os = "linux")]
    #[test]
    fn a_background_thread_runs_under_sched_idle() {
        let policy = std::thread::spawn(|| {
            make_current_thread_background().expect("SCHED_IDLE needs no privilege");
            // SAFETY: querying the calling thread's policy.
            unsafe { libc::sched_getscheduler(0) }
        })
        .join()
        .expect("thread");
        assert_eq!(policy, libc::SCHED_IDLE);
        // SAFETY: as above; this thread is untouched.
        assert_ne!(unsafe { libc::sched_getscheduler(0) }, libc::SCHED_IDLE);
    }
}
