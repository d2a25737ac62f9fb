//! # teleop-stats
//!
//! The statistics every layer reports, defined once (pure, no I/O crate; `.ci/check-layers`):
//!
//! - [`histogram`]: the fixed-memory log-linear [`LatencyHistogram`](histogram::LatencyHistogram)
//!   for streams of durations that must not grow with the session (the relay's release error,
//!   the console's round trips, the patient loop's wake-up latency); its quantiles are by rank
//!   (`⌈q·n⌉`-th smallest) at the bucket's resolution;
//! - [`quantile`]: quantiles of a finite sample held in memory (benchmarks, inference times,
//!   the evaluation's tables): the value at index `round((n − 1)·q)` of the sorted sample, and
//!   the [`Summary`](quantile::Summary) (p50, p90, p99, max, n) that the benchmarks print.

pub mod histogram;
pub mod quantile;
