//! The release scheduler: a dedicated thread holding a time-ordered queue of delayed packets.
//!
//! Tokio's timers have millisecond granularity, which at 1 kHz is the whole packet interval.
//! This thread parks until shortly before the earliest release time ([`SPIN_WINDOW_NS`]),
//! then finishes the wait by spinning, so releases land within tens of microseconds of their
//! intended time. The final wait is a pure spin (`spin_loop`), not `yield_now`: on a loaded
//! machine `sched_yield` can hand the core to another runnable thread for a whole time slice.
//!
//! The queue is a preallocated binary heap behind a mutex. [`ReleaseScheduler::schedule`]
//! pushes and wakes the thread only when the new packet must leave before the one the thread
//! is waiting for; with a constant or in-order delay that never happens, so the packet path
//! costs a lock, a push and no wake-up, and nothing is allocated per packet.

use std::cmp::Reverse;
use std::collections::BinaryHeap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use teleop_node::clock::{Clock, MonotonicClock};

/// How long before a release the thread stops sleeping and starts spinning. This VM's p99
/// wake-up overshoot is about 240 µs (BENCHMARKS.md).
pub const SPIN_WINDOW_NS: u64 = 300_000;

/// Initial queue capacity (it grows only if more packets wait at once).
const INITIAL_CAPACITY: usize = 8192;

/// A packet waiting for its release time.
pub struct Scheduled<T> {
    pub release_at_ns: u64,
    /// Tie-breaker: equal release times leave in arrival order.
    pub order: u64,
    pub item: T,
}

impl<T> PartialEq for Scheduled<T> {
    fn eq(&self, other: &Self) -> bool {
        (self.release_at_ns, self.order) == (other.release_at_ns, other.order)
    }
}
impl<T> Eq for Scheduled<T> {}
impl<T> PartialOrd for Scheduled<T> {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}
impl<T> Ord for Scheduled<T> {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        (self.release_at_ns, self.order).cmp(&(other.release_at_ns, other.order))
    }
}

struct Shared<T> {
    queue: Mutex<(BinaryHeap<Reverse<Scheduled<T>>>, u64)>,
    /// The release time the thread is waiting for (`u64::MAX` when idle).
    waiting_for_ns: AtomicU64,
    /// Set when a packet due before `waiting_for_ns` was pushed.
    preempted: AtomicBool,
    open: AtomicBool,
}

/// Handle to the scheduler thread. Dropping the handle (or calling [`ReleaseScheduler::stop`])
/// releases every packet still queued at its time, then ends the thread.
pub struct ReleaseScheduler<T: Send + 'static> {
    shared: Arc<Shared<T>>,
    thread: Option<JoinHandle<u64>>,
    realtime: Result<(), String>,
    pinned: Result<(), String>,
}

/// Puts the calling thread under `SCHED_FIFO` at `priority`. The kernel's RT throttling
/// (`sched_rt_runtime_us`, 95 % by default) still leaves time to other threads.
fn set_realtime(priority: i32) -> Result<(), String> {
    let param = libc::sched_param { sched_priority: priority.clamp(1, 99) };
    // SAFETY: pthread_self() is the calling thread; param is a valid sched_param.
    let rc = unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) };
    if rc == 0 {
        Ok(())
    } else {
        Err(std::io::Error::from_raw_os_error(rc).to_string())
    }
}

/// Restricts the calling thread to `cpus` (Linux `sched_setaffinity`). Threads it spawns
/// afterwards inherit the mask.
pub fn pin_current_thread(cpus: &[usize]) -> Result<(), String> {
    // SAFETY: a zeroed cpu_set_t is the empty set; CPU_SET writes within it for
    // cpu < CPU_SETSIZE, which is checked.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        for &c in cpus {
            if c >= libc::CPU_SETSIZE as usize {
                return Err(format!("CPU {c} is beyond CPU_SETSIZE"));
            }
            libc::CPU_SET(c, &mut set);
        }
        if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) == 0 {
            Ok(())
        } else {
            Err(std::io::Error::last_os_error().to_string())
        }
    }
}

/// Gives `cpu` to the release thread alone: restricts the calling thread, and so every
/// thread it spawns later (Zenoh's runtime included), to the other online CPUs. Call it
/// before opening Zenoh sessions, then start the scheduler with `cpu` in its options.
pub fn reserve_cpu_for_release(cpu: usize) -> Result<(), String> {
    let online = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    if cpu >= online {
        return Err(format!("CPU {cpu} does not exist ({online} online)"));
    }
    let others: Vec<usize> = (0..online).filter(|&c| c != cpu).collect();
    if others.is_empty() {
        return Err("a single CPU cannot be reserved".into());
    }
    pin_current_thread(&others)
}

