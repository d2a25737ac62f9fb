//! What the console would send for one trial, and what the network does to it.
//!
//! Under the live protocol ([`crate::protocol`]) a trial's kinematics are streamed at the
//! console rate exactly as `master-console` does, by the same sampler and interpolation
//! (`teleop_data::sampler`, through [`command_stream`]): index 0 is the trial's first pose (no
//! packet carries it); packet `k ≥ 1`, sent at `k / rate`, carries the delta from pose `k − 1`
//! to pose `k`. Under the paper protocol packet `k` is frame `k`, sent at `k / frame rate`. The
//! intended path is the trial itself. A recorded console session (a trial with its own send
//! times) is streamed frame by frame under either: at those times, or evenly over their span
//! ([`ConsoleTiming`]).
//! The network is a [`netem::Pipeline`] run in virtual time on the packets' send times.

use netem::pipeline::{Pipeline, Verdict};
use netem::profile::Profile;
use teleop_data::dataset::{command_stream, Trial};
use teleop_protocol::pose::{ArmPose, BimanualDelta};
use teleop_protocol::task::MotionPrimitive;
use teleop_protocol::wire::ARM_COUNT;

use crate::protocol::{ConsoleTiming, Protocol, StreamSpec};

/// One trial as the console streams it.
#[derive(Clone, Debug)]
pub struct TrialStream {
    pub name: String,
    /// The nominal (mean) packet period.
    pub period_ns: u64,
    /// Send time of each sequence number (index 0, the start, at 0).
    pub send_times_ns: Vec<u64>,
    /// Intended (recorded) poses by sequence number, in the data set's frame; index 0 is
    /// the start.
    pub poses: Vec<[ArmPose; ARM_COUNT]>,
    /// Commands by sequence number: `poses[k − 1] → poses[k]`; index 0 (no packet) is zero.
    pub commands: Vec<BimanualDelta>,
    /// Motion primitive of each arm at each packet, where the trial is labelled.
    pub mp: Vec<[Option<MotionPrimitive>; ARM_COUNT]>,
}

/// As many times as `times_s`, evenly spaced from its first to its last.
fn evenly_over(times_s: &[f64]) -> Vec<f64> {
    let (first, last) = (times_s.first().copied().unwrap_or(0.0), times_s.last().copied().unwrap_or(0.0));
    let steps = times_s.len().saturating_sub(1).max(1) as f64;
    (0..times_s.len()).map(|k| first + (last - first) * k as f64 / steps).collect()
}

impl TrialStream {
    /// Streams `trial` as `spec` says; a console session (a trial with send times) at those
    /// times or evenly over their span, as `spec.console_timing` says.
    pub fn from_trial(trial: &Trial, spec: &StreamSpec) -> Self {
        if let Some(times) = &trial.send_times_s {
            return match spec.console_timing {
                ConsoleTiming::Recorded => Self::at_own_times(trial, times),
                ConsoleTiming::Even => Self::at_own_times(trial, &evenly_over(times)),
            };
        }
        let rate = trial.kinematics.rate_hz;
        if spec.protocol == Protocol::Paper && rate > 0.0 && rate.is_finite() {
            let frame_times: Vec<f64> = (0..trial.kinematics.frames.len()).map(|k| k as f64 / rate).collect();
            let mut s = Self::at_own_times(trial, &frame_times);
            s.period_ns = (1e9 / rate).round() as u64;
            s.mp = trial
                .labels
                .as_ref()
                .map(|l| (0..s.len()).map(|k| l.get(k).map_or([None; ARM_COUNT], |f| f.arm.map(Some))).collect())
                .unwrap_or(s.mp);
            return s;
        }
        let command_rate_hz = spec.command_rate_hz;
        let (poses, commands) = command_stream(&trial.kinematics, command_rate_hz, spec.interpolation);
        let period_ns = (1e9 / command_rate_hz).round() as u64;
        let frame_rate = trial.kinematics.rate_hz;
        let mp = (0..poses.len())
            .map(|k| {
                let frame = ((k as f64 / command_rate_hz) * frame_rate).floor() as usize;
                trial.labels.as_ref().and_then(|l| l.get(frame)).map_or([None; ARM_COUNT], |l| l.arm.map(Some))
            })
            .collect();
        Self {
            name: format!("{}_T{:02}", trial.subject, trial.trial),
            period_ns,
            send_times_ns: (0..poses.len() as u64).map(|k| k * period_ns).collect(),
            poses,
            commands,
            mp,
        }
    }

