//! Typed records: every recorded channel is a [`Topic`] constant (name, schema and the
//! record type it carries), here, beside its record struct.
//!
//! Writers (`teleop_record::Recorder::record`, `teleop_record::RecordSender::send`) take the topic
//! constant and a value of its record type, so a topic's name, schema and shape cannot drift
//! apart between the patient, the console, the relay, the harness, `summarize` and `resim`;
//! readers use `teleop_record::RecordingContents::records` with the same constant. The tick's
//! inputs are recorded as `patient_core::tick_inputs::TickInputs` on that crate's
//! `PATIENT_TICK` topic: the type the loop runs on is the record.
//!
//! Foxglove's well-known schemas (`/tf`, the tool poses) keep their JSON builders
//! (`teleop_record::pose_in_frame`, `teleop_record::frame_transform`); their topics carry
//! `serde_json::Value`, as do the free-form statistics channels.

use std::borrow::Cow;
use std::marker::PhantomData;

use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use teleop_protocol::pose::{ArmDelta, ArmPose, BimanualDelta};
use teleop_protocol::wire::{ModeEvent, SurgeonCommand, ARM_COUNT};

use crate::{schemas, SchemaDef};

/// A recorded channel: its topic name, its schema, and (as a type) the record it carries.
pub struct Topic<R> {
    pub name: &'static str,
    pub schema: SchemaDef,
    record: PhantomData<fn() -> R>,
}

impl<R> Topic<R> {
    pub const fn new(name: &'static str, schema: SchemaDef) -> Self {
        Self { name, schema, record: PhantomData }
    }

    /// The channel to declare: `(name, schema)`, for [`crate::Recorder::add_topics`].
    pub const fn channel(&self) -> (&'static str, SchemaDef) {
        (self.name, self.schema)
    }
}

impl<R> Clone for Topic<R> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<R> Copy for Topic<R> {}

// ---- The patient node ----

/// Every surgeon packet the patient decoded, with its arrival time.
pub const COMMAND_RECEIVED: Topic<CommandRecord> = Topic::new("/patient/command_received", schemas::SURGEON_COMMAND);
/// What one control iteration executed.
pub const COMMAND_EXECUTED: Topic<ExecutedRecord> = Topic::new("/patient/command_executed", schemas::EXECUTED_COMMAND);
/// The controller's mode transitions.
pub const PATIENT_MODE_EVENT: Topic<ModeEventRecord> = Topic::new("/patient/mode_event", schemas::MODE_EVENT);
/// Long-term recovery: the plan when it starts (`"event": "plan"`) and, when it ends, the plan
/// as run and the safe state checked from the measured poses (`"event": "end"`).
pub const LONG_TERM: Topic<Value> = Topic::new("/patient/long_term", schemas::STATS);
/// The control loop's start time.
pub const LOOP_START: Topic<LoopStartRecord> = Topic::new("/patient/loop_start", schemas::STATS);
/// A surgeon reset request as the patient received it.
pub const PATIENT_RESET: Topic<ResetRecord> = Topic::new("/patient/reset", schemas::RESET_REQUEST);
/// The patient's 100 Hz state.
pub const PATIENT_STATE: Topic<PatientStateRecord> = Topic::new("/patient/state", schemas::PATIENT_STATE);
/// The reference was (re-)anchored.
pub const ANCHOR: Topic<AnchorRecord> = Topic::new("/patient/anchor", schemas::ANCHOR);
/// The network monitor's statistics.
pub const MONITOR: Topic<MonitorRecord> = Topic::new("/patient/monitor", schemas::STATS);
/// The live recognizer's output (also published on `teleop/<s>/patient/mp`, as JSON).
pub const RECOGNIZED_MP: Topic<RecognizedMpRecord> = Topic::new("/patient/recognized_mp", schemas::RECOGNIZED_MP);
/// A packet that did not decode.
pub const MALFORMED: Topic<MalformedRecord> = Topic::new("/patient/malformed", schemas::STATS);
/// Each PSM's measured tool pose (Foxglove `PoseInFrame`, [`crate::pose_in_frame`]).
pub const TOOL_POSE: [Topic<Value>; ARM_COUNT] =
    [Topic::new("/psm1/tool_pose", schemas::POSE_IN_FRAME), Topic::new("/psm2/tool_pose", schemas::POSE_IN_FRAME)];