/// How the release thread runs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ReleaseThreadOptions {
    /// `SCHED_FIFO` at this priority (1–99).
    pub realtime_priority: Option<i32>,
    /// Pin the thread to this CPU (see [`reserve_cpu_for_release`]).
    pub cpu: Option<usize>,
}

impl<T: Send + 'static> ReleaseScheduler<T> {
    /// Starts the thread; `release(item, intended_ns, actual_ns)` is called for each packet.
    pub fn spawn<F>(clock: MonotonicClock, release: F) -> std::io::Result<Self>
    where
        F: FnMut(T, u64, u64) + Send + 'static,
    {
        Self::spawn_with(clock, ReleaseThreadOptions::default(), release)
    }

    /// Like [`ReleaseScheduler::spawn`]. With a real-time priority the thread asks for
    /// `SCHED_FIFO`; with a CPU it pins itself there. If the OS refuses either (no
    /// privilege, no such CPU), it runs without and [`ReleaseScheduler::realtime`] /
    /// [`ReleaseScheduler::pinned`] report why.
    pub fn spawn_with<F>(clock: MonotonicClock, opts: ReleaseThreadOptions, mut release: F) -> std::io::Result<Self>
    where
        F: FnMut(T, u64, u64) + Send + 'static,
    {
        let shared = Arc::new(Shared {
            queue: Mutex::new((BinaryHeap::with_capacity(INITIAL_CAPACITY), 0)),
            waiting_for_ns: AtomicU64::new(u64::MAX),
            preempted: AtomicBool::new(false),
            open: AtomicBool::new(true),
        });
        let s = shared.clone();
        let (rt_tx, rt_rx) = std::sync::mpsc::channel::<(Result<(), String>, Result<(), String>)>();
        let thread = std::thread::Builder::new().name("netem-release".into()).spawn(move || {
            let pinned = match opts.cpu {
                Some(c) => pin_current_thread(&[c]),
                None => Err("not requested".into()),
            };
            let realtime = match opts.realtime_priority {
                Some(p) => set_realtime(p),
                None => Err("not requested".into()),
            };
            // The spawner waits for this answer; if it has gone, there is no one to tell.
            if rt_tx.send((realtime, pinned)).is_err() {
                tracing::debug!("release thread start-up report not received");
            }
            let mut released = 0u64;
            loop {
                let next = {
                    let Ok(mut q) = s.queue.lock() else { return released };
                    let now = clock.now_ns();
                    match q.0.peek() {
                        Some(Reverse(head)) if head.release_at_ns <= now => q.0.pop().map(|Reverse(x)| Ok(x)),
                        Some(Reverse(head)) => {
                            s.waiting_for_ns.store(head.release_at_ns, Ordering::SeqCst);
                            Some(Err(head.release_at_ns))
                        }
                        None => {
                            s.waiting_for_ns.store(u64::MAX, Ordering::SeqCst);
                            None
                        }
                    }
                };
                match next {
                    Some(Ok(x)) => {
                        release(x.item, x.release_at_ns, clock.now_ns());
                        released += 1;
                    }
                    Some(Err(due_ns)) => {
                        s.preempted.store(false, Ordering::SeqCst);
                        let wait = due_ns.saturating_sub(clock.now_ns());
                        if wait > SPIN_WINDOW_NS {
                            std::thread::park_timeout(Duration::from_nanos(wait - SPIN_WINDOW_NS));
                        } else {
                            while clock.now_ns() < due_ns && !s.preempted.load(Ordering::Relaxed) {
                                std::hint::spin_loop();
                            }
                        }
                    }
                    None => {
                        if !s.open.load(Ordering::SeqCst) {
                            return released;
                        }
                        std::thread::park();
                    }
                }
            }
        })?;
        let (realtime, pinned) = rt_rx.recv().unwrap_or_else(|_| {
            let e = || Err("the release thread did not start".to_string());
            (e(), e())
        });
        Ok(Self { shared, thread: Some(thread), realtime, pinned })
    }

    /// Whether the release thread runs under `SCHED_FIFO`, or why not.
    pub fn realtime(&self) -> &Result<(), String> {
        &self.realtime
    }

    /// Whether the release thread is pinned to its CPU, or why not.
    pub fn pinned(&self) -> &Result<(), String> {
        &self.pinned
    }

    /// Queues `item` for release at `release_at_ns` (the scheduler clock's time).
    pub fn schedule(&mut self, release_at_ns: u64, item: T) {
        if let Ok(mut q) = self.shared.queue.lock() {
            let order = q.1;
            q.1 += 1;
            q.0.push(Reverse(Scheduled { release_at_ns, order, item }));
        }
        if release_at_ns < self.shared.waiting_for_ns.load(Ordering::SeqCst) {
            self.shared.preempted.store(true, Ordering::SeqCst);
            if let Some(t) = &self.thread {
                t.thread().unpark();
            }
        }
    }

    /// Packets waiting.
    pub fn len(&self) -> usize {
        self.shared.queue.lock().map(|q| q.0.len()).unwrap_or(0)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Releases what is queued (each at its time) and joins the thread; returns the count
    /// of packets released over the scheduler's life.
    pub fn stop(mut self) -> u64 {
        self.shutdown()
    }

    fn shutdown(&mut self) -> u64 {
        self.shared.open.store(false, Ordering::SeqCst);
        match self.thread.take() {
            Some(t) => {
                t.thread().unpark();
                t.join().unwrap_or(0)
            }
            None => 0,
        }
    }
}

