//! The peg-transfer task model: motion primitives (MPs) as action triplets, after the paper's
//! Fig. 1 and Table I. The grammar graph and the safe state will live here as well.

use serde::{Deserialize, Serialize};

/// Which grasper an MP uses (COMPASS labels say `L` / `R`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Grasper {
    Left,
    Right,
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
}
