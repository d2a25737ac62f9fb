//! Short-term recovery from a predicted horizon: the learned predictor's output, turned into
//! commands by the controller's thread, with the Kalman filter behind it.
//!
//! The learned model runs outside the control loop (a background thread live, a modelled
//! latency in the harness). Its output is a [`Horizon`]: the surgeon's predicted poses of both
//! arms in the task frame, one per frame period, starting at the pose after command
//! `end_seq` (the newest command, real or predicted, that its input window saw). The
//! [`HorizonPredictor`] keeps the newest valid horizon offered to it and predicts the command
//! of `seq` as the pose step of the horizon between the times of `seq − 1` and `seq`
//! (`command_period_ns` apart), interpolated between frames.
//!
//! Which horizon serves a gap: the model is re-run every frame, but a horizon whose window
//! holds predicted commands (its `end_seq` is past the newest real command) does not replace
//! the current one at once. The gap is served by the horizon of the last real window, as one
//! forecast, and it is *rolled out* (replaced by the newest horizon, whose window holds its own
//! predictions) only once it is `rollout_after_ms` old or about to run out. Re-anchoring on
//! every frame would instead chain the first steps of many horizons, and a model's error on
//! one frame's step, small against a second's motion, compounds over the chain. Horizons
//! held back are counted (`deferred`).
//!
//! The handover: for the first `handover_ms` after the newest real command the command is a
//! blend, `(1 − w)·fallback + w·horizon` with `w` rising linearly from 0 to 1 (slerp for the
//! rotation). The filter, fed by every real command up to the gap, knows the last few
//! milliseconds better than a horizon computed up to one model frame earlier; the horizon
//! knows the next second better.
//!
//! A horizon is refused when offered if a pose is not finite, a quaternion is off the unit
//! sphere, or its motion leaves the envelope (a step faster than `max_speed_m_s`, or farther
//! than `max_excursion_m` from its start). It cannot serve `seq` when it is late: older than
//! `max_age_commands` behind the newest real command, or not reaching `seq`. Then the fallback
//! (the Kalman filter, which observes every real command and predicts every `seq`, so its
//! state is always current) gives the command, and the fallback is counted.

use serde::{Deserialize, Serialize};
use teleop_protocol::pose::{align_quaternion_sign, ArmPose, BimanualDelta};
use teleop_protocol::wire::ARM_COUNT;

use crate::predictor::{Observation, PredictorError, ShortTermPredictor};

/// A predicted horizon (module docs).
#[derive(Clone, Debug, PartialEq)]
pub struct Horizon {
    /// The newest command the input window saw; `poses[0]` is the pose after it.
    pub end_seq: u64,
    /// Time between poses, nanoseconds.
    pub frame_period_ns: u64,
    /// Time between commands of the stream, nanoseconds.
    pub command_period_ns: u64,
    /// Both arms' poses in the task frame, `poses[i]` at `i` frame periods after `end_seq`.
    pub poses: Vec<[ArmPose; ARM_COUNT]>,
}

impl Horizon {
    /// The horizon of a forecast made after command `end_seq`: `start` (the pose after it),
    /// then `future`, one frame period apart.
    pub fn of_forecast(
        end_seq: u64,
        start: [ArmPose; ARM_COUNT],
        future: Vec<[ArmPose; ARM_COUNT]>,
        frame_period_ns: u64,
        command_period_ns: u64,
    ) -> Self {
        let mut poses = Vec::with_capacity(future.len() + 1);
        poses.push(start);
        poses.extend(future);
        Self { end_seq, frame_period_ns, command_period_ns, poses }
    }

    /// The pose `t_ns` after `end_seq`, linear between frames; `None` past the last one.
    fn at(&self, t_ns: u64) -> Option<[ArmPose; ARM_COUNT]> {
        let x = t_ns as f64 / self.frame_period_ns.max(1) as f64;
        let i = x.floor() as usize;
        let (a, b) = (self.poses.get(i)?, self.poses.get(i + 1).or_else(|| (x == i as f64).then(|| &self.poses[i]))?);
        let s = x - i as f64;
        Some(std::array::from_fn(|k| a[k].interpolate(&b[k], s)))
    }

    /// Commands after `end_seq` the horizon reaches.
    fn reach_commands(&self) -> u64 {
        let span_ns = self.poses.len().saturating_sub(1) as u64 * self.frame_period_ns;
        span_ns / self.command_period_ns.max(1)
    }
}