impl<T: Send + 'static> Drop for ReleaseScheduler<T> {
    fn drop(&mut self) {
        self.shutdown();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    type Released = Arc<Mutex<Vec<(u32, u64, u64)>>>;

    /// A scheduler that records (item, intended, actual) of every release.
    fn recording_scheduler() -> (MonotonicClock, Released, ReleaseScheduler<u32>) {
        let clock = MonotonicClock::new();
        let out: Released = Arc::default();
        let sink = out.clone();
        let s = ReleaseScheduler::spawn(clock, move |item: u32, intended, actual| {
            sink.lock().unwrap().push((item, intended, actual));
        })
        .unwrap();
        (clock, out, s)
    }

    #[test]
    fn releases_in_time_order_and_not_early() {
        let (clock, out, mut s) = recording_scheduler();
        let t0 = clock.now_ns() + 5_000_000;
        // Scheduled out of order; must come out in release order, including one that
        // preempts the packet the thread is already waiting for.
        s.schedule(t0 + 3_000_000, 3);
        std::thread::sleep(Duration::from_millis(1));
        s.schedule(t0 + 1_000_000, 1);
        s.schedule(t0 + 2_000_000, 2);
        s.schedule(t0 + 2_000_000, 22);
        assert_eq!(s.stop(), 4);
        let got = out.lock().unwrap().clone();
        let items: Vec<u32> = got.iter().map(|g| g.0).collect();
        assert_eq!(items, vec![1, 2, 22, 3]);
        for (_, intended, actual) in got {
            assert!(actual >= intended, "released early");
        }
    }

    #[test]
    fn a_later_packet_does_not_delay_an_earlier_one() {
        let (clock, out, mut s) = recording_scheduler();
        let now = clock.now_ns();
        s.schedule(now + 50_000_000, 2); // 50 ms
        std::thread::sleep(Duration::from_millis(2));
        s.schedule(clock.now_ns() + 1_000_000, 1); // 1 ms, while the thread parks for 50 ms
        std::thread::sleep(Duration::from_millis(20));
        let first = out.lock().unwrap().first().copied();
        let (item, intended, actual) = first.expect("the 1 ms packet must be out by now");
        assert_eq!(item, 1);
        assert!(actual - intended < 10_000_000, "late by {} ns", actual - intended);
        s.stop();
    }

    #[test]
    fn pinning_reports_success_or_the_reason() {
        // The CPU this test runs on is certainly allowed.
        // SAFETY: sched_getcpu has no preconditions.
        let here = unsafe { libc::sched_getcpu() };
        assert!(here >= 0);
        let clock = MonotonicClock::new();
        let out: Released = Arc::default();
        let sink = out.clone();
        let opts = ReleaseThreadOptions { realtime_priority: None, cpu: Some(here as usize) };
        let mut s = ReleaseScheduler::spawn_with(clock, opts, move |item: u32, intended, actual| {
            sink.lock().unwrap().push((item, intended, actual));
        })
        .unwrap();
        assert_eq!(s.pinned(), &Ok(()));
        assert!(s.realtime().is_err(), "not requested");
        s.schedule(clock.now_ns() + 1_000_000, 7);
        assert_eq!(s.stop(), 1, "a pinned thread still releases");
        assert_eq!(out.lock().unwrap()[0].0, 7);
        // A CPU that cannot exist is refused with a reason, and the thread still runs.
        let bad = ReleaseThreadOptions { realtime_priority: None, cpu: Some(100_000) };
        let s = ReleaseScheduler::spawn_with(clock, bad, |_: u32, _, _| {}).unwrap();
        assert!(s.pinned().as_ref().unwrap_err().contains("CPU_SETSIZE"));
        s.stop();
        let online = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
        assert!(reserve_cpu_for_release(online).unwrap_err().contains("does not exist"));
    }
}
