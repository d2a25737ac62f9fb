//! The one command sampler: a source of poses, sampled at the console's rate, becomes the
//! numbered command stream. `master-console stream` and the evaluation harness both use it,
//! so a trial is numbered, timed and interpolated the same way live and in virtual time.
//!
//! - Sequence 0 is the source's pose at t = 0: the reference both sides start from. No packet
//!   carries it.
//! - Packet `seq ≥ 1` is sent at `t = seq / rate_hz` and carries the motion from the pose at
//!   `(seq − 1) / rate_hz` to the pose at `t` ([`ArmPose::delta_to`]).
//! - How a source interpolates between its frames is its own (lerp for position and gripper,
//!   slerp for orientation in every recorded source, through [`ArmPose::interpolate`]).

use teleop_protocol::pose::{ArmPose, BimanualDelta};
use teleop_protocol::wire::ARM_COUNT;

/// One packet of the stream.
#[derive(Clone, Copy, Debug)]
pub struct SampledCommand {
    pub seq: u64,
    /// Send time since the stream's start, seconds.
    pub t_s: f64,
    /// The source's poses at `t_s` (what the surgeon intends after this packet).
    pub poses: [ArmPose; ARM_COUNT],
    pub delta: BimanualDelta,
}

/// Samples a source at a fixed rate into numbered commands.
#[derive(Clone, Debug)]
pub struct CommandSampler {
    rate_hz: f64,
    last_seq: u64,
    prev: [ArmPose; ARM_COUNT],
}

impl CommandSampler {
    /// A stream at `rate_hz` from the source's poses at t = 0 (sequence 0).
    pub fn new(rate_hz: f64, start: [ArmPose; ARM_COUNT]) -> Self {
        Self { rate_hz, last_seq: 0, prev: start }
    }

    /// Send time of packet `seq`, seconds.
    pub fn send_time_s(&self, seq: u64) -> f64 {
        seq as f64 / self.rate_hz
    }

    /// The next packet, from the source's poses at its send time; `None` (the source has
    /// ended) ends the stream.
    pub fn next_command(
        &mut self,
        poses_at: impl FnOnce(f64) -> Option<[ArmPose; ARM_COUNT]>,
    ) -> Option<SampledCommand> {
        let seq = self.last_seq + 1;
        let t_s = self.send_time_s(seq);
        let poses = poses_at(t_s)?;
        let delta = BimanualDelta { arms: std::array::from_fn(|a| self.prev[a].delta_to(&poses[a])) };
        self.last_seq = seq;
        self.prev = poses;
        Some(SampledCommand { seq, t_s, poses, delta })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    fn at(x: f64) -> [ArmPose; ARM_COUNT] {
        let mut p = [ArmPose::identity(); ARM_COUNT];
        p[0].position_m = Vector3::new(x, 0.0, 0.0);
        p
    }

    #[test]
    fn packets_are_numbered_from_one_at_seq_over_rate_and_sum_to_the_path() {
        let mut s = CommandSampler::new(500.0, at(0.0));
        let mut sum = 0.0;
        let mut last = None;
        while let Some(c) = s.next_command(|t| (t <= 1.0).then(|| at(0.1 * t))) {
            assert_eq!(c.t_s, c.seq as f64 / 500.0);
            sum += c.delta.arms[0].delta_position_m.x;
            last = Some(c);
        }
        let last = last.unwrap();
        assert_eq!(last.seq, 500, "t = 1 s is packet 500; packet 1 is the first");
        assert!((sum - 0.1).abs() < 1e-12, "deltas sum to the path: {sum}");
        assert_eq!(last.poses[0].position_m.x, 0.1);
    }
}