/// `[predictor.transformer]`: when a horizon is trusted.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HorizonConfig {
    /// A horizon whose window ended more than this before the newest real command is late,
    /// milliseconds.
    pub max_age_ms: f64,
    /// Fastest tool speed a horizon may ask for, m/s (the envelope's `max_speed_m_s`).
    pub max_speed_m_s: f64,
    /// Farthest a horizon may move a tool from its start, metres.
    pub max_excursion_m: f64,
    /// In a gap, how long the current horizon serves before the newest one (whose window
    /// holds predictions) takes over, milliseconds (module docs).
    pub rollout_after_ms: f64,
    /// At the start of a gap, the command fades from the fallback's to the horizon's over
    /// this long after the newest real command, milliseconds; 0 gives the horizon at once
    /// (module docs).
    pub handover_ms: f64,
}

impl Default for HorizonConfig {
    fn default() -> Self {
        Self {
            max_age_ms: 100.0,
            max_speed_m_s: 0.3,
            max_excursion_m: 0.08,
            rollout_after_ms: 1000.0,
            handover_ms: 100.0,
        }
    }
}

/// What the horizon predictor did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct HorizonCounters {
    pub offered: u64,
    /// Refused when offered: non-finite, off the unit quaternion, or outside the envelope.
    pub rejected: u64,
    /// Valid, but held back: the current horizon still serves the gap (module docs).
    pub deferred: u64,
    /// Commands the horizon gave.
    pub from_horizon: u64,
    /// Commands the fallback gave because no horizon could serve them (none, or late).
    pub fallback: u64,
}

impl HorizonCounters {
    /// Adds `other`'s counts (pooling runs).
    pub fn merge(&mut self, other: &Self) {
        self.offered += other.offered;
        self.rejected += other.rejected;
        self.deferred += other.deferred;
        self.from_horizon += other.from_horizon;
        self.fallback += other.fallback;
    }
}

/// Short-term recovery from horizons, with a fallback (module docs).
pub struct HorizonPredictor {
    name: &'static str,
    cfg: HorizonConfig,
    fallback: Box<dyn ShortTermPredictor>,
    horizon: Option<Horizon>,
    newest_real: Option<u64>,
    pub counters: HorizonCounters,
}

impl HorizonPredictor {
    pub fn new(name: &'static str, cfg: HorizonConfig, fallback: Box<dyn ShortTermPredictor>) -> Self {
        Self { name, cfg, fallback, horizon: None, newest_real: None, counters: HorizonCounters::default() }
    }

    /// Whether `h` is finite, on the unit quaternions and inside the envelope.
    fn valid(&self, h: &Horizon) -> bool {
        let Some(first) = h.poses.first() else { return false };
        let dt_s = h.frame_period_ns as f64 / 1e9;
        let finite = h.poses.iter().flatten().all(|p| p.is_finite() && (p.orientation.norm() - 1.0).abs() < 1e-3);
        let near = h.poses.iter().all(|f| {
            (0..ARM_COUNT).all(|a| (f[a].position_m - first[a].position_m).norm() <= self.cfg.max_excursion_m)
        });
        let slow = h.poses.windows(2).all(|w| {
            (0..ARM_COUNT).all(|a| (w[1][a].position_m - w[0][a].position_m).norm() <= self.cfg.max_speed_m_s * dt_s)
        });
        finite && near && slow && h.frame_period_ns > 0 && h.command_period_ns > 0
    }

    /// Whether `h` takes over from the current horizon (module docs): a horizon of real
    /// commands only, if not older; one that holds predictions, once the current one is
    /// `rollout_after_ms` old or about to run out.
    fn takes_over(&self, h: &Horizon) -> bool {
        let Some(cur) = &self.horizon else { return true };
        if self.newest_real.is_none_or(|real| h.end_seq <= real) {
            return h.end_seq >= cur.end_seq;
        }
        let rollout = (self.cfg.rollout_after_ms * 1e6 / h.command_period_ns.max(1) as f64).ceil() as u64;
        let last_served = cur.end_seq + cur.reach_commands();
        h.end_seq >= cur.end_seq + rollout || last_served <= h.end_seq + 1
    }

    /// The horizon's share of the command of `seq` (the handover, module docs).
    fn horizon_weight(&self, seq: u64) -> f64 {
        let (Some(h), Some(real)) = (&self.horizon, self.newest_real) else { return 1.0 };
        if self.cfg.handover_ms <= 0.0 {
            return 1.0;
        }
        let since_real_ms = seq.saturating_sub(real) as f64 * h.command_period_ns as f64 / 1e6;
        (since_real_ms / self.cfg.handover_ms).clamp(0.0, 1.0)
    }

