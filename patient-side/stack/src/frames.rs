//! Frames and record formats the patient's recordings share (the live node's
//! `session.mcap` and the harness's per-run recordings), so both open the same way in
//! Foxglove. The tick's inputs are their own record (`patient_core::tick_inputs`).

use nalgebra::{UnitQuaternion, Vector3};
use teleop_protocol::pose::ArmPose;
use teleop_protocol::wire::ARM_COUNT;

use patient_core::controller::ModeTransition;
use teleop_topics::records::ModeEventRecord;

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

/// A mode transition as recorded on [`teleop_topics::records::PATIENT_MODE_EVENT`].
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
