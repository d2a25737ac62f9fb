//! The peg-transfer task model: motion primitives (MPs) as action triplets, after the paper's
//! Fig. 1 and Table I, and the grammar of one transfer ([`TRANSFER`]): which grasper does
//! which MP toward which target, and who holds the peg after each step ([`PegState`]). From
//! the MP under way and the peg's state, [`remaining_steps`] gives the steps that complete the
//! transfer: long-term recovery's plan, before geometry turns each target into a pose. The
//! geometric safe state (where the pegs and tools are) is checked elsewhere, from poses.

use serde::{Deserialize, Serialize};

/// Which grasper an MP uses (COMPASS labels say `L` / `R`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Grasper {
    Left,
    Right,
}

/// Which arm (index into per-arm arrays) each grasper is; the default is COMPASS's (PSM1 = the
/// right grasper, PSM2 = the left).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct GrasperArms {
    pub left: usize,
    pub right: usize,
}

impl Default for GrasperArms {
    fn default() -> Self {
        Self { left: 1, right: 0 }
    }
}

impl GrasperArms {
    pub fn arm(&self, g: Grasper) -> usize {
        match g {
            Grasper::Left => self.left,
            Grasper::Right => self.right,
        }
    }
}

impl GrasperArms {
    /// The grasper `arm` is.
    pub fn grasper(&self, arm: usize) -> Grasper {
        if arm == self.left {
            Grasper::Left
        } else {
            Grasper::Right
        }
    }
}

/// The six motion primitives of the peg-transfer task, plus Idle.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum MotionPrimitive {
    Idle,
    /// Touch(Grasper, Peg): approach the peg.
    TouchGrasperPeg,
    /// Grasp(Grasper, Peg): align and close the jaws.
    GraspGrasperPeg,
    /// Untouch(Peg, Pole): lift the peg off its pole.
    UntouchPegPole,
    /// Release(Grasper, Peg): open the jaws.
    ReleaseGrasperPeg,
    /// Touch(Peg, Pole): bring the peg to the target pole.
    TouchPegPole,
    /// Untouch(Grasper, Peg): move the grasper away from the peg.
    UntouchGrasperPeg,
}

impl MotionPrimitive {
    /// Wire code meaning "not known".
    pub const UNKNOWN_CODE: u8 = 0xFF;

    pub const ALL: [MotionPrimitive; 7] = [
        Self::Idle,
        Self::TouchGrasperPeg,
        Self::GraspGrasperPeg,
        Self::UntouchPegPole,
        Self::ReleaseGrasperPeg,
        Self::TouchPegPole,
        Self::UntouchGrasperPeg,
    ];

    pub fn code(self) -> u8 {
        self as u8
    }

    pub fn from_code(code: u8) -> Option<Self> {
        Self::ALL.get(code as usize).copied()
    }

    /// The MP whose [`MotionPrimitive::label`] is `label`.
    pub fn from_label(label: &str) -> Option<Self> {
        Self::ALL.iter().copied().find(|m| m.label() == label)
    }

    /// The label as the paper and COMPASS write it (without the grasper side).
    pub fn label(self) -> &'static str {
        match self {
            Self::Idle => "Idle",
            Self::TouchGrasperPeg => "Touch(Grasper, Peg)",
            Self::GraspGrasperPeg => "Grasp(Grasper, Peg)",
            Self::UntouchPegPole => "Untouch(Peg, Pole)",
            Self::ReleaseGrasperPeg => "Release(Grasper, Peg)",
            Self::TouchPegPole => "Touch(Peg, Pole)",
            Self::UntouchGrasperPeg => "Untouch(Grasper, Peg)",
        }
    }
}

/// Where a step of a transfer ends, named by its meaning; the pegboard's geometry turns it
/// into a pose.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum StepTarget {
    /// The peg on its source pole, at grasp height.
    PegOnSource,
    /// The peg lifted clear of its source pole.
    PegLifted,
    /// The exchange zone between the graspers.
    Exchange,
    /// The grasper's rest pose.
    Rest,
    /// The target pole, at grasp height.
    TargetPole,
}

