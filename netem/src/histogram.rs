//! A fixed-memory latency histogram: 1 µs buckets up to 100 ms, plus the exact maximum.
//! Recording is a bounds check and an increment (no allocation on the packet path).

use serde::Serialize;

const BUCKETS: usize = 100_000;

/// Microsecond-resolution histogram of non-negative durations.
#[derive(Clone)]
pub struct LatencyHistogram {
    counts: Vec<u32>,
    overflow: u64,
    total: u64,
    max_ns: u64,
}

/// Percentiles in microseconds.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Percentiles {
    pub p50: f64,
    pub p90: f64,
    pub p99: f64,
    pub max: f64,
    pub count: u64,
}

impl Default for LatencyHistogram {
    fn default() -> Self {
        Self::new()
    }
}

impl LatencyHistogram {
    pub fn new() -> Self {
        Self { counts: vec![0; BUCKETS], overflow: 0, total: 0, max_ns: 0 }
    }

    pub fn record_ns(&mut self, ns: u64) {
        let us = (ns / 1000) as usize;
        match self.counts.get_mut(us) {
            Some(c) => *c = c.saturating_add(1),
            None => self.overflow += 1,
        }
        self.total += 1;
        self.max_ns = self.max_ns.max(ns);
    }

    fn quantile_us(&self, q: f64) -> f64 {
        if self.total == 0 {
            return 0.0;
        }
        let rank = ((self.total as f64 * q).ceil() as u64).max(1);
        let mut seen = 0u64;
        for (us, c) in self.counts.iter().enumerate() {
            seen += *c as u64;
            if seen >= rank {
                // Upper edge of the bucket, capped by the true maximum.
                return ((us + 1) as f64).min(self.max_ns as f64 / 1e3);
            }
        }
        self.max_ns as f64 / 1e3
    }

    pub fn percentiles(&self) -> Percentiles {
        Percentiles {
            p50: self.quantile_us(0.5),
            p90: self.quantile_us(0.9),
            p99: self.quantile_us(0.99),
            max: self.max_ns as f64 / 1e3,
            count: self.total,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_of_a_known_distribution() {
        let mut h = LatencyHistogram::new();
        for i in 0..1000u64 {
            h.record_ns(i * 1000 + 500); // 0.5 µs .. 999.5 µs
        }
        h.record_ns(200_000_000); // 200 ms: overflow, counted in max
        let p = h.percentiles();
        assert_eq!(p.count, 1001);
        assert!((p.p50 - 501.0).abs() <= 1.0, "{p:?}");
        assert!((p.p99 - 991.0).abs() <= 1.0, "{p:?}");
        assert_eq!(p.max, 200_000.0);
        assert_eq!(LatencyHistogram::new().percentiles(), Percentiles::default());
    }
}