    /// The horizon's command for `seq`, if it can serve it.
    fn command_from_horizon(&self, seq: u64) -> Option<BimanualDelta> {
        let h = self.horizon.as_ref()?;
        let max_age = (self.cfg.max_age_ms * 1e6 / h.command_period_ns as f64).ceil() as u64;
        let k = seq.checked_sub(h.end_seq)?;
        let stale = self.newest_real.is_some_and(|r| r > h.end_seq + max_age);
        if k == 0 || k > h.reach_commands() || stale {
            return None;
        }
        let (a, b) = (h.at((k - 1) * h.command_period_ns)?, h.at(k * h.command_period_ns)?);
        let mut d = BimanualDelta::zero();
        for arm in 0..ARM_COUNT {
            d.arms[arm] = a[arm].delta_to(&b[arm]);
        }
        d.is_finite().then_some(d)
    }
}

/// `(1 − w)·a + w·b`, the rotation by slerp the short way round.
fn blend(a: &BimanualDelta, b: &BimanualDelta, w: f64) -> BimanualDelta {
    let mut out = *b;
    for (o, (a, b)) in out.arms.iter_mut().zip(a.arms.iter().zip(&b.arms)) {
        o.delta_position_m = a.delta_position_m.lerp(&b.delta_position_m, w);
        o.delta_orientation =
            a.delta_orientation.slerp(&align_quaternion_sign(b.delta_orientation, &a.delta_orientation), w);
        o.delta_gripper_rad = a.delta_gripper_rad + (b.delta_gripper_rad - a.delta_gripper_rad) * w;
    }
    out
}