/// Who holds the peg of the transfer under way.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum PegState {
    /// On its source pole, held by neither grasper.
    OnSource,
    HeldBy(Grasper),
    /// Both graspers hold it (during the exchange).
    HeldByBoth,
    /// Released on its target pole: the transfer is complete.
    OnTarget,
}

/// One step of a transfer: an MP, the grasper doing it, where it ends, and who holds the peg
/// once it is done.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Step {
    pub mp: MotionPrimitive,
    pub grasper: Grasper,
    pub target: StepTarget,
    /// The peg's state before and after the step.
    pub before: PegState,
    pub after: PegState,
    /// The other grasper's move during the step, unlabelled in the demonstrations: while the
    /// right grasper reaches the exchange zone, the left one brings the peg there.
    pub companion: Option<(Grasper, StepTarget)>,
}

const fn step(mp: MotionPrimitive, grasper: Grasper, target: StepTarget, before: PegState, after: PegState) -> Step {
    Step { mp, grasper, target, before, after, companion: None }
}

/// The grammar of one peg transfer, in order (Fig. 1; the order of the four real COMPASS
/// label files, where the left grasper picks and the right places).
pub const TRANSFER: [Step; 9] = {
    use Grasper::{Left as L, Right as R};
    use MotionPrimitive as M;
    use PegState::{HeldBy, HeldByBoth, OnSource, OnTarget};
    use StepTarget as T;
    [
        step(M::TouchGrasperPeg, L, T::PegOnSource, OnSource, OnSource),
        step(M::GraspGrasperPeg, L, T::PegOnSource, OnSource, HeldBy(L)),
        step(M::UntouchPegPole, L, T::PegLifted, HeldBy(L), HeldBy(L)),
        Step { companion: Some((L, T::Exchange)), ..step(M::TouchGrasperPeg, R, T::Exchange, HeldBy(L), HeldBy(L)) },
        step(M::GraspGrasperPeg, R, T::Exchange, HeldBy(L), HeldByBoth),
        step(M::ReleaseGrasperPeg, L, T::Exchange, HeldByBoth, HeldBy(R)),
        step(M::UntouchGrasperPeg, L, T::Rest, HeldBy(R), HeldBy(R)),
        step(M::TouchPegPole, R, T::TargetPole, HeldBy(R), HeldBy(R)),
        step(M::ReleaseGrasperPeg, R, T::TargetPole, HeldBy(R), OnTarget),
    ]
};

/// The steps that complete the transfer when `grasper` is doing `mp` and the peg is in
/// `peg`, the step under way first; empty once the peg is on its target pole.
///
/// The step is the one of [`TRANSFER`] with that MP and grasper whose `before` state is
/// `peg`, which also places the irregular MPs of real demonstrations: an `Untouch(Grasper,
/// Peg)` of the left grasper with the peg still on its pole is a Touch broken off (the
/// transfer goes on from its Touch), and a `Release` of the left grasper with the peg on its
/// pole is a failed grasp (it goes on from the Grasp). `None` when the triple fits no step:
/// the plan cannot be derived (for example `Idle`, or a state the grammar does not know), and
/// long-term recovery must stop instead.
pub fn remaining_steps(mp: MotionPrimitive, grasper: Grasper, peg: PegState) -> Option<&'static [Step]> {
    if peg == PegState::OnTarget {
        return Some(&[]);
    }
    let exact = TRANSFER.iter().position(|s| s.mp == mp && s.grasper == grasper && s.before == peg);
    let retry = match (mp, grasper, peg) {
        (MotionPrimitive::UntouchGrasperPeg, Grasper::Left, PegState::OnSource) => Some(0),
        (MotionPrimitive::ReleaseGrasperPeg, Grasper::Left, PegState::OnSource) => Some(1),
        _ => None,
    };
    exact.or(retry).map(|i| &TRANSFER[i..])
}

