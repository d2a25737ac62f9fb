//! Release-timing check of the scheduler alone (no Zenoh): packets at `--rate` Hz, each
//! delayed `--delay-ms`, for `--seconds`; prints the release-error percentiles (µs) as JSON.
//!
//! `cargo run --release -p netem --example release_jitter -- --rate 1000 --delay-ms 1 --seconds 5`

use std::sync::{Arc, Mutex};

use netem_relay::scheduler::ReleaseScheduler;
use teleop_node::clock::{sleep_until, Clock, MonotonicClock};
use teleop_stats::histogram::LatencyHistogram;

fn arg(name: &str, default: f64) -> f64 {
    let a: Vec<String> = std::env::args().collect();
    a.iter().position(|x| x == name).and_then(|i| a.get(i + 1)).and_then(|v| v.parse().ok()).unwrap_or(default)
}

fn main() -> std::io::Result<()> {
    let rate = arg("--rate", 1000.0);
    let delay_ns = (arg("--delay-ms", 1.0) * 1e6) as u64;
    let seconds = arg("--seconds", 5.0);
    let clock = MonotonicClock::new();
    let hist = Arc::new(Mutex::new(LatencyHistogram::new()));
    let h = hist.clone();
    let mut s = ReleaseScheduler::spawn(clock, move |_: u64, intended, actual| {
        if let Ok(mut h) = h.lock() {
            h.record_ns(actual.saturating_sub(intended));
        }
    })?;
    let period_ns = (1e9 / rate) as u64;
    let n = (seconds * rate) as u64;
    let t0 = clock.now_ns();
    for i in 0..n {
        sleep_until(clock.instant_at(t0 + i * period_ns), 0);
        s.schedule(clock.now_ns() + delay_ns, i);
    }
    s.stop();
    let p = hist.lock().map(|h| h.percentiles_us()).unwrap_or_default();
    println!("{}", serde_json::json!({"rate_hz": rate, "delay_ms": delay_ns as f64 / 1e6, "release_error_us": p}));
    Ok(())
}