    /// A console session: frame `k ≥ 1` is packet `k`, sent at `times_s[k]`.
    fn at_own_times(trial: &Trial, times_s: &[f64]) -> Self {
        let poses = trial.kinematics.frames.clone();
        let commands = std::iter::once(BimanualDelta::zero())
            .chain(
                poses.windows(2).map(|w| BimanualDelta { arms: std::array::from_fn(|a| w[0][a].delta_to(&w[1][a])) }),
            )
            .collect();
        let send_times_ns: Vec<u64> = times_s.iter().map(|t| (t.max(0.0) * 1e9).round() as u64).collect();
        let span_ns = send_times_ns.last().copied().unwrap_or(0);
        let period_ns = span_ns / (send_times_ns.len().saturating_sub(1) as u64).max(1);
        Self {
            name: format!("{}_T{:02}", trial.subject, trial.trial),
            period_ns: period_ns.max(1),
            send_times_ns,
            mp: vec![[None; ARM_COUNT]; poses.len()],
            poses,
            commands,
        }
    }

    /// The sequence number whose pose is the latest one sent by `t_ns`.
    pub fn seq_sent_by(&self, t_ns: u64) -> usize {
        self.send_times_ns.partition_point(|&s| s <= t_ns).saturating_sub(1)
    }

    /// One past the last sequence number (the packets are `1..len()`).
    pub fn len(&self) -> usize {
        self.commands.len()
    }

    /// The sequence numbers of the packets.
    pub fn packets(&self) -> std::ops::Range<usize> {
        1..self.len().max(1)
    }

    /// How many packets the stream sends.
    pub fn packet_count(&self) -> usize {
        self.packets().len()
    }

    pub fn is_empty(&self) -> bool {
        self.commands.is_empty()
    }

    pub fn send_ns(&self, seq: usize) -> u64 {
        self.send_times_ns.get(seq).copied().unwrap_or_else(|| seq as u64 * self.period_ns)
    }

    pub fn duration_s(&self) -> f64 {
        self.send_times_ns.last().copied().unwrap_or(0) as f64 / 1e9
    }
}

/// What the network did to a stream.
#[derive(Clone, Debug)]
pub struct Delivery {
    /// `(reception time, sequence number)`, sorted by time (then sequence number).
    pub arrivals: Vec<(u64, u64)>,
    /// `dropped[seq]`: the network lost the packet (loss model or outage).
    pub dropped: Vec<bool>,
}

impl Delivery {
    /// Runs every packet of `stream` through a pipeline built from `profile`.
    pub fn through(stream: &TrialStream, profile: &Profile) -> Self {
        let mut pipeline = Pipeline::new(profile);
        let mut arrivals = Vec::with_capacity(stream.len());
        let mut dropped = vec![false; stream.len()];
        for seq in stream.packets() {
            match pipeline.process(stream.send_ns(seq)) {
                Verdict::Drop(_) => dropped[seq] = true,
                Verdict::Deliver { release_at_ns, copies } => {
                    for _ in 0..copies.max(1) {
                        arrivals.push((release_at_ns, seq as u64));
                    }
                }
            }
        }
        arrivals.sort_unstable();
        Self { arrivals, dropped }
    }

    pub fn is_dropped(&self, seq: u64) -> bool {
        usize::try_from(seq).ok().and_then(|s| self.dropped.get(s)).copied().unwrap_or(false)
    }

    /// Fraction of packets lost (index 0 is no packet).
    pub fn loss_rate(&self) -> f64 {
        let packets = self.dropped.len().saturating_sub(1);
        if packets == 0 {
            0.0
        } else {
            self.dropped.iter().filter(|d| **d).count() as f64 / packets as f64
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use teleop_data::compass::KinematicsTrial;

    /// A bunched session: packets in pairs 0.05 ms apart, pairs 4 ms apart (synthetic).
    fn bunched_session() -> Trial {
        let times: Vec<f64> = (0..101).map(|k| (k / 2) as f64 * 4e-3 + (k % 2) as f64 * 5e-5).collect();
        let frames = (0..times.len())
            .map(|k| {
                let mut pose = ArmPose::identity();
                pose.position_m.x = k as f64 * 1e-4;
                [pose; ARM_COUNT]
            })
            .collect();
        Trial {
            subject: "console".into(),
            trial: 1,
            kinematics: KinematicsTrial { name: "bunched".into(), rate_hz: 500.0, frames },
            labels: None,
            outcomes: None,
            skill: None,
            send_times_s: Some(times),
        }
    }

    #[test]
    fn a_session_streams_at_its_recorded_times_or_evenly_over_their_span() {
        let trial = bunched_session();
        let spec = StreamSpec::live(500.0, Default::default());
        let recorded = TrialStream::from_trial(&trial, &spec);
        let even = TrialStream::from_trial(&trial, &spec.with_console_timing(ConsoleTiming::Even));
        assert_eq!(recorded.send_times_ns[1..4], [50_000, 4_000_000, 4_050_000]);
        // The same 100 packets, span and motion; 2 ms apart.
        assert_eq!((even.len(), even.send_times_ns.last()), (recorded.len(), recorded.send_times_ns.last()));
        assert!(even.send_times_ns.windows(2).all(|w| w[1] - w[0] == 2_000_000), "{:?}", &even.send_times_ns[..4]);
        assert_eq!((even.period_ns, recorded.period_ns), (2_000_000, 2_000_000));
        assert_eq!(even.commands, recorded.commands);
    }
}
