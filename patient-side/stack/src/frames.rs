//! Frames and record formats the patient's recordings share (the live node's
//! `session.mcap` and the harness's per-run recordings), so both open the same way in
//! Foxglove.

use nalgebra::{UnitQuaternion, Vector3};
use teleop_protocol::pose::ArmPose;
use teleop_protocol::wire::ARM_COUNT;

use patient_core::context::{ArmActivity, MotionContext};
use patient_core::controller::ModeTransition;
use patient_core::horizon::Horizon;
use teleop_protocol::task::MotionPrimitive;
use teleop_record::records::{HorizonRecord, ModeEventRecord, PoseRecord, RecognizedArmRecord, RecognizedMpRecord};

/// Frame of each arm's base (its remote centre of motion).
pub const ARM_FRAMES: [&str; ARM_COUNT] = ["psm1_base", "psm2_base"];
/// Frame of each arm's tool tip.
pub const TOOL_FRAMES: [&str; ARM_COUNT] = ["psm1_tool", "psm2_tool"];
/// Where each arm's base sits in the world frame, for the 3D view, metres.
pub const BASE_IN_WORLD_M: [[f64; 3]; ARM_COUNT] = [[-0.1, 0.0, 0.0], [0.1, 0.0, 0.0]];

/// `world_from_base` of arm `a` (static).
pub fn world_from_base(a: usize) -> ArmPose {
    ArmPose {
        position_m: Vector3::from(BASE_IN_WORLD_M[a.min(ARM_COUNT - 1)]),
        orientation: UnitQuaternion::identity(),
        gripper_rad: 0.0,
    }
}

/// A mode transition as recorded on [`teleop_record::records::PATIENT_MODE_EVENT`].
pub fn mode_event_record(t: &ModeTransition, event_seq: u32) -> ModeEventRecord {
    ModeEventRecord {
        event_seq,
        time_ns: t.time_ns,
        from: t.from.name().into(),
        to: t.to.name().into(),
        reason: format!("{:?}", t.reason),
        head_seq: t.head_seq,
    }
}

/// A motion context as recorded on [`teleop_record::records::RECOGNIZED_MP`] (and in a tick
/// record, for resim).
pub fn motion_context_record(ctx: &MotionContext) -> RecognizedMpRecord {
    RecognizedMpRecord {
        window_end_ns: ctx.time_ns,
        arms: ctx
            .arms
            .iter()
            .map(|a| RecognizedArmRecord { mp: a.mp.label().into(), confidence: a.confidence })
            .collect(),
    }
}

/// The motion context a record holds; `None` if an MP label is unknown or an arm is missing.
pub fn motion_context_of(r: &RecognizedMpRecord) -> Option<MotionContext> {
    let arm = |a: usize| {
        let rec = r.arms.get(a)?;
        Some(ArmActivity { mp: MotionPrimitive::from_label(&rec.mp)?, confidence: rec.confidence })
    };
    Some(MotionContext { time_ns: r.window_end_ns, arms: [arm(0)?, arm(1)?] })
}

/// A horizon as a tick record holds it (for resim).
pub fn horizon_record(h: &Horizon) -> HorizonRecord {
    HorizonRecord {
        end_seq: h.end_seq,
        frame_period_ns: h.frame_period_ns,
        command_period_ns: h.command_period_ns,
        poses: h.poses.iter().map(|p| p.each_ref().map(PoseRecord::from)).collect(),
    }
}

/// The horizon a record holds, exactly; `None` if a quaternion is not a valid unit one.
pub fn horizon_of(r: &HorizonRecord) -> Option<Horizon> {
    let poses = r.poses.iter().map(|[a, b]| Some([a.to_pose()?, b.to_pose()?])).collect::<Option<Vec<_>>>()?;
    Some(Horizon {
        end_seq: r.end_seq,
        frame_period_ns: r.frame_period_ns,
        command_period_ns: r.command_period_ns,
        poses,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_horizon_record_gives_back_the_same_horizon_bit_for_bit() {
        let poses = (0..4)
            .map(|i| {
                let mut p = ArmPose::identity();
                p.position_m = Vector3::new(0.1 / 3.0 * i as f64, -1e-7, std::f64::consts::PI);
                p.orientation = UnitQuaternion::from_euler_angles(0.3 * i as f64, 0.1, -0.7);
                p.gripper_rad = 0.2 + i as f64 / 7.0;
                [p, ArmPose::identity()]
            })
            .collect();
        let h = Horizon { end_seq: 41, frame_period_ns: 33_333_333, command_period_ns: 2_000_000, poses };
        let text = serde_json::to_string(&horizon_record(&h)).unwrap();
        let back = horizon_of(&serde_json::from_str(&text).unwrap()).unwrap();
        assert_eq!(back, h);
        let mut broken = horizon_record(&h);
        broken.poses[2][0].q = [0.0, 0.0, 0.0, 0.0];
        assert!(horizon_of(&broken).is_none(), "a zero quaternion is not a pose");
    }
}
