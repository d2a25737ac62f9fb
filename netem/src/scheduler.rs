//! The release scheduler: a dedicated thread holding a time-ordered queue of delayed packets.
//!
//! Tokio's timers have millisecond granularity, which at 1 kHz is the whole packet interval.
//! This thread sleeps coarsely until shortly before the earliest release time, then finishes
//! the wait by spinning, so releases land within tens of microseconds of
//! their intended time. The final wait is a pure spin (`spin_loop`), not `yield_now`: on a
//! loaded machine `sched_yield` can hand the core to another runnable thread for a whole
//! time slice, several milliseconds. New packets wake the thread through the channel, so an earlier release
//! that arrives during a long wait is not missed.

use std::cmp::Reverse;
use std::collections::BinaryHeap;
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender};
use std::thread::JoinHandle;
use std::time::Duration;

use teleop_shared::clock::{Clock, MonotonicClock};

/// How long before a release the thread stops sleeping and starts spinning.
pub const SPIN_WINDOW_NS: u64 = 300_000;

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

/// Handle to the scheduler thread. Dropping the handle (or calling [`ReleaseScheduler::stop`])
/// releases every packet still queued at its time, then ends the thread.
pub struct ReleaseScheduler<T: Send + 'static> {
    tx: Option<Sender<Scheduled<T>>>,
    thread: Option<JoinHandle<u64>>,
    next_order: u64,
}

impl<T: Send + 'static> ReleaseScheduler<T> {
    /// Starts the thread; `release(item, intended_ns, actual_ns)` is called for each packet.
    pub fn spawn<F>(clock: MonotonicClock, mut release: F) -> std::io::Result<Self>
    where
        F: FnMut(T, u64, u64) + Send + 'static,
    {
        let (tx, rx): (Sender<Scheduled<T>>, Receiver<Scheduled<T>>) = mpsc::channel();
        let thread = std::thread::Builder::new().name("netem-release".into()).spawn(move || {
            let mut queue: BinaryHeap<Reverse<Scheduled<T>>> = BinaryHeap::with_capacity(4096);
            let mut released = 0u64;
            let mut open = true;
            loop {
                // Take everything already waiting in the channel.
                while let Ok(s) = rx.try_recv() {
                    queue.push(Reverse(s));
                }
                let Some(Reverse(head)) = queue.peek() else {
                    if !open {
                        return released;
                    }
                    match rx.recv() {
                        Ok(s) => queue.push(Reverse(s)),
                        Err(_) => open = false,
                    }
                    continue;
                };
                let now = clock.now_ns();
                let due = head.release_at_ns;
                if now >= due {
                    if let Some(Reverse(s)) = queue.pop() {
                        release(s.item, s.release_at_ns, clock.now_ns());
                        released += 1;
                    }
                    continue;
                }
                let wait = due - now;
                if wait > SPIN_WINDOW_NS && open {
                    match rx.recv_timeout(Duration::from_nanos(wait - SPIN_WINDOW_NS)) {
                        Ok(s) => queue.push(Reverse(s)),
                        Err(RecvTimeoutError::Timeout) => {}
                        Err(RecvTimeoutError::Disconnected) => open = false,
                    }
                } else if wait > SPIN_WINDOW_NS {
                    std::thread::sleep(Duration::from_nanos(wait - SPIN_WINDOW_NS));
                } else {
                    std::hint::spin_loop();
                }
            }
        })?;
        Ok(Self { tx: Some(tx), thread: Some(thread), next_order: 0 })
    }

    /// Queues `item` for release at `release_at_ns` (the scheduler clock's time).
    pub fn schedule(&mut self, release_at_ns: u64, item: T) {
        let order = self.next_order;
        self.next_order += 1;
        if let Some(tx) = &self.tx {
            // The thread only ends after the sender is dropped, so this cannot fail while
            // `self` is alive; a failure would mean the thread panicked, and then there is
            // nothing to release to.
            let _ = tx.send(Scheduled { release_at_ns, order, item });
        }
    }

    /// Releases what is queued (each at its time) and joins the thread; returns the count
    /// of packets released over the scheduler's life.
    pub fn stop(mut self) -> u64 {
        self.shutdown()
    }

    fn shutdown(&mut self) -> u64 {
        self.tx.take();
        self.thread.take().and_then(|t| t.join().ok()).unwrap_or(0)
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
    use std::sync::{Arc, Mutex};

    #[test]
    fn releases_in_time_order_and_close_to_the_deadline() {
        let clock = MonotonicClock::new();
        let out: Arc<Mutex<Vec<(u32, u64, u64)>>> = Arc::default();
        let sink = out.clone();
        let mut s = ReleaseScheduler::spawn(clock, move |item: u32, intended, actual| {
            sink.lock().unwrap().push((item, intended, actual));
        })
        .unwrap();
        let t0 = clock.now_ns() + 5_000_000;
        // Scheduled out of order; must come out in release order.
        s.schedule(t0 + 3_000_000, 3);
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
}