impl ShortTermPredictor for HorizonPredictor {
    fn name(&self) -> &'static str {
        self.name
    }

    fn observe(&mut self, seq: u64, command: &BimanualDelta) -> Observation {
        self.newest_real = self.newest_real.max(Some(seq));
        self.fallback.observe(seq, command)
    }

    fn predict(&mut self, seq: u64) -> Result<BimanualDelta, PredictorError> {
        let fallback = self.fallback.predict(seq);
        match self.command_from_horizon(seq) {
            Some(d) => {
                self.counters.from_horizon += 1;
                let w = self.horizon_weight(seq);
                Ok(match &fallback {
                    Ok(f) if w < 1.0 => blend(f, &d, w),
                    _ => d,
                })
            }
            None => {
                self.counters.fallback += 1;
                fallback
            }
        }
    }

    fn reset(&mut self) {
        self.fallback.reset();
        self.horizon = None;
        self.newest_real = None;
    }

    fn offer_horizon(&mut self, h: Horizon) -> bool {
        self.counters.offered += 1;
        if !self.valid(&h) {
            self.counters.rejected += 1;
            return false;
        }
        if !self.takes_over(&h) {
            self.counters.deferred += 1;
            return false;
        }
        self.horizon = Some(h);
        true
    }

    fn horizon_counters(&self) -> Option<HorizonCounters> {
        Some(self.counters)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::predictor::Hold;
    use nalgebra::Vector3;

    fn line(end_seq: u64, speed_m_s: f64) -> Horizon {
        let poses = (0..31)
            .map(|i| {
                let mut p = ArmPose::identity();
                p.position_m = Vector3::new(speed_m_s * i as f64 / 30.0, 0.0, 0.0);
                [p; ARM_COUNT]
            })
            .collect();
        Horizon { end_seq, frame_period_ns: 33_333_333, command_period_ns: 2_000_000, poses }
    }

    /// The defaults without the handover blend: the horizon's own commands.
    fn predictor() -> HorizonPredictor {
        let cfg = HorizonConfig { handover_ms: 0.0, ..HorizonConfig::default() };
        HorizonPredictor::new("transformer", cfg, Box::new(Hold))
    }

    #[test]
    fn a_horizon_becomes_its_pose_steps_and_then_falls_back() {
        let mut p = predictor();
        p.observe(100, &BimanualDelta::zero());
        assert!(p.offer_horizon(line(100, 0.05)));
        let d = p.predict(101).unwrap();
        // 0.05 m/s for 2 ms: 0.1 mm per command.
        assert!((d.arms[0].delta_position_m.x - 1e-4).abs() < 1e-9, "{d:?}");
        // The horizon reaches 30 frames (999.99999 ms) = 499 whole commands; beyond, the
        // fallback (Hold) answers.
        assert!(p.predict(599).unwrap().arms[0].delta_position_m.x > 0.0);
        assert_eq!(p.predict(600).unwrap(), BimanualDelta::zero());
        assert_eq!(p.counters.from_horizon, 2);
        assert_eq!(p.counters.fallback, 1);
    }

    #[test]
    fn bad_or_late_horizons_are_not_used() {
        let mut p = predictor();
        assert!(!p.offer_horizon(line(0, 0.6)), "faster than the envelope");
        let mut nan = line(0, 0.05);
        nan.poses[3][1].position_m.y = f64::NAN;
        assert!(!p.offer_horizon(nan));
        let mut far = line(0, 0.05);
        far.poses[30][0].position_m.z = 0.2;
        assert!(!p.offer_horizon(far), "farther than the excursion limit (and too fast)");
        assert_eq!(p.counters.rejected, 3);
        // A valid horizon that the real stream has left behind (100 ms = 50 commands) is late.
        assert!(p.offer_horizon(line(10, 0.05)));
        p.observe(70, &BimanualDelta::zero());
        assert_eq!(p.predict(71).unwrap(), BimanualDelta::zero(), "late: the fallback");
        assert_eq!(p.counters.fallback, 1);
        p.reset();
        assert_eq!(p.predict(12).unwrap(), BimanualDelta::zero(), "a reset forgets the horizon");
    }

    #[test]
    fn a_gap_is_served_by_the_last_real_horizon_until_it_is_rolled_out() {
        // 2 ms commands: rollout_after_ms = 500 is 250 commands.
        let cfg = HorizonConfig { rollout_after_ms: 500.0, handover_ms: 0.0, ..HorizonConfig::default() };
        let mut p = HorizonPredictor::new("transformer", cfg, Box::new(Hold));
        p.observe(100, &BimanualDelta::zero());
        assert!(p.offer_horizon(line(100, 0.05)), "the first horizon is taken");
        assert!(p.offer_horizon(line(100, 0.05)), "a horizon of real commands only is taken");
        assert!(!p.offer_horizon(line(90, 0.05)), "but not an older one");
        // The gap: horizons whose windows hold predicted commands are held back...
        assert!(!p.offer_horizon(line(117, 0.02)));
        assert!(!p.offer_horizon(line(349, 0.02)));
        assert_eq!(p.counters.deferred, 3);
        let d = p.predict(120).unwrap();
        assert!((d.arms[0].delta_position_m.x - 1e-4).abs() < 1e-9, "the real window's forecast serves: {d:?}");
        // ...until the current one is 500 ms old; then the newest rolls it out.
        assert!(p.offer_horizon(line(350, 0.02)));
        let d = p.predict(351).unwrap();
        assert!((d.arms[0].delta_position_m.x - 4e-5).abs() < 1e-9, "the rolled-out horizon serves: {d:?}");
        // A real command ends the gap: the next horizon of real commands takes over at once.
        p.observe(360, &BimanualDelta::zero());
        assert!(p.offer_horizon(line(360, 0.05)));
    }

    #[test]
    fn by_default_a_horizon_is_rolled_out_when_it_runs_out() {
        let mut p = predictor();
        p.observe(100, &BimanualDelta::zero());
        assert!(p.offer_horizon(line(100, 0.05)));
        // It serves up to seq 599 (499 commands): a horizon after 597 could not take over in
        // time for 599's successor; one after 598 does.
        assert!(!p.offer_horizon(line(597, 0.02)));
        assert!(p.offer_horizon(line(598, 0.02)));
    }

    #[test]
    fn the_handover_fades_from_the_fallback_to_the_horizon() {
        let cfg = HorizonConfig { handover_ms: 10.0, ..HorizonConfig::default() };
        let mut p = HorizonPredictor::new("transformer", cfg, Box::new(Hold));
        p.observe(100, &BimanualDelta::zero());
        assert!(p.offer_horizon(line(98, 0.05)));
        // Hold gives zero; the horizon 0.1 mm per command. 2 ms after the newest real command
        // the horizon has 2/10 of the command, from 10 ms on all of it.
        let x = |p: &mut HorizonPredictor, seq| p.predict(seq).unwrap().arms[0].delta_position_m.x;
        assert!((x(&mut p, 101) - 0.2e-4).abs() < 1e-9);
        assert!((x(&mut p, 103) - 0.6e-4).abs() < 1e-9);
        assert!((x(&mut p, 105) - 1e-4).abs() < 1e-9);
        assert!((x(&mut p, 120) - 1e-4).abs() < 1e-9);
    }
}
