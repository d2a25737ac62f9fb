//! The impairment pipeline: outage → loss → delay → reordering / duplication → slots, per
//! packet.
//!
//! Sans-IO: [`Pipeline::process`] takes the packet's arrival time and returns a [`Verdict`];
//! the same code runs in the live relay and in offline simulation. Deterministic by seed:
//! loss, delay, outages, the reorder/duplicate draws and the slots use separate ChaCha8 streams, so
//! changing one model does not change the others' draws. A pipeline built from a trace
//! ([`Pipeline::replay`]) returns the recorded verdicts instead.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::delay::DelaySampler;
use crate::loss::LossProcess;
use crate::outage::OutageSchedule;
use crate::profile::Profile;
use crate::slot::Slots;
use crate::stats::{DropCause, StatsAccumulator, StatsReport};
use crate::trace::{Outcome, TraceRecord};

/// The length a packet is taken to have where the caller gives none: a surgeon command at
/// wire v2 (8 bytes of header, 96 of payload).
pub const NOMINAL_PACKET_BYTES: usize = 104;

/// What happens to one packet.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Verdict {
    Drop(DropCause),
    /// Release `copies` copies at this time (same clock as the arrival time).
    Deliver {
        release_at_ns: u64,
        copies: u8,
    },
}

#[allow(clippy::large_enum_variant)] // one per pipeline
enum Source {
    Models {
        loss: LossProcess,
        delay: DelaySampler,
        outages: OutageSchedule,
        in_order: bool,
        duplicate_p: f64,
        reorder_p: f64,
        reorder_extra_ns: u64,
        slots: Slots,
        loss_rng: ChaCha8Rng,
        delay_rng: ChaCha8Rng,
        misc_rng: ChaCha8Rng,
        slot_rng: ChaCha8Rng,
    },
    Replay {
        records: Vec<TraceRecord>,
    },
}

/// The per-packet impairment pipeline.
pub struct Pipeline {
    source: Source,
    first_arrival_ns: Option<u64>,
    /// Latest release time of packets not held back by `[reorder]` (for `in_order`).
    in_order_release_ns: u64,
    index: u64,
    stats: StatsAccumulator,
}

impl Pipeline {
    /// Builds the pipeline of a validated profile.
    pub fn new(profile: &Profile) -> Self {
        let s = profile.seed;
        let source = Source::Models {
            loss: LossProcess::new(&profile.loss),
            delay: DelaySampler::new(&profile.delay),
            outages: OutageSchedule::new(&profile.outage, profile.random_outage.as_ref(), s),
            in_order: profile.delay.in_order,
            duplicate_p: profile.duplicate.probability,
            reorder_p: profile.reorder.probability,
            reorder_extra_ns: (profile.reorder.extra_delay_ms * 1e6) as u64,
            slots: Slots::new(&profile.slot),
            loss_rng: ChaCha8Rng::seed_from_u64(s),
            delay_rng: ChaCha8Rng::seed_from_u64(s ^ 0x9E37_79B9_7F4A_7C15),
            misc_rng: ChaCha8Rng::seed_from_u64(s ^ 0xC2B2_AE3D_27D4_EB4F),
            slot_rng: ChaCha8Rng::seed_from_u64(s ^ 0x1656_67B1_9E37_79F9),
        };
        Self { source, first_arrival_ns: None, in_order_release_ns: 0, index: 0, stats: StatsAccumulator::default() }
    }

    /// A pipeline that replays a recorded trace (matched by packet index).
    pub fn replay(records: Vec<TraceRecord>) -> Self {
        Self {
            source: Source::Replay { records },
            first_arrival_ns: None,
            in_order_release_ns: 0,
            index: 0,
            stats: StatsAccumulator::default(),
        }
    }

    pub fn report(&self) -> StatsReport {
        self.stats.report()
    }

    /// The statistics accumulator, for drops the shell decides (queue full, malformed).
    pub fn stats_mut(&mut self) -> &mut StatsAccumulator {
        &mut self.stats
    }