/// Each PSM's intended tool pose (the harness's recordings).
pub const INTENDED_POSE: [Topic<Value>; ARM_COUNT] = [
    Topic::new("/psm1/intended_pose", schemas::POSE_IN_FRAME),
    Topic::new("/psm2/intended_pose", schemas::POSE_IN_FRAME),
];
/// Each PSM's planned path (Foxglove `PosesInFrame`, [`crate::poses_in_frame`]): the
/// long-term plan's start and step goals (`eval table4`'s Fig. 10).
pub const PLANNED_PATH: [Topic<Value>; ARM_COUNT] = [
    Topic::new("/psm1/planned_path", schemas::POSES_IN_FRAME),
    Topic::new("/psm2/planned_path", schemas::POSES_IN_FRAME),
];
/// Each PSM's executed path as one `PosesInFrame` (the same figure).
pub const EXECUTED_PATH: [Topic<Value>; ARM_COUNT] = [
    Topic::new("/psm1/executed_path", schemas::POSES_IN_FRAME),
    Topic::new("/psm2/executed_path", schemas::POSES_IN_FRAME),
];
/// Each PSM's commanded path over the last seconds (the patient's reference; the live view).
pub const COMMANDED_PATH: [Topic<Value>; ARM_COUNT] = [
    Topic::new("/psm1/commanded_path", schemas::POSES_IN_FRAME),
    Topic::new("/psm2/commanded_path", schemas::POSES_IN_FRAME),
];
/// The patient's live status as the live view serves it (`teleop_protocol::status`).
pub const PATIENT_STATUS: Topic<Value> = Topic::new("/patient/status", schemas::STATS);
/// Frame transforms (Foxglove `FrameTransform`, [`crate::frame_transform`]).
pub const TF: Topic<Value> = Topic::new("/tf", schemas::FRAME_TRANSFORM);

// ---- The master console ----

/// Every surgeon packet the console sent.
pub const COMMAND_SENT: Topic<CommandRecord> = Topic::new("/console/command_sent", schemas::SURGEON_COMMAND);
/// A reset request the console sent.
pub const RESET_SENT: Topic<ResetRecord> = Topic::new("/console/reset_sent", schemas::RESET_REQUEST);
/// The patient's mode events as the console received them.
pub const CONSOLE_MODE_EVENT: Topic<ModeEventRecord> = Topic::new("/console/mode_event", schemas::MODE_EVENT);
/// Robot feedback as the console received it (every 10th).
pub const CONSOLE_FEEDBACK: Topic<FeedbackRecord> = Topic::new("/console/feedback", schemas::STATS);
/// The source's motion-primitive labels, from a sequence number on.
pub const MOTION_PRIMITIVE: Topic<MotionPrimitiveRecord> =
    Topic::new("/console/motion_primitive", schemas::MOTION_PRIMITIVE);

// ---- The relay ----

/// One impairment verdict per forwarded packet.
pub const NETEM_VERDICT: Topic<VerdictRecord> = Topic::new("/netem/verdict", schemas::NETEM_VERDICT);
/// The relay's periodic counters.
pub const NETEM_STATS: Topic<Value> = Topic::new("/netem/stats", schemas::STATS);

// ---- Records ----

/// One arm's command: `dp_m` [x, y, z], `dq` [x, y, z, w], `dg_rad`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ArmDeltaRecord {
    pub dp_m: [f64; 3],
    pub dq: [f64; 4],
    pub dg_rad: f64,
}

impl From<&ArmDelta> for ArmDeltaRecord {
    fn from(a: &ArmDelta) -> Self {
        let q = a.delta_orientation.quaternion();
        let p = &a.delta_position_m;
        Self { dp_m: [p.x, p.y, p.z], dq: [q.i, q.j, q.k, q.w], dg_rad: a.delta_gripper_rad }
    }
}

/// A unit quaternion exactly as recorded (`[x, y, z, w]`), not renormalised (resim needs the
/// very bits the node used); `None` unless finite and of unit norm to 1e-6.
pub fn unit_quaternion_exact([x, y, z, w]: [f64; 4]) -> Option<UnitQuaternion<f64>> {
    let q = Quaternion::new(w, x, y, z);
    ((q.norm() - 1.0).abs() < 1e-6).then(|| UnitQuaternion::new_unchecked(q))
}

impl ArmDeltaRecord {
    /// The command, `None` if it is not finite or `dq` is not a unit quaternion.
    pub fn to_delta(&self) -> Option<ArmDelta> {
        let d = ArmDelta {
            delta_position_m: Vector3::from(self.dp_m),
            delta_orientation: unit_quaternion_exact(self.dq)?,
            delta_gripper_rad: self.dg_rad,
        };
        d.is_finite().then_some(d)
    }
}

