//! Delivery in slots, as Linux tc-netem's `slot` option: shared media (Wi-Fi, LTE/5G, DOCSIS)
//! gather packets up and deliver them nearly all at once, at intervals.
//!
//! `[slot]` in a profile; the stage runs after the delay (and reordering) stages, on the time
//! each packet is due. Its rules are the kernel's (`net/sched/sch_netem.c`, `netem_dequeue`
//! and `get_slot_next`):
//!
//! - a slot opens at `slot_next`; a packet due at or before it waits and leaves when it opens;
//! - a packet due *after* the current slot opened starts a new slot: `slot_next` becomes the
//!   time it is due plus a drawn slot delay (the kernel: `slot_next < time_to_send` →
//!   `get_slot_next(now)`). So a slot delivers what gathered before it opened;
//! - a slot carries at most `packets` packets and `bytes` bytes (unlimited when 0, the
//!   kernel's `INT_MAX`); the packet that spends the budget schedules the next slot a drawn
//!   delay after its own release, and what still waits leaves then;
//! - slot delays are drawn uniformly in `[min_ms, max_ms)` (`slot MIN [MAX]`; `max_ms`
//!   absent: `min_ms` exactly), or `delay_ms + jitter_ms · N(0, 1)`, clamped at 0
//!   (`slot distribution normal DELAY JITTER`; tc's `pareto` and `paretonormal` tables are
//!   not modelled).
//!
//! Exact for packets due in the order they arrive (no delay stage, a constant delay,
//! `in_order`): every slot profile in `configs/netem/`. Where a delay stage holds a packet,
//! the kernel re-draws the slot at every dequeue while that packet is not due yet; the stage
//! draws once, when it is due, which keeps the gaps of the drawn distribution.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// `[slot]` of a profile.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SlotConfig {
    /// `none` (no slots, the default), `uniform` or `normal`.
    #[serde(default)]
    pub model: SlotModel,
    /// `uniform`: the shortest slot delay, milliseconds (tc's `MIN_DELAY`).
    #[serde(default)]
    pub min_ms: f64,
    /// `uniform`: the longest (exclusive), milliseconds (tc's `MAX_DELAY`); absent: `min_ms`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_ms: Option<f64>,
    /// `normal`: the mean slot delay, milliseconds (tc's `DELAY`).
    #[serde(default)]
    pub delay_ms: f64,
    /// `normal`: its standard deviation, milliseconds (tc's `JITTER`).
    #[serde(default)]
    pub jitter_ms: f64,
    /// Most packets one slot delivers; 0: no limit.
    #[serde(default)]
    pub packets: u32,
    /// Most bytes one slot delivers; 0: no limit.
    #[serde(default)]
    pub bytes: u64,
}

/// How slot delays are drawn.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SlotModel {
    #[default]
    None,
    Uniform,
    Normal,
}

impl SlotConfig {
    /// Whether packets are delivered in slots at all.
    pub fn enabled(&self) -> bool {
        self.model != SlotModel::None
    }

    /// The first invalid key and why.
    pub fn invalid_key(&self) -> Option<(&'static str, String)> {
        let finite_non_negative = |v: f64| v >= 0.0 && v.is_finite();
        match self.model {
            SlotModel::None => None,
            SlotModel::Uniform if !finite_non_negative(self.min_ms) => {
                Some(("slot.min_ms", format!("must be a finite number ≥ 0, got {}", self.min_ms)))
            }
            SlotModel::Uniform => match self.max_ms {
                Some(max) if !(max.is_finite() && max >= self.min_ms) => {
                    Some(("slot.max_ms", format!("must be finite and ≥ min_ms ({}), got {max}", self.min_ms)))
                }
                _ => None,
            },
            SlotModel::Normal if !finite_non_negative(self.delay_ms) => {
                Some(("slot.delay_ms", format!("must be a finite number ≥ 0, got {}", self.delay_ms)))
            }
            SlotModel::Normal if !finite_non_negative(self.jitter_ms) => {
                Some(("slot.jitter_ms", format!("must be a finite number ≥ 0, got {}", self.jitter_ms)))
            }
            SlotModel::Normal => None,
        }
    }

    /// One slot delay, nanoseconds.
    fn draw_ns(&self, rng: &mut ChaCha8Rng) -> u64 {
        let ms = match self.model {
            SlotModel::None => 0.0,
            SlotModel::Uniform => {
                let max = self.max_ms.unwrap_or(self.min_ms);
                self.min_ms + (max - self.min_ms) * rng.random::<f64>()
            }
            SlotModel::Normal => {
                // Box–Muller.
                let u1: f64 = 1.0 - rng.random::<f64>();
                let u2: f64 = rng.random();
                self.delay_ms + self.jitter_ms * (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
            }
        };
        if ms.is_finite() && ms > 0.0 {
            (ms * 1e6) as u64
        } else {
            0
        }
    }
}

/// The slot stage's state (module docs).
#[derive(Clone, Debug)]
pub struct Slots {
    cfg: SlotConfig,
    /// When the current (or next) slot opens.
    next_ns: Option<u64>,
    packets_left: u64,
    bytes_left: u64,
}

impl Slots {
    pub fn new(cfg: &SlotConfig) -> Self {
        let mut s = Self { cfg: cfg.clone(), next_ns: None, packets_left: 0, bytes_left: 0 };
        s.refill();
        s
    }

