//! Frames and record formats the patient's recordings share (the live node's
//! `session.mcap` and the harness's per-run recordings), so both open the same way in
//! Foxglove.

use nalgebra::{UnitQuaternion, Vector3};
use teleop_protocol::pose::ArmPose;
use teleop_protocol::wire::ARM_COUNT;

use patient_core::context::{ArmActivity, MotionContext};
use patient_core::controller::ModeTransition;
use teleop_protocol::task::MotionPrimitive;
use teleop_record::records::{ModeEventRecord, RecognizedArmRecord, RecognizedMpRecord};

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