fn arms_of(d: &BimanualDelta) -> [ArmDeltaRecord; ARM_COUNT] {
    std::array::from_fn(|a| ArmDeltaRecord::from(&d.arms[a]))
}

/// Both arms' records back to a command.
pub fn delta_of(arms: &[ArmDeltaRecord; ARM_COUNT]) -> Option<BimanualDelta> {
    let mut d = BimanualDelta::zero();
    for (slot, a) in d.arms.iter_mut().zip(arms) {
        *slot = a.to_delta()?;
    }
    Some(d)
}

fn is_zero(v: &u64) -> bool {
    *v == 0
}

/// A surgeon command as sent or received (`recv_ns` on the receiver only).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CommandRecord {
    /// The console stream (wire v2); absent, and 0, in recordings made before it.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub stream_id: u64,
    pub seq: u64,
    pub sent_ns: u64,
    pub flags: u8,
    pub arms: [ArmDeltaRecord; ARM_COUNT],
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recv_ns: Option<u64>,
}

impl CommandRecord {
    pub fn new(c: &SurgeonCommand, recv_ns: Option<u64>) -> Self {
        Self {
            stream_id: c.stream_id,
            seq: c.seq,
            sent_ns: c.sent_ns,
            flags: c.flags,
            arms: arms_of(&c.delta),
            recv_ns,
        }
    }

    /// The deltas of a recording from elsewhere: each `dq` renormalised if its norm is
    /// within (0.5, ∞); `None` if a value is not finite or a `dq` is degenerate.
    pub fn delta_renormalised(&self) -> Option<BimanualDelta> {
        let mut d = BimanualDelta::zero();
        for (slot, a) in d.arms.iter_mut().zip(&self.arms) {
            let [x, y, z, w] = a.dq;
            let q = Quaternion::new(w, x, y, z);
            if !(q.norm() > 0.5 && q.norm().is_finite()) {
                return None;
            }
            *slot = ArmDelta {
                delta_position_m: Vector3::from(a.dp_m),
                delta_orientation: UnitQuaternion::from_quaternion(q),
                delta_gripper_rad: a.dg_rad,
            };
        }
        d.is_finite().then_some(d)
    }

    /// The command of session `session_id`, `None` if its deltas are not valid.
    pub fn to_command(&self, session_id: u32) -> Option<SurgeonCommand> {
        Some(SurgeonCommand {
            session_id,
            stream_id: self.stream_id,
            seq: self.seq,
            sent_ns: self.sent_ns,
            flags: self.flags,
            delta: delta_of(&self.arms)?,
        })
    }
}

/// What one control iteration executed: `mode`, `source` (surgeon | predicted | planner),
/// `head_seq` and the per-arm deltas.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ExecutedRecord {
    pub mode: Cow<'static, str>,
    pub source: Cow<'static, str>,
    pub head_seq: Option<u64>,
    pub arms: [ArmDeltaRecord; ARM_COUNT],
}

impl ExecutedRecord {
    /// Allocation-free for the 1 kHz loop: the names are the static ones.
    pub fn new(mode: &'static str, source: &'static str, head_seq: Option<u64>, delta: &BimanualDelta) -> Self {
        Self { mode: Cow::Borrowed(mode), source: Cow::Borrowed(source), head_seq, arms: arms_of(delta) }
    }
}

/// A mode transition. `event_seq` is the patient's numbering of its events.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModeEventRecord {
    pub event_seq: u32,
    pub time_ns: u64,
    pub from: String,
    pub to: String,
    pub reason: String,
    pub head_seq: Option<u64>,
}

impl From<&ModeEvent> for ModeEventRecord {
    /// A mode event as received on `teleop/<s>/patient/mode` (console, live view).
    fn from(e: &ModeEvent) -> Self {
        Self {
            event_seq: e.event_seq,
            time_ns: e.time_ns,
            from: e.from.name().into(),
            to: e.to.name().into(),
            reason: format!("{:?}", e.reason),
            head_seq: Some(e.head_seq),
        }
    }
}

/// A pose as resim needs it: `p_m`, `q` [x, y, z, w], `g_rad`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PoseRecord {
    pub p_m: [f64; 3],
    pub q: [f64; 4],
    pub g_rad: f64,
}