/// The pegboard in the task frame, metres: six source poles on the left, six target poles
/// mirrored on the right (x to the right, y away from the camera, z up), the exchange zone
/// and each grasper's rest. The default is the geometry the synthetic generator builds
/// (`teleop_data::synthetic`, which reads it from here); a real board goes in config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PegBoard {
    /// The source poles' bases.
    pub source_poles_m: Vec<[f64; 3]>,
    /// The target poles' bases.
    pub target_poles_m: Vec<[f64; 3]>,
    /// Pole height above its base.
    pub pole_height_m: f64,
    /// Height above a pole's base at which a peg on it is grasped.
    pub grasp_height_m: f64,
    /// How far a peg is lifted to clear its pole.
    pub lift_m: f64,
    /// The centre of the exchange zone.
    pub exchange_m: [f64; 3],
    /// Each grasper stops this far along x from the exchange centre (the left one on −x).
    pub exchange_offset_m: f64,
    /// The rest poses' positions of the left and the right grasper.
    pub rest_left_m: [f64; 3],
    pub rest_right_m: [f64; 3],
}

impl Default for PegBoard {
    fn default() -> Self {
        let source: Vec<[f64; 3]> =
            (0..6).map(|i| [-0.040 + 0.012 * (i % 2) as f64, -0.012 + 0.012 * (i / 2) as f64, 0.0]).collect();
        let target = source.iter().map(|p| [-p[0], p[1], 0.0]).collect();
        Self {
            source_poles_m: source,
            target_poles_m: target,
            pole_height_m: 0.025,
            grasp_height_m: 0.022,
            lift_m: 0.030,
            exchange_m: [0.0, 0.0, 0.035],
            exchange_offset_m: 0.006,
            rest_left_m: [-0.030, 0.0, 0.050],
            rest_right_m: [0.030, 0.0, 0.050],
        }
    }
}

impl PegBoard {
    /// Where a step toward `target` ends for `grasper` (tool position, task frame), with the
    /// peg of the transfer on source pole `source` and bound for target pole `destination`;
    /// `None` for a pole the board does not have.
    pub fn position(
        &self,
        target: StepTarget,
        grasper: Grasper,
        source: usize,
        destination: usize,
    ) -> Option<nalgebra::Vector3<f64>> {
        use nalgebra::Vector3;
        let up = |h: f64| Vector3::new(0.0, 0.0, h);
        let side = match grasper {
            Grasper::Left => -1.0,
            Grasper::Right => 1.0,
        };
        Some(match target {
            StepTarget::PegOnSource => Vector3::from(*self.source_poles_m.get(source)?) + up(self.grasp_height_m),
            StepTarget::PegLifted => {
                Vector3::from(*self.source_poles_m.get(source)?) + up(self.grasp_height_m + self.lift_m)
            }
            StepTarget::Exchange => {
                Vector3::from(self.exchange_m) + Vector3::new(side * self.exchange_offset_m, 0.0, 0.0)
            }
            StepTarget::Rest => Vector3::from(match grasper {
                Grasper::Left => self.rest_left_m,
                Grasper::Right => self.rest_right_m,
            }),
            StepTarget::TargetPole => Vector3::from(*self.target_poles_m.get(destination)?) + up(self.grasp_height_m),
        })
    }

