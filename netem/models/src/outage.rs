//! Total link outages in time (not packets), measured from the first packet: scheduled
//! windows, and random outages (exponential intervals, uniform durations, a cooldown).
//! Random outages are generated lazily from their own seeded stream, so the schedule does not
//! depend on the traffic.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::profile::{OutageConfig, RandomOutageConfig};

pub struct OutageSchedule {
    /// `[start, end)` windows in ns since the first packet, sorted; random ones are appended
    /// as time advances.
    windows: Vec<(u64, u64)>,
    random: Option<(RandomOutageConfig, ChaCha8Rng, u64)>,
}

impl OutageSchedule {
    pub fn new(scheduled: &[OutageConfig], random: Option<&RandomOutageConfig>, seed: u64) -> Self {
        let mut windows: Vec<(u64, u64)> =
            scheduled.iter().map(|o| ((o.start_s * 1e9) as u64, ((o.start_s + o.duration_s) * 1e9) as u64)).collect();
        windows.sort();
        Self {
            windows,
            random: random.map(|r| (r.clone(), ChaCha8Rng::seed_from_u64(seed ^ 0x5BD1_E995_0000_0001), 0)),
        }
    }

    /// Generates random outages until the schedule covers `t_ns`.
    fn extend_to(&mut self, t_ns: u64) {
        let Some((cfg, rng, horizon)) = self.random.as_mut() else { return };
        while *horizon <= t_ns {
            let gap_s = -cfg.mean_interval_s * (1.0 - rng.random::<f64>()).ln();
            let dur_s = cfg.min_duration_s + (cfg.max_duration_s - cfg.min_duration_s) * rng.random::<f64>();
            let start = *horizon + (gap_s * 1e9) as u64;
            let end = start + (dur_s * 1e9) as u64;
            self.windows.push((start, end));
            *horizon = end + (cfg.cooldown_s * 1e9) as u64;
        }
    }

    /// True when `since_first_ns` falls in an outage.
    pub fn in_outage(&mut self, since_first_ns: u64) -> bool {
        self.extend_to(since_first_ns);
        self.windows.iter().any(|&(a, b)| since_first_ns >= a && since_first_ns < b)
    }

    /// The windows generated so far (ns since the first packet).
    pub fn windows(&self) -> &[(u64, u64)] {
        &self.windows
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn random_outages_respect_durations_and_cooldown() {
        let cfg =
            RandomOutageConfig { mean_interval_s: 20.0, min_duration_s: 2.0, max_duration_s: 5.0, cooldown_s: 10.0 };
        let mut s = OutageSchedule::new(&[], Some(&cfg), 3);
        let hour = 3_600_000_000_000u64;
        let mut down = 0u64;
        for ms in 0..3_600_000u64 {
            if s.in_outage(ms * 1_000_000) {
                down += 1;
            }
        }
        let w: Vec<(u64, u64)> = s.windows().iter().copied().filter(|w| w.0 < hour).collect();
        assert!(w.len() > 50, "{}", w.len()); // ≈ 3600 / (20 + 3.5 + 10) ≈ 107
        for pair in w.windows(2) {
            assert!(pair[1].0 >= pair[0].1 + 10_000_000_000, "cooldown violated");
        }
        for (a, b) in &w {
            let d = (b - a) as f64 / 1e9;
            assert!((2.0..=5.0).contains(&d), "{d}");
        }
        assert!(down > 0);
    }
}