impl From<&ArmPose> for PoseRecord {
    fn from(p: &ArmPose) -> Self {
        let q = p.orientation.quaternion();
        Self { p_m: [p.position_m.x, p.position_m.y, p.position_m.z], q: [q.i, q.j, q.k, q.w], g_rad: p.gripper_rad }
    }
}

impl PoseRecord {
    pub fn to_pose(&self) -> Option<ArmPose> {
        Some(ArmPose {
            position_m: Vector3::from(self.p_m),
            orientation: unit_quaternion_exact(self.q)?,
            gripper_rad: self.g_rad,
        })
    }
}

/// A predicted horizon (`patient_core::horizon::Horizon`): both arms' poses in the task
/// frame, one every `frame_period_ns`, the first after command `end_seq`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HorizonRecord {
    pub end_seq: u64,
    pub frame_period_ns: u64,
    pub command_period_ns: u64,
    pub poses: Vec<[PoseRecord; ARM_COUNT]>,
}

/// One arm's recognized MP: its label (`MotionPrimitive::label`) and confidence.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RecognizedArmRecord {
    pub mp: String,
    pub confidence: f32,
}

/// The live recognizer's output for the window ending at `window_end_ns` (the patient's
/// clock), PSM1 first.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RecognizedMpRecord {
    pub window_end_ns: u64,
    pub arms: Vec<RecognizedArmRecord>,
}

/// The control loop's start time.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LoopStartRecord {
    pub start_ns: u64,
}

/// A surgeon reset request.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ResetRecord {
    pub request_id: u64,
    pub time_ns: u64,
    /// An abort of the autonomy rather than a reset (absent before aborts existed).
    #[serde(default)]
    pub abort: bool,
}

/// One arm in the patient's 100 Hz state.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ArmStateRecord {
    pub reference_m: [f64; 3],
    pub measured_m: [f64; 3],
    pub gripper_rad: f64,
    pub joints: Vec<f64>,
}

/// The patient's 100 Hz state.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PatientStateRecord {
    pub mode: String,
    pub head_seq: u64,
    pub arms: Vec<ArmStateRecord>,
}

/// One arm's anchor: the reference position the intended path starts from.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct AnchorArm {
    pub position_m: [f64; 3],
}

/// The reference was (re-)anchored: intended(s) = position_m + Σ Δp for seq > base_seq.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AnchorRecord {
    pub base_seq: u64,
    pub arms: Vec<AnchorArm>,
}

/// The network monitor's statistics.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MonitorRecord {
    pub median_ms: f64,
    pub mean_ms: f64,
    pub std_ms: f64,
    pub t_switch_ms: f64,
    pub samples: usize,
    pub mode: String,
}

/// A packet that did not decode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MalformedRecord {
    pub len: usize,
    pub error: String,
}

/// Robot feedback as the console received it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FeedbackRecord {
    pub feedback_seq: u64,
    pub mode: String,
    pub head_seq: u64,
    pub measured_m: Vec<[f64; 3]>,
}

/// The motion primitive of each arm from `seq` on (`null` where unlabelled), PSM1 first.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MotionPrimitiveRecord {
    pub seq: u64,
    pub arms: Vec<Option<String>>,
}

/// A relay verdict: `outcome` deliver | loss | outage; `delay_ns` and `copies` when delivered.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VerdictRecord {
    pub index: u64,
    pub outcome: String,
    pub delay_ns: u64,
    pub copies: u32,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_command_round_trips_bit_for_bit_through_json() {
        let mut d = BimanualDelta::zero();
        d.arms[0].delta_position_m = Vector3::new(1e-5, -2.5e-6, 1.0 / 3.0 * 1e-4);
        d.arms[1].delta_orientation = UnitQuaternion::from_euler_angles(0.1, -0.2, 0.3);
        d.arms[1].delta_gripper_rad = 0.01;
        let c = SurgeonCommand { session_id: 7, stream_id: 99, seq: 42, sent_ns: 9, flags: 1, delta: d };
        let v = serde_json::to_value(CommandRecord::new(&c, Some(5))).unwrap();
        let back: CommandRecord = serde_json::from_value(v).unwrap();
        assert_eq!(back.recv_ns, Some(5));
        let c2 = back.to_command(7).unwrap();
        assert_eq!(c2.delta, c.delta);
        // Not a unit quaternion: refused.
        let mut bad = back.clone();
        bad.arms[0].dq = [0.0, 0.0, 0.0, 2.0];
        assert!(bad.to_command(7).is_none());
    }
}