    /// Decides the fate of a packet arriving at `arrival_ns`; also returns its trace record.
    /// The packet is taken to be a surgeon command ([`NOMINAL_PACKET_BYTES`]) for a slot's
    /// byte budget.
    pub fn process_traced(&mut self, arrival_ns: u64) -> (Verdict, TraceRecord) {
        self.process_traced_len(arrival_ns, NOMINAL_PACKET_BYTES)
    }

    /// [`Pipeline::process_traced`] for a packet of `len_bytes`.
    pub fn process_traced_len(&mut self, arrival_ns: u64, len_bytes: usize) -> (Verdict, TraceRecord) {
        let origin = *self.first_arrival_ns.get_or_insert(arrival_ns);
        let since = arrival_ns.saturating_sub(origin);
        let index = self.index;
        self.index += 1;
        let verdict = match &mut self.source {
            Source::Replay { records } => match records.get(index as usize) {
                Some(r) => match r.outcome {
                    Outcome::Loss => Verdict::Drop(DropCause::Loss),
                    Outcome::Outage => Verdict::Drop(DropCause::Outage),
                    Outcome::Deliver { delay_ns, copies } => {
                        Verdict::Deliver { release_at_ns: arrival_ns.saturating_add(delay_ns), copies }
                    }
                },
                None => {
                    self.stats.record_trace_exhausted();
                    Verdict::Deliver { release_at_ns: arrival_ns, copies: 1 }
                }
            },
            Source::Models {
                loss,
                delay,
                outages,
                in_order,
                duplicate_p,
                reorder_p,
                reorder_extra_ns,
                slots,
                loss_rng,
                delay_rng,
                misc_rng,
                slot_rng,
            } => {
                if outages.in_outage(since) {
                    Verdict::Drop(DropCause::Outage)
                } else if loss.lose(loss_rng) {
                    Verdict::Drop(DropCause::Loss)
                } else {
                    let mut release = arrival_ns.saturating_add(delay.sample_ns(delay_rng));
                    // One draw each for reordering and duplication, whatever the settings,
                    // so enabling one does not shift the other's stream.
                    let reorder = misc_rng.random::<f64>() < *reorder_p;
                    let duplicate = misc_rng.random::<f64>() < *duplicate_p;
                    if reorder {
                        // Held back outside the in-order chain: later packets overtake it.
                        release = release.saturating_add(*reorder_extra_ns);
                    } else {
                        if *in_order {
                            release = release.max(self.in_order_release_ns);
                        }
                        self.in_order_release_ns = self.in_order_release_ns.max(release);
                    }
                    let release = slots.release_ns(release, len_bytes, slot_rng);
                    Verdict::Deliver { release_at_ns: release, copies: if duplicate { 2 } else { 1 } }
                }
            }
        };
        let outcome = match verdict {
            Verdict::Drop(DropCause::Outage) => {
                self.stats.record_drop(DropCause::Outage);
                Outcome::Outage
            }
            Verdict::Drop(cause) => {
                self.stats.record_drop(cause);
                Outcome::Loss
            }
            Verdict::Deliver { release_at_ns, copies } => {
                let delay_ns = release_at_ns - arrival_ns;
                self.stats.record_delivery(delay_ns, copies, release_at_ns);
                Outcome::Deliver { delay_ns, copies }
            }
        };
        (verdict, TraceRecord { index, arrival_ns, outcome })
    }

    /// Decides the fate of a packet arriving at `arrival_ns`.
    pub fn process(&mut self, arrival_ns: u64) -> Verdict {
        self.process_traced(arrival_ns).0
    }
}

