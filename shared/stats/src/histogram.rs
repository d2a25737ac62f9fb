//! A fixed-memory log-linear latency histogram (HDR-style): exact to 1 µs below 1.024 ms,
//! then 512 sub-buckets per power of two (relative error ≤ 0.2 %), up to ~1 hour; plus the
//! exact maximum. Recording is a few integer operations and an increment: no allocation.

use serde::Serialize;

const LINEAR: u64 = 1024;
const SUB: u64 = 512;
const OCTAVES: u64 = 32;
const BUCKETS: usize = (LINEAR + OCTAVES * SUB) as usize;

/// Microsecond-resolution histogram of non-negative durations.
#[derive(Clone)]
pub struct LatencyHistogram {
    counts: Vec<u64>,
    total: u64,
    sum_ns: f64,
    max_ns: u64,
}

/// Percentiles in the unit the caller asked for.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Percentiles {
    pub p50: f64,
    pub p90: f64,
    pub p99: f64,
    pub max: f64,
    pub mean: f64,
    pub count: u64,
}

impl Default for LatencyHistogram {
    fn default() -> Self {
        Self::new()
    }
}

fn bucket_of(us: u64) -> usize {
    if us < LINEAR {
        return us as usize;
    }
    // us ≥ 1024: octave e ≥ 1 where us ∈ [512·2^e, 512·2^(e+1)).
    let e = (63 - us.leading_zeros() as u64) - 9;
    let mantissa = us >> e; // in [512, 1024)
    let idx = LINEAR + (e - 1) * SUB + (mantissa - SUB);
    (idx as usize).min(BUCKETS - 1)
}

/// Upper edge (µs) of a bucket.
fn bucket_upper_us(idx: usize) -> f64 {
    let idx = idx as u64;
    if idx < LINEAR {
        return (idx + 1) as f64;
    }
    let e = (idx - LINEAR) / SUB + 1;
    let mantissa = (idx - LINEAR) % SUB + SUB;
    ((mantissa + 1) << e) as f64
}

impl LatencyHistogram {
    pub fn new() -> Self {
        Self { counts: vec![0; BUCKETS], total: 0, sum_ns: 0.0, max_ns: 0 }
    }

    pub fn record_ns(&mut self, ns: u64) {
        self.counts[bucket_of(ns / 1000)] += 1;
        self.total += 1;
        self.sum_ns += ns as f64;
        self.max_ns = self.max_ns.max(ns);
    }

    pub fn count(&self) -> u64 {
        self.total
    }

    /// How many recorded durations were at least `us` microseconds (exact for `us` ≤ 1024,
    /// to the bucket's resolution above).
    pub fn count_at_least_us(&self, us: u64) -> u64 {
        self.counts[bucket_of(us)..].iter().sum()
    }

    fn quantile_us(&self, q: f64) -> f64 {
        if self.total == 0 {
            return 0.0;
        }
        let rank = ((self.total as f64 * q).ceil() as u64).max(1);
        let mut seen = 0u64;
        for (i, c) in self.counts.iter().enumerate() {
            seen += *c;
            if seen >= rank {
                return bucket_upper_us(i).min(self.max_ns as f64 / 1e3);
            }
        }
        self.max_ns as f64 / 1e3
    }

    /// Percentiles in microseconds.
    pub fn percentiles_us(&self) -> Percentiles {
        Percentiles {
            p50: self.quantile_us(0.5),
            p90: self.quantile_us(0.9),
            p99: self.quantile_us(0.99),
            max: self.max_ns as f64 / 1e3,
            mean: if self.total > 0 { self.sum_ns / self.total as f64 / 1e3 } else { 0.0 },
            count: self.total,
        }
    }

    /// Percentiles in milliseconds.
    pub fn percentiles_ms(&self) -> Percentiles {
        let p = self.percentiles_us();
        Percentiles {
            p50: p.p50 / 1e3,
            p90: p.p90 / 1e3,
            p99: p.p99 / 1e3,
            max: p.max / 1e3,
            mean: p.mean / 1e3,
            count: p.count,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_at_least_a_threshold() {
        let mut h = LatencyHistogram::new();
        for us in [0u64, 999, 1000, 1001, 5000] {
            h.record_ns(us * 1000 + 500);
        }
        assert_eq!(h.count_at_least_us(1000), 3);
        assert_eq!(h.count_at_least_us(0), 5);
        assert_eq!(h.count_at_least_us(6000), 0);
    }

    #[test]
    fn buckets_are_monotone_and_tight() {
        let mut last = 0;
        for us in [0u64, 1, 1023, 1024, 1025, 2047, 2048, 10_000, 1_000_000, 3_600_000_000] {
            let b = bucket_of(us);
            assert!(b >= last, "{us}");
            last = b;
            let upper = bucket_upper_us(b);
            assert!(upper > us as f64, "{us} → bucket {b} upper {upper}");
            assert!(upper <= (us as f64 + 1.0) * 1.003, "{us} → upper {upper}: too coarse");
        }
    }

    #[test]
    fn percentiles_of_a_known_distribution() {
        let mut h = LatencyHistogram::new();
        for i in 0..1000u64 {
            h.record_ns(i * 1000 + 500); // 0.5 µs .. 999.5 µs
        }
        h.record_ns(200_000_000); // 200 ms
        let p = h.percentiles_us();
        assert_eq!(p.count, 1001);
        assert!((p.p50 - 501.0).abs() <= 1.0, "{p:?}");
        assert!((p.p99 - 991.0).abs() <= 1.0, "{p:?}");
        assert_eq!(p.max, 200_000.0);
        assert_eq!(LatencyHistogram::new().percentiles_us(), Percentiles::default());
        let mut h = LatencyHistogram::new();
        for _ in 0..100 {
            h.record_ns(150_000_000);
        }
        let p = h.percentiles_ms();
        assert!((p.p50 - 150.0).abs() / 150.0 < 0.003, "{p:?}");
    }
}
