//! The controller's `MotionContext` slot: what the patient side currently believes the
//! surgeon is doing, per arm (the recognized motion primitive and its confidence).
//!
//! The recognizer runs off the control thread on the measured state; the shell hands its
//! newest output to [`crate::controller::RecoveryController::set_motion_context`] between
//! iterations and never waits for it. The slot holds the latest value; the context-aware
//! predictors and the long-term planner read it. A context older than its `max_age_ns` (or
//! from before a reset) is not trusted: [`MotionContext::fresh_at`] says which.

use teleop_protocol::task::MotionPrimitive;
use teleop_protocol::wire::ARM_COUNT;

/// One arm's recognized activity.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ArmActivity {
    pub mp: MotionPrimitive,
    /// The recognizer's probability of `mp`, in [0, 1].
    pub confidence: f32,
}

/// The recognized activity of both arms, from a window that ended at `time_ns`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MotionContext {
    /// End of the window the recognition is of (the patient's clock).
    pub time_ns: u64,
    pub arms: [ArmActivity; ARM_COUNT],
}

impl MotionContext {
    /// Whether every value is in range (a confidence outside [0, 1] or NaN is refused).
    pub fn is_valid(&self) -> bool {
        self.arms.iter().all(|a| (0.0..=1.0).contains(&a.confidence))
    }

    /// The context, if it is no older than `max_age_ns` at `now_ns`.
    pub fn fresh_at(&self, now_ns: u64, max_age_ns: u64) -> Option<&Self> {
        (now_ns.saturating_sub(self.time_ns) <= max_age_ns).then_some(self)
    }
}

/// The slot: the latest valid context and what was refused.
#[derive(Clone, Debug, Default)]
pub struct ContextSlot {
    latest: Option<MotionContext>,
    /// Contexts refused as invalid or older than the one held.
    pub refused: u64,
}

impl ContextSlot {
    /// Keeps `ctx` if it is valid and not older than the one held; returns whether it was kept.
    pub fn offer(&mut self, ctx: MotionContext) -> bool {
        let older = self.latest.is_some_and(|l| ctx.time_ns < l.time_ns);
        if !ctx.is_valid() || older {
            self.refused += 1;
            return false;
        }
        self.latest = Some(ctx);
        true
    }

    pub fn latest(&self) -> Option<&MotionContext> {
        self.latest.as_ref()
    }

    /// Forgets the context (a reset: the next one must come from a window after it).
    pub fn clear(&mut self) {
        self.latest = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ctx(time_ns: u64, confidence: f32) -> MotionContext {
        let a = ArmActivity { mp: MotionPrimitive::GraspGrasperPeg, confidence };
        MotionContext { time_ns, arms: [a; ARM_COUNT] }
    }

    #[test]
    fn the_slot_keeps_the_newest_valid_context() {
        let mut s = ContextSlot::default();
        assert!(s.offer(ctx(10, 0.9)));
        assert!(!s.offer(ctx(5, 0.9)), "older than the one held");
        assert!(!s.offer(ctx(20, f32::NAN)), "NaN confidence");
        assert!(!s.offer(ctx(20, 1.5)), "confidence above 1");
        assert_eq!(s.latest().map(|c| c.time_ns), Some(10));
        assert_eq!(s.refused, 3);
        s.clear();
        assert!(s.latest().is_none());
        assert!(s.offer(ctx(1, 0.5)), "after a reset any valid context is taken");
    }

    #[test]
    fn a_stale_context_is_not_fresh() {
        let c = ctx(1_000, 0.8);
        assert!(c.fresh_at(1_500, 500).is_some());
        assert!(c.fresh_at(1_501, 500).is_none());
    }
}