/// Runs `packets` packets sent every `period_ns` through the pipeline in virtual time.
pub fn simulate(profile: &Profile, packets: u64, period_ns: u64) -> StatsReport {
    let mut p = Pipeline::new(profile);
    for i in 0..packets {
        p.process(i * period_ns);
    }
    p.report()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::profile::{DelayConfig, DelayModelKind, LossConfig, OutageConfig, ReorderConfig};

    pub(crate) fn markov_profile(seed: u64) -> Profile {
        Profile {
            seed,
            loss: LossConfig::MarkovLomax {
                transition: [
                    [0.97, 0.01, 0.01, 0.01],
                    [0.10, 0.80, 0.05, 0.05],
                    [0.10, 0.05, 0.80, 0.05],
                    [0.10, 0.05, 0.05, 0.80],
                ],
                lomax_shape: [3.0, 1.5, 2.0, 2.0],
                lomax_scale: [0.05, 4.0, 0.5, 1.0],
                max_burst_packets: 100_000,
                semantics: Default::default(),
                burst_start_probability: None,
            },
            ..Default::default()
        }
    }

    #[test]
    fn bernoulli_loss_rate_matches_p() {
        let prof = Profile { seed: 1, loss: LossConfig::Bernoulli { p: 0.25 }, ..Default::default() };
        let s = simulate(&prof, 200_000, 2_000_000);
        assert!((s.loss_rate - 0.25).abs() < 0.005, "{}", s.loss_rate);
        assert!((s.mean_burst_length - 1.0 / 0.75).abs() < 0.05, "{}", s.mean_burst_length);
        assert!((s.mean_gap_length - 1.0 / 0.25).abs() < 0.1, "{}", s.mean_gap_length);
    }

    #[test]
    fn markov_lomax_is_bursty_and_deterministic() {
        let a = simulate(&markov_profile(5), 200_000, 2_000_000);
        let b = simulate(&markov_profile(5), 200_000, 2_000_000);
        let c = simulate(&markov_profile(6), 200_000, 2_000_000);
        assert_eq!(a, b, "same seed, same run");
        assert_ne!(a.dropped, c.dropped, "another seed, another run");
        assert!(a.loss_rate > 0.01 && a.loss_rate < 0.9, "{}", a.loss_rate);
        let bernoulli_burst = 1.0 / (1.0 - a.loss_rate);
        assert!(a.mean_burst_length > 2.0 * bernoulli_burst, "{} vs {}", a.mean_burst_length, bernoulli_burst);
    }

    #[test]
    fn outage_drops_everything_in_its_window_only() {
        let prof = Profile { outage: vec![OutageConfig { start_s: 1.0, duration_s: 3.0 }], ..Default::default() };
        let mut p = Pipeline::new(&prof);
        let ms = 1_000_000u64;
        let t0 = 5_000 * ms;
        assert!(matches!(p.process(t0), Verdict::Deliver { .. }));
        assert!(matches!(p.process(t0 + 999 * ms), Verdict::Deliver { .. }));
        assert_eq!(p.process(t0 + 1_000 * ms), Verdict::Drop(DropCause::Outage));
        assert_eq!(p.process(t0 + 3_999 * ms), Verdict::Drop(DropCause::Outage));
        assert!(matches!(p.process(t0 + 4_000 * ms), Verdict::Deliver { .. }));
        assert_eq!(p.report().drops_by_cause.outage, 2);
    }

    #[test]
    fn in_order_never_reorders_and_jitter_otherwise_does() {
        for model in [DelayModelKind::Exponential, DelayModelKind::Normal, DelayModelKind::Uniform] {
            let mut prof = Profile {
                seed: 9,
                delay: DelayConfig {
                    model,
                    base_ms: 1.0,
                    mean_ms: 5.0,
                    jitter_ms: 3.0,
                    in_order: true,
                    ..Default::default()
                },
                ..Default::default()
            };
            let mut p = Pipeline::new(&prof);
            let mut last = 0;
            for i in 0..100_000u64 {
                if let Verdict::Deliver { release_at_ns, .. } = p.process(i * 1_000_000) {
                    assert!(release_at_ns >= last, "{model:?}: in_order released out of order");
                    last = release_at_ns;
                }
            }
            assert_eq!(p.report().reordered, 0);
            prof.delay.in_order = false;
            assert!(simulate(&prof, 100_000, 1_000_000).reordered > 0, "{model:?}");
        }
    }

    #[test]
    fn reordering_and_duplication_options() {
        let prof = Profile {
            seed: 4,
            reorder: ReorderConfig { probability: 0.05, extra_delay_ms: 10.0 },
            duplicate: crate::profile::DuplicateConfig { probability: 0.02 },
            ..Default::default()
        };
        let s = simulate(&prof, 100_000, 1_000_000);
        assert!((s.duplicated as f64 / 100_000.0 - 0.02).abs() < 0.003, "{}", s.duplicated);
        // Each held-back packet is overtaken by the next ~10 at 1 kHz; it is the late ones
        // that count as reordered (released before an earlier packet's release).
        assert!(s.reordered > 0);
        assert_eq!(s.dropped, 0);
        assert_eq!(simulate(&Profile::default(), 1000, 1_000_000).duplicated, 0, "off by default");
    }

    #[test]
    fn slots_bunch_a_lossless_stream_and_deliver_every_packet() {
        // tc's example of a shared medium: `slot 800us 10ms packets 42 bytes 64k`.
        let prof = Profile::parse(
            "seed = 3\n[slot]\nmodel = \"uniform\"\nmin_ms = 0.8\nmax_ms = 10\npackets = 42\nbytes = 65536\n",
        )
        .unwrap();
        let r = simulate(&prof, 50_000, 2_000_000);
        assert_eq!((r.delivered, r.dropped, r.reordered), (50_000, 0, 0));
        // A slot gathers the packets of its delay: gaps of 0 inside, the slot's outside.
        let bunched = r.released_bunched as f64 / r.release_gap_ms.count as f64;
        assert!(bunched > 0.3 && bunched < 0.9, "{bunched}");
        assert!(r.release_gap_ms.p99 > 6.0, "{:?}", r.release_gap_ms);
        assert!(r.delay_ms.max <= 10.0 + 1e-6, "{:?}", r.delay_ms);
        // The same profile without [slot] releases every packet at its arrival.
        let plain = simulate(&Profile { slot: Default::default(), ..prof.clone() }, 50_000, 2_000_000);
        assert_eq!((plain.released_bunched, plain.delay_ms.max), (0, 0.0));
        // Adding the slot stage changes no other draw: the loss stays the same packets.
        let lossy = |slot| Profile { slot, ..markov_profile(9) };
        let (a, b) = (
            simulate(&lossy(Default::default()), 20_000, 2_000_000),
            simulate(&lossy(prof.slot.clone()), 20_000, 2_000_000),
        );
        assert_eq!((a.dropped, a.burst_length_histogram), (b.dropped, b.burst_length_histogram));
    }

    #[test]
    fn trace_replay_reproduces_a_run_exactly() {
        let mut prof = markov_profile(21);
        prof.delay = DelayConfig {
            model: DelayModelKind::Exponential,
            base_ms: 1.0,
            mean_ms: 3.0,
            in_order: false,
            ..Default::default()
        };
        prof.outage = vec![OutageConfig { start_s: 10.0, duration_s: 2.5 }];
        let arrivals: Vec<u64> = (0..20_000u64).map(|i| i * 2_000_000 + (i * 7919 % 1000) * 100).collect();
        let mut original = Pipeline::new(&prof);
        let mut trace = Vec::new();
        let mut verdicts = Vec::new();
        for &t in &arrivals {
            let (v, r) = original.process_traced(t);
            verdicts.push(v);
            trace.push(r);
        }
        let mut replayed = Pipeline::replay(trace.clone());
        let again: Vec<Verdict> = arrivals.iter().map(|&t| replayed.process(t)).collect();
        assert_eq!(verdicts, again);
        assert_eq!(original.report(), replayed.report());
        // The same seed gives the same trace.
        let mut twin = Pipeline::new(&prof);
        let twin_trace: Vec<TraceRecord> = arrivals.iter().map(|&t| twin.process_traced(t).1).collect();
        assert_eq!(trace, twin_trace);
    }
}