    /// Every value finite, heights positive, at least one pole of each kind.
    pub fn validate(&self) -> Result<(), String> {
        let finite = |p: &[f64; 3]| p.iter().all(|v| v.is_finite());
        let poles = self.source_poles_m.iter().chain(&self.target_poles_m);
        if self.source_poles_m.is_empty() || self.target_poles_m.is_empty() {
            return Err("source_poles_m and target_poles_m need at least one pole each".into());
        }
        if !poles.clone().all(finite) || ![self.exchange_m, self.rest_left_m, self.rest_right_m].iter().all(finite) {
            return Err("every position must be finite".into());
        }
        let heights = [self.pole_height_m, self.grasp_height_m, self.lift_m];
        if !heights.iter().all(|h| h.is_finite() && *h > 0.0) || !self.exchange_offset_m.is_finite() {
            return Err("pole_height_m, grasp_height_m and lift_m must be > 0 (finite)".into());
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_round_trip_and_unknown_is_reserved() {
        for mp in MotionPrimitive::ALL {
            assert_eq!(MotionPrimitive::from_code(mp.code()), Some(mp));
        }
        assert_eq!(MotionPrimitive::from_code(MotionPrimitive::UNKNOWN_CODE), None);
        for mp in MotionPrimitive::ALL {
            assert_eq!(MotionPrimitive::from_label(mp.label()), Some(mp));
        }
        assert_eq!(MotionPrimitive::from_label("Grasp"), None);
    }

    #[test]
    fn the_transfer_chains_its_peg_states_and_ends_on_the_target_pole() {
        assert_eq!(TRANSFER[0].before, PegState::OnSource);
        for w in TRANSFER.windows(2) {
            assert_eq!(w[0].after, w[1].before, "{:?} then {:?}", w[0], w[1]);
        }
        assert_eq!(TRANSFER[TRANSFER.len() - 1].after, PegState::OnTarget);
    }

    #[test]
    fn the_plan_goes_on_from_the_step_under_way() {
        use Grasper::{Left, Right};
        use MotionPrimitive as M;
        let plan = remaining_steps(M::TouchGrasperPeg, Right, PegState::HeldBy(Left)).unwrap();
        assert_eq!(plan.len(), 6);
        assert_eq!((plan[0].mp, plan[0].target), (M::TouchGrasperPeg, StepTarget::Exchange));
        // The same MP and grasper in another peg state is another step.
        let release_l = remaining_steps(M::ReleaseGrasperPeg, Left, PegState::HeldByBoth).unwrap();
        assert_eq!(release_l.len(), 4);
        let release_r = remaining_steps(M::ReleaseGrasperPeg, Right, PegState::HeldBy(Right)).unwrap();
        assert_eq!((release_r.len(), release_r[0].target), (1, StepTarget::TargetPole));
        assert_eq!(remaining_steps(M::TouchPegPole, Right, PegState::OnTarget), Some(&[][..]));
    }

    #[test]
    fn irregular_mps_resume_the_transfer_and_nonsense_has_no_plan() {
        use Grasper::{Left, Right};
        use MotionPrimitive as M;
        let broken_touch = remaining_steps(M::UntouchGrasperPeg, Left, PegState::OnSource).unwrap();
        assert_eq!(broken_touch, &TRANSFER[..]);
        let failed_grasp = remaining_steps(M::ReleaseGrasperPeg, Left, PegState::OnSource).unwrap();
        assert_eq!(failed_grasp[0].mp, M::GraspGrasperPeg);
        assert_eq!(remaining_steps(M::Idle, Left, PegState::OnSource), None);
        assert_eq!(remaining_steps(M::TouchPegPole, Left, PegState::HeldBy(Right)), None);
        assert_eq!(remaining_steps(M::GraspGrasperPeg, Right, PegState::OnSource), None);
    }

    #[test]
    fn every_step_of_a_transfer_has_a_goal_on_the_board() {
        let board = PegBoard::default();
        assert!(board.validate().is_ok());
        let goals: Vec<[f64; 3]> =
            TRANSFER.iter().map(|s| board.position(s.target, s.grasper, 2, 5).unwrap().into()).collect();
        let close = |a: [f64; 3], b: [f64; 3]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-12);
        assert!(close(goals[0], [-0.040, 0.0, 0.022]), "the peg on source pole 2: {:?}", goals[0]);
        assert!(close(goals[2], [-0.040, 0.0, 0.052]), "lifted clear: {:?}", goals[2]);
        assert!(close(goals[3], [0.006, 0.0, 0.035]) && close(goals[5], [-0.006, 0.0, 0.035]), "exchange");
        assert!(close(goals[6], [-0.030, 0.0, 0.050]), "the left grasper rests on the left");
        assert!(close(goals[8], [0.028, 0.012, 0.022]), "target pole 5: {:?}", goals[8]);
        assert_eq!(board.position(StepTarget::TargetPole, Grasper::Right, 0, 6), None);
        let bad = PegBoard { lift_m: f64::NAN, ..PegBoard::default() };
        assert!(bad.validate().unwrap_err().contains("lift_m"));
    }
}