    fn refill(&mut self) {
        let unlimited = |v: u64| if v == 0 { u64::MAX } else { v };
        self.packets_left = unlimited(u64::from(self.cfg.packets));
        self.bytes_left = unlimited(self.cfg.bytes);
    }

    /// When a packet of `len` bytes due at `due_ns` leaves (at or after `due_ns`).
    pub fn release_ns(&mut self, due_ns: u64, len: usize, rng: &mut ChaCha8Rng) -> u64 {
        if !self.cfg.enabled() {
            return due_ns;
        }
        let opening = match self.next_ns {
            Some(open) if open >= due_ns => open,
            _ => {
                self.refill();
                due_ns.saturating_add(self.cfg.draw_ns(rng))
            }
        };
        self.next_ns = Some(opening);
        self.packets_left = self.packets_left.saturating_sub(1);
        self.bytes_left = self.bytes_left.saturating_sub(len as u64);
        if self.packets_left == 0 || self.bytes_left == 0 {
            self.refill();
            self.next_ns = Some(opening.saturating_add(self.cfg.draw_ns(rng)));
        }
        opening
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    const MS: u64 = 1_000_000;

    fn fixed(ms: f64) -> SlotConfig {
        SlotConfig { model: SlotModel::Uniform, min_ms: ms, ..Default::default() }
    }

    fn releases(cfg: &SlotConfig, arrivals_ns: impl IntoIterator<Item = u64>, len: usize) -> Vec<u64> {
        let (mut slots, mut rng) = (Slots::new(cfg), ChaCha8Rng::seed_from_u64(1));
        arrivals_ns.into_iter().map(|t| slots.release_ns(t, len, &mut rng)).collect()
    }

    #[test]
    fn a_slot_delivers_what_gathered_before_it_opened() {
        // A 500 Hz stream through `slot 10ms`: the packet at 0 opens a slot at 10 ms; those
        // due by then leave with it; the one at 12 ms opens the next, at 22 ms.
        let got = releases(&fixed(10.0), (0..12).map(|k| k * 2 * MS), 104);
        let want = [10, 10, 10, 10, 10, 10, 22, 22, 22, 22, 22, 22].map(|ms| ms * MS);
        assert_eq!(got, want);
    }

    #[test]
    fn a_spent_packet_budget_schedules_the_next_slot_from_the_release() {
        // `slot 10ms packets 2`: two a slot; the rest wait for the next, 10 ms after.
        let cfg = SlotConfig { packets: 2, ..fixed(10.0) };
        let got = releases(&cfg, (0..6).map(|k| k * 2 * MS), 104);
        assert_eq!(got, [10, 10, 20, 20, 30, 30].map(|ms| ms * MS));
    }

    #[test]
    fn a_byte_budget_counts_bytes_and_a_packet_that_overspends_it_still_leaves() {
        // 250 bytes a slot, packets of 104: the third spends it (the kernel sends the packet
        // that takes bytes_left to ≤ 0 and then schedules the next slot).
        let cfg = SlotConfig { bytes: 250, ..fixed(10.0) };
        let got = releases(&cfg, (0..4).map(|k| k * MS), 104);
        assert_eq!(got, [10, 10, 10, 20].map(|ms| ms * MS));
    }

    #[test]
    fn a_packet_due_after_an_open_slot_starts_its_own() {
        // The slot at 10 ms has room, but a packet due at 15 ms comes after it opened.
        let got = releases(&fixed(10.0), [0, 15 * MS, 16 * MS, 30 * MS], 104);
        assert_eq!(got, [10, 25, 25, 40].map(|ms| ms * MS));
    }

    #[test]
    fn uniform_slot_delays_lie_in_min_max_and_normal_ones_have_their_mean() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let u = SlotConfig { max_ms: Some(20.0), ..fixed(5.0) };
        let draws: Vec<u64> = (0..10_000).map(|_| u.draw_ns(&mut rng)).collect();
        assert!(draws.iter().all(|d| (5 * MS..20 * MS).contains(d)));
        let mean = draws.iter().sum::<u64>() as f64 / draws.len() as f64 / 1e6;
        assert!((mean - 12.5).abs() < 0.2, "{mean}");
        let n = SlotConfig { model: SlotModel::Normal, delay_ms: 8.0, jitter_ms: 1.0, ..Default::default() };
        let mean = (0..10_000).map(|_| n.draw_ns(&mut rng)).sum::<u64>() as f64 / 10_000.0 / 1e6;
        assert!((mean - 8.0).abs() < 0.05, "{mean}");
    }

    #[test]
    fn no_slot_model_passes_packets_through_and_bad_keys_are_named() {
        assert_eq!(releases(&SlotConfig::default(), [0, 7, 9], 104), [0, 7, 9]);
        let bad = SlotConfig { max_ms: Some(1.0), ..fixed(5.0) };
        assert_eq!(bad.invalid_key().map(|k| k.0), Some("slot.max_ms"));
        let bad = SlotConfig { model: SlotModel::Normal, jitter_ms: f64::NAN, ..Default::default() };
        assert_eq!(bad.invalid_key().map(|k| k.0), Some("slot.jitter_ms"));
    }
}
