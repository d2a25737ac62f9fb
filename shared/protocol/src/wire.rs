//! Wire protocol v2: the messages that cross the network, and their binary codec.
//!
//! v2 adds a stream id to the surgeon command: a console picks a random one per run, so a
//! restarted console (whose numbering starts again) is a new stream the patient can tell
//! from stale packets of the old one. v1 messages still decode (their stream id is 0).
//!
//! Every message is a fixed 8-byte header followed by a payload of a length fixed by the
//! message kind:
//!
//! | offset | size | field                                   |
//! |--------|------|-----------------------------------------|
//! | 0      | 2    | magic `b"TL"`                           |
//! | 2      | 1    | protocol version (`PROTOCOL_VERSION`)   |
//! | 3      | 1    | message kind (`MessageKind`)            |
//! | 4      | 2    | payload length in bytes, little endian  |
//! | 6      | 2    | reserved, must be zero                  |
//! | 8      | n    | payload (little-endian fields)          |
//!
//! Decoding checks the magic, the version, the kind, that the declared payload length is the
//! kind's length *and* equals the bytes present, that every float is finite and every
//! quaternion has unit norm (within [`UNIT_QUATERNION_TOLERANCE`]). Decoding any byte string
//! returns a value or a [`DecodeError`]; it never panics (property-tested).
//!
//! Units: positions and position deltas in metres, gripper angles in radians, times in
//! nanoseconds. Orientation deltas are unit quaternions applied on the left, in the arm's base
//! frame: `orientation_new = delta_orientation * orientation_old`.

use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use thiserror::Error;

use crate::pose::{ArmDelta, ArmPose, BimanualDelta};
use crate::task::MotionPrimitive;

/// First two bytes of every message.
pub const MAGIC: [u8; 2] = *b"TL";
/// The protocol version this build writes.
pub const PROTOCOL_VERSION: u8 = 2;
/// The oldest version this build still decodes.
pub const OLDEST_DECODED_VERSION: u8 = 1;
/// Size of the fixed header.
pub const HEADER_LEN: usize = 8;
/// Largest accepted deviation of `|q|` from 1 for a decoded quaternion.
pub const UNIT_QUATERNION_TOLERANCE: f32 = 1e-3;

/// The longest message of any kind, bytes: a subscriber can refuse a larger payload before
/// copying it.
pub const MAX_MESSAGE_LEN: usize = {
    let kinds = [
        MessageKind::SurgeonCommand,
        MessageKind::RobotFeedback,
        MessageKind::ModeEvent,
        MessageKind::ResetRequest,
        MessageKind::AbortRequest,
    ];
    let mut max = 0;
    let mut i = 0;
    while i < kinds.len() {
        if kinds[i].payload_len() > max {
            max = kinds[i].payload_len();
        }
        i += 1;
    }
    HEADER_LEN + max
};

/// Number of arms every message carries (PSM1 = index 0, PSM2 = index 1).
pub const ARM_COUNT: usize = 2;

/// What a message is, as byte 3 of the header says.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum MessageKind {
    SurgeonCommand = 1,
    RobotFeedback = 2,
    ModeEvent = 3,
    ResetRequest = 4,
    AbortRequest = 5,
}

impl MessageKind {
    fn from_u8(v: u8) -> Option<Self> {
        Some(match v {
            1 => Self::SurgeonCommand,
            2 => Self::RobotFeedback,
            3 => Self::ModeEvent,
            4 => Self::ResetRequest,
            5 => Self::AbortRequest,
            _ => return None,
        })
    }

    /// The exact payload length of this kind in [`PROTOCOL_VERSION`].
    pub const fn payload_len(self) -> usize {
        self.payload_len_in(PROTOCOL_VERSION)
    }

    /// The exact payload length of this kind in `version`.
    pub const fn payload_len_in(self, version: u8) -> usize {
        match self {
            // session u32, seq u64, sent_ns u64, flags u8, pad 3, 2 arms × 8 f32; v2: stream u64
            Self::SurgeonCommand => 4 + 8 + 8 + 1 + 3 + ARM_COUNT * 8 * 4 + if version >= 2 { 8 } else { 0 },
            // session u32, feedback seq u64, robot_time_ns u64, mode u8, mp ×2 u8, pad 1,
            // head seq u64, 2 arms × 8 f32
            Self::RobotFeedback => 4 + 8 + 8 + 4 + 8 + ARM_COUNT * 8 * 4,
            // session u32, event seq u32, time_ns u64, from u8, to u8, reason u8, pad 1, seq u64
            Self::ModeEvent => 4 + 4 + 8 + 4 + 8,
            // session u32, request id u32, time_ns u64 (both)
            Self::ResetRequest | Self::AbortRequest => 4 + 4 + 8,
        }
    }
}

/// Why a byte string is not a valid v1 message.
#[derive(Debug, Error, PartialEq)]
pub enum DecodeError {
    #[error("message too short: {len} bytes, the header alone is {HEADER_LEN}")]
    TooShort { len: usize },
    #[error("bad magic {found:02x?}: not a teleop message")]
    BadMagic { found: [u8; 2] },
    #[error(
        "unsupported protocol version {found} (this build decodes {OLDEST_DECODED_VERSION} to {PROTOCOL_VERSION})"
    )]
    UnsupportedVersion { found: u8 },
    #[error("unknown message kind {found}")]
    UnknownKind { found: u8 },
    #[error("reserved header bytes are not zero")]
    ReservedNotZero,
    #[error("{kind:?} payload must be {expected} bytes, header declares {declared}")]
    WrongDeclaredLength { kind: MessageKind, expected: usize, declared: usize },
    #[error("length mismatch: header declares {declared} payload bytes, {present} present")]
    LengthMismatch { declared: usize, present: usize },
    #[error("field `{field}` is not finite")]
    NonFinite { field: &'static str },
    #[error("field `{field}` is not a unit quaternion (|q| = {norm})")]
    NotUnitQuaternion { field: &'static str, norm: f32 },
    #[error("field `{field}` has invalid value {value}")]
    InvalidEnum { field: &'static str, value: u8 },
    #[error("expected a {expected:?} message, got {found:?}")]
    UnexpectedKind { expected: MessageKind, found: MessageKind },
}

/// Clutch / pedal state bits of a surgeon command.
pub mod flags {
    /// The operator pedal is pressed: the surgeon's motion drives the robot.
    pub const PEDAL_ENGAGED: u8 = 0b0000_0001;
    /// The clutch is pressed: the master moves without moving the robot.
    pub const CLUTCH_PRESSED: u8 = 0b0000_0010;
    /// All bits this version defines.
    pub const KNOWN: u8 = PEDAL_ENGAGED | CLUTCH_PRESSED;

    /// True when the surgeon's motion drives the robot: pedal down, clutch up.
    pub const fn drives_robot(flags: u8) -> bool {
        flags & PEDAL_ENGAGED != 0 && flags & CLUTCH_PRESSED == 0
    }
}

/// One incremental command from the surgeon console, `u_s = (Δp, Δq, Δg)` per arm.
#[derive(Clone, Debug, PartialEq)]
pub struct SurgeonCommand {
    pub session_id: u32,
    /// The console run this command belongs to (random per run; 0 in v1 messages). Sequence
    /// numbers are compared within one stream only.
    pub stream_id: u64,
    pub seq: u64,
    /// Sender's clock (Unix epoch), nanoseconds.
    pub sent_ns: u64,
    /// See [`flags`].
    pub flags: u8,
    pub delta: BimanualDelta,
}

impl SurgeonCommand {
    /// True when the robot should follow this command's motion (pedal down, clutch up).
    pub fn drives_robot(&self) -> bool {
        flags::drives_robot(self.flags)
    }
}

/// The recovery controller's operating mode (the paper's Fig. 3).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
#[repr(u8)]
pub enum Mode {
    Teleoperation = 0,
    ShortTermRecovery = 1,
    LongTermRecovery = 2,
    EStop = 3,
}

impl Mode {
    pub const ALL: [Mode; 4] = [Mode::Teleoperation, Mode::ShortTermRecovery, Mode::LongTermRecovery, Mode::EStop];

    pub fn from_u8(v: u8) -> Option<Self> {
        Some(match v {
            0 => Self::Teleoperation,
            1 => Self::ShortTermRecovery,
            2 => Self::LongTermRecovery,
            3 => Self::EStop,
            _ => return None,
        })
    }

    /// Teleoperation ↔ Short-Term Recovery: frequent under bursty loss, so nodes log it at
    /// debug level and summaries list it apart from the outage chain.
    pub fn is_short_term_excursion(from: Mode, to: Mode) -> bool {
        matches!(
            (from, to),
            (Mode::Teleoperation, Mode::ShortTermRecovery) | (Mode::ShortTermRecovery, Mode::Teleoperation)
        )
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Teleoperation => "teleoperation",
            Self::ShortTermRecovery => "short_term_recovery",
            Self::LongTermRecovery => "long_term_recovery",
            Self::EStop => "e_stop",
        }
    }
}

/// Why the mode changed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[repr(u8)]
pub enum TransitionReason {
    /// No packet before `T_switch` expired.
    SwitchTimerExpired = 0,
    /// A surgeon packet arrived during short-term recovery.
    PacketsResumed = 1,
    /// No packet for `T_max`.
    CommunicationLost = 2,
    /// The long-term planner reached the safe state.
    SafeStateReached = 3,
    /// The surgeon asked for a reset.
    SurgeonReset = 4,
    /// A predictor or planner failed; the controller fell back to a safer behaviour.
    PredictorFault = 5,
    /// The surgeon aborted the autonomy (Long-Term Recovery): E-Stop at once.
    SurgeonAbort = 6,
    /// The node started latched in E-Stop (`controller.start_in_estop`, as after a crash and
    /// a restart): the arm holds until the surgeon resets.
    StartedLatched = 7,
}

impl TransitionReason {
    pub fn from_u8(v: u8) -> Option<Self> {
        Some(match v {
            0 => Self::SwitchTimerExpired,
            1 => Self::PacketsResumed,
            2 => Self::CommunicationLost,
            3 => Self::SafeStateReached,
            4 => Self::SurgeonReset,
            5 => Self::PredictorFault,
            6 => Self::SurgeonAbort,
            7 => Self::StartedLatched,
            _ => return None,
        })
    }
}

/// A mode change, published by the patient side.
#[derive(Clone, Debug, PartialEq)]
pub struct ModeEvent {
    pub session_id: u32,
    /// Counter of mode events in this session (0, 1, 2, …).
    pub event_seq: u32,
    /// Patient-side monotonic time, nanoseconds since the node started.
    pub time_ns: u64,
    pub from: Mode,
    pub to: Mode,
    pub reason: TransitionReason,
    /// Highest surgeon sequence number executed (received or predicted) at the change.
    pub head_seq: u64,
}

/// Robot state, published by the patient side at 100 Hz.
#[derive(Clone, Debug, PartialEq)]
pub struct RobotFeedback {
    pub session_id: u32,
    pub feedback_seq: u64,
    /// Patient-side monotonic time, nanoseconds since the node started.
    pub robot_time_ns: u64,
    pub mode: Mode,
    /// Current motion primitive of each arm, if known.
    pub motion_primitive: [Option<MotionPrimitive>; ARM_COUNT],
    /// Highest surgeon sequence number executed (received or predicted).
    pub head_seq: u64,
    /// Measured tool pose and gripper of each arm, in the arm's base frame.
    pub measured: [ArmPose; ARM_COUNT],
}

/// The surgeon asks the patient side to leave E-Stop.
#[derive(Clone, Debug, PartialEq)]
pub struct ResetRequest {
    pub session_id: u32,
    pub request_id: u32,
    /// Sender's clock (Unix epoch), nanoseconds.
    pub time_ns: u64,
}

/// The surgeon aborts the autonomy: Long-Term Recovery stops its plan and enters E-Stop.
/// The mode event `long_term_recovery → e_stop (SurgeonAbort)` acknowledges it.
#[derive(Clone, Debug, PartialEq)]
pub struct AbortRequest {
    pub session_id: u32,
    pub request_id: u32,
    /// Sender's clock (Unix epoch), nanoseconds.
    pub time_ns: u64,
}

/// Any v1 message.
#[derive(Clone, Debug, PartialEq)]
pub enum Message {
    SurgeonCommand(SurgeonCommand),
    RobotFeedback(RobotFeedback),
    ModeEvent(ModeEvent),
    ResetRequest(ResetRequest),
    AbortRequest(AbortRequest),
}

impl Message {
    pub fn kind(&self) -> MessageKind {
        match self {
            Self::SurgeonCommand(_) => MessageKind::SurgeonCommand,
            Self::RobotFeedback(_) => MessageKind::RobotFeedback,
            Self::ModeEvent(_) => MessageKind::ModeEvent,
            Self::ResetRequest(_) => MessageKind::ResetRequest,
            Self::AbortRequest(_) => MessageKind::AbortRequest,
        }
    }

    /// Encodes into a fresh buffer.
    pub fn encode(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(HEADER_LEN + self.kind().payload_len());
        self.encode_into(&mut out);
        out
    }

    /// Appends the encoding to `out` (no allocation if `out` has the capacity).
    pub fn encode_into(&self, out: &mut Vec<u8>) {
        let kind = self.kind();
        out.extend_from_slice(&MAGIC);
        out.push(PROTOCOL_VERSION);
        out.push(kind as u8);
        out.extend_from_slice(&(kind.payload_len() as u16).to_le_bytes());
        out.extend_from_slice(&[0, 0]);
        let start = out.len();
        let mut w = Writer(out);
        match self {
            Self::SurgeonCommand(c) => {
                w.u32(c.session_id);
                w.u64(c.seq);
                w.u64(c.sent_ns);
                w.u8(c.flags);
                w.bytes(&[0, 0, 0]);
                for arm in &c.delta.arms {
                    w.vec3(&arm.delta_position_m);
                    w.quat(&arm.delta_orientation);
                    w.f32(arm.delta_gripper_rad as f32);
                }
                w.u64(c.stream_id);
            }
            Self::RobotFeedback(f) => {
                w.u32(f.session_id);
                w.u64(f.feedback_seq);
                w.u64(f.robot_time_ns);
                w.u8(f.mode as u8);
                for mp in &f.motion_primitive {
                    w.u8(mp.map_or(MotionPrimitive::UNKNOWN_CODE, |m| m.code()));
                }
                w.u8(0);
                w.u64(f.head_seq);
                for arm in &f.measured {
                    w.vec3(&arm.position_m);
                    w.quat(&arm.orientation);
                    w.f32(arm.gripper_rad as f32);
                }
            }
            Self::ModeEvent(e) => {
                w.u32(e.session_id);
                w.u32(e.event_seq);
                w.u64(e.time_ns);
                w.u8(e.from as u8);
                w.u8(e.to as u8);
                w.u8(e.reason as u8);
                w.u8(0);
                w.u64(e.head_seq);
            }
            Self::ResetRequest(r) => {
                w.u32(r.session_id);
                w.u32(r.request_id);
                w.u64(r.time_ns);
            }
            Self::AbortRequest(r) => {
                w.u32(r.session_id);
                w.u32(r.request_id);
                w.u64(r.time_ns);
            }
        }
        debug_assert_eq!(out.len() - start, kind.payload_len());
    }

    /// Decodes one message. Never panics.
    pub fn decode(bytes: &[u8]) -> Result<Message, DecodeError> {
        if bytes.len() < HEADER_LEN {
            return Err(DecodeError::TooShort { len: bytes.len() });
        }
        if bytes[0..2] != MAGIC {
            return Err(DecodeError::BadMagic { found: [bytes[0], bytes[1]] });
        }
        let version = bytes[2];
        if !(OLDEST_DECODED_VERSION..=PROTOCOL_VERSION).contains(&version) {
            return Err(DecodeError::UnsupportedVersion { found: version });
        }
        let kind = MessageKind::from_u8(bytes[3]).ok_or(DecodeError::UnknownKind { found: bytes[3] })?;
        let declared = u16::from_le_bytes([bytes[4], bytes[5]]) as usize;
        if bytes[6] != 0 || bytes[7] != 0 {
            return Err(DecodeError::ReservedNotZero);
        }
        let expected = kind.payload_len_in(version);
        if declared != expected {
            return Err(DecodeError::WrongDeclaredLength { kind, expected, declared });
        }
        let payload = &bytes[HEADER_LEN..];
        if payload.len() != declared {
            return Err(DecodeError::LengthMismatch { declared, present: payload.len() });
        }
        // From here on the payload has exactly the kind's length, so the reader cannot run
        // out; it still returns errors rather than panicking if that invariant ever breaks.
        let mut r = Reader { buf: payload, pos: 0 };
        Ok(match kind {
            MessageKind::SurgeonCommand => {
                let session_id = r.u32()?;
                let seq = r.u64()?;
                let sent_ns = r.u64()?;
                let flags = r.u8()?;
                r.skip(3)?;
                let mut arms = [ArmDelta::zero(); ARM_COUNT];
                for arm in &mut arms {
                    arm.delta_position_m = r.vec3("delta_position_m")?;
                    arm.delta_orientation = r.unit_quat("delta_orientation")?;
                    arm.delta_gripper_rad = r.finite_f32("delta_gripper_rad")? as f64;
                }
                let stream_id = if version >= 2 { r.u64()? } else { 0 };
                Message::SurgeonCommand(SurgeonCommand {
                    session_id,
                    stream_id,
                    seq,
                    sent_ns,
                    flags,
                    delta: BimanualDelta { arms },
                })
            }
            MessageKind::RobotFeedback => {
                let session_id = r.u32()?;
                let feedback_seq = r.u64()?;
                let robot_time_ns = r.u64()?;
                let mode_raw = r.u8()?;
                let mode =
                    Mode::from_u8(mode_raw).ok_or(DecodeError::InvalidEnum { field: "mode", value: mode_raw })?;
                let mut motion_primitive = [None; ARM_COUNT];
                for mp in &mut motion_primitive {
                    let code = r.u8()?;
                    *mp = if code == MotionPrimitive::UNKNOWN_CODE {
                        None
                    } else {
                        Some(
                            MotionPrimitive::from_code(code)
                                .ok_or(DecodeError::InvalidEnum { field: "motion_primitive", value: code })?,
                        )
                    };
                }
                r.skip(1)?;
                let head_seq = r.u64()?;
                let mut measured = [ArmPose::identity(); ARM_COUNT];
                for arm in &mut measured {
                    arm.position_m = r.vec3("position_m")?;
                    arm.orientation = r.unit_quat("orientation")?;
                    arm.gripper_rad = r.finite_f32("gripper_rad")? as f64;
                }
                Message::RobotFeedback(RobotFeedback {
                    session_id,
                    feedback_seq,
                    robot_time_ns,
                    mode,
                    motion_primitive,
                    head_seq,
                    measured,
                })
            }
            MessageKind::ModeEvent => {
                let session_id = r.u32()?;
                let event_seq = r.u32()?;
                let time_ns = r.u64()?;
                let from_raw = r.u8()?;
                let to_raw = r.u8()?;
                let reason_raw = r.u8()?;
                r.skip(1)?;
                let head_seq = r.u64()?;
                Message::ModeEvent(ModeEvent {
                    session_id,
                    event_seq,
                    time_ns,
                    from: Mode::from_u8(from_raw).ok_or(DecodeError::InvalidEnum { field: "from", value: from_raw })?,
                    to: Mode::from_u8(to_raw).ok_or(DecodeError::InvalidEnum { field: "to", value: to_raw })?,
                    reason: TransitionReason::from_u8(reason_raw)
                        .ok_or(DecodeError::InvalidEnum { field: "reason", value: reason_raw })?,
                    head_seq,
                })
            }
            MessageKind::ResetRequest => {
                Message::ResetRequest(ResetRequest { session_id: r.u32()?, request_id: r.u32()?, time_ns: r.u64()? })
            }
            MessageKind::AbortRequest => {
                Message::AbortRequest(AbortRequest { session_id: r.u32()?, request_id: r.u32()?, time_ns: r.u64()? })
            }
        })
    }

    /// Decodes a message that must be of `expected` kind.
    pub fn decode_kind(bytes: &[u8], expected: MessageKind) -> Result<Message, DecodeError> {
        let m = Self::decode(bytes)?;
        if m.kind() != expected {
            return Err(DecodeError::UnexpectedKind { expected, found: m.kind() });
        }
        Ok(m)
    }
}

struct Writer<'a>(&'a mut Vec<u8>);

impl Writer<'_> {
    fn u8(&mut self, v: u8) {
        self.0.push(v);
    }
    fn bytes(&mut self, v: &[u8]) {
        self.0.extend_from_slice(v);
    }
    fn u32(&mut self, v: u32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn u64(&mut self, v: u64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn f32(&mut self, v: f32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn vec3(&mut self, v: &Vector3<f64>) {
        for c in v.iter() {
            self.f32(*c as f32);
        }
    }
    fn quat(&mut self, q: &UnitQuaternion<f64>) {
        // x, y, z, w: the order of the COMPASS files and of Foxglove's schemas.
        let q = q.quaternion();
        for c in [q.i, q.j, q.k, q.w] {
            self.f32(c as f32);
        }
    }
}

struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl Reader<'_> {
    fn take<const N: usize>(&mut self) -> Result<[u8; N], DecodeError> {
        let end = self.pos.checked_add(N).ok_or(DecodeError::TooShort { len: self.buf.len() })?;
        let slice = self
            .buf
            .get(self.pos..end)
            .ok_or(DecodeError::LengthMismatch { declared: end, present: self.buf.len() })?;
        self.pos = end;
        let mut out = [0u8; N];
        out.copy_from_slice(slice);
        Ok(out)
    }
    fn skip(&mut self, n: usize) -> Result<(), DecodeError> {
        let end = self.pos.saturating_add(n);
        if end > self.buf.len() {
            return Err(DecodeError::LengthMismatch { declared: end, present: self.buf.len() });
        }
        self.pos = end;
        Ok(())
    }
    fn u8(&mut self) -> Result<u8, DecodeError> {
        Ok(self.take::<1>()?[0])
    }
    fn u32(&mut self) -> Result<u32, DecodeError> {
        Ok(u32::from_le_bytes(self.take()?))
    }
    fn u64(&mut self) -> Result<u64, DecodeError> {
        Ok(u64::from_le_bytes(self.take()?))
    }
    fn finite_f32(&mut self, field: &'static str) -> Result<f32, DecodeError> {
        let v = f32::from_le_bytes(self.take()?);
        if v.is_finite() {
            Ok(v)
        } else {
            Err(DecodeError::NonFinite { field })
        }
    }
    fn vec3(&mut self, field: &'static str) -> Result<Vector3<f64>, DecodeError> {
        Ok(Vector3::new(self.finite_f32(field)? as f64, self.finite_f32(field)? as f64, self.finite_f32(field)? as f64))
    }
    fn unit_quat(&mut self, field: &'static str) -> Result<UnitQuaternion<f64>, DecodeError> {
        let x = self.finite_f32(field)?;
        let y = self.finite_f32(field)?;
        let z = self.finite_f32(field)?;
        let w = self.finite_f32(field)?;
        let norm = (x * x + y * y + z * z + w * w).sqrt();
        if !norm.is_finite() || (norm - 1.0).abs() > UNIT_QUATERNION_TOLERANCE {
            return Err(DecodeError::NotUnitQuaternion { field, norm });
        }
        // Renormalise in f64 so that f32 rounding does not accumulate on the receiver.
        Ok(UnitQuaternion::from_quaternion(Quaternion::new(w as f64, x as f64, y as f64, z as f64)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn sample_command() -> Message {
        let mut delta = BimanualDelta::zero();
        delta.arms[0].delta_position_m = Vector3::new(1e-4, -2e-4, 3e-5);
        delta.arms[0].delta_orientation = UnitQuaternion::from_euler_angles(0.001, -0.002, 0.0005);
        delta.arms[0].delta_gripper_rad = 0.01;
        delta.arms[1].delta_position_m = Vector3::new(-5e-5, 0.0, 1e-4);
        Message::SurgeonCommand(SurgeonCommand {
            session_id: 7,
            stream_id: 0x5eed_1234_abcd_0001,
            seq: 123_456,
            sent_ns: 1_700_000_000_123_456_789,
            flags: flags::PEDAL_ENGAGED,
            delta,
        })
    }

    fn samples() -> Vec<Message> {
        let pose = ArmPose {
            position_m: Vector3::new(0.01, -0.02, -0.1),
            orientation: UnitQuaternion::from_euler_angles(0.3, 0.2, -0.1),
            gripper_rad: 0.5,
        };
        vec![
            sample_command(),
            Message::RobotFeedback(RobotFeedback {
                session_id: 7,
                feedback_seq: 9,
                robot_time_ns: 123,
                mode: Mode::ShortTermRecovery,
                motion_primitive: [Some(MotionPrimitive::GraspGrasperPeg), None],
                head_seq: 55,
                measured: [pose, ArmPose::identity()],
            }),
            Message::ModeEvent(ModeEvent {
                session_id: 7,
                event_seq: 3,
                time_ns: 99,
                from: Mode::LongTermRecovery,
                to: Mode::EStop,
                reason: TransitionReason::SafeStateReached,
                head_seq: 1000,
            }),
            Message::AbortRequest(AbortRequest { session_id: 7, request_id: 3, time_ns: 6 }),
            Message::ResetRequest(ResetRequest { session_id: 7, request_id: 2, time_ns: 5 }),
        ]
    }

    fn assert_close(a: &Message, b: &Message) {
        // f32 on the wire: compare re-encodings, which are exact after one round trip.
        assert_eq!(a.encode(), b.encode());
    }

    /// A v1 command (no stream id) still decodes, as stream 0.
    #[test]
    fn a_version_1_command_still_decodes() {
        let v2 = sample_command().encode();
        let mut v1 = v2[..v2.len() - 8].to_vec();
        v1[2] = 1;
        v1[4..6].copy_from_slice(&((v2.len() - 8 - HEADER_LEN) as u16).to_le_bytes());
        let Ok(Message::SurgeonCommand(c)) = Message::decode(&v1) else { panic!("v1 does not decode") };
        let Message::SurgeonCommand(orig) = sample_command() else { unreachable!() };
        assert_eq!(c.stream_id, 0);
        assert_eq!((c.seq, c.session_id, c.sent_ns), (orig.seq, orig.session_id, orig.sent_ns));
        // A v1 header with a v2 length, and an unknown version, are refused.
        let mut bad = v2.clone();
        bad[2] = 1;
        assert!(matches!(Message::decode(&bad), Err(DecodeError::WrongDeclaredLength { .. })));
        bad[2] = 3;
        assert!(matches!(Message::decode(&bad), Err(DecodeError::UnsupportedVersion { found: 3 })));
        let Ok(Message::SurgeonCommand(c2)) = Message::decode(&v2) else { panic!() };
        assert_eq!(c2.stream_id, orig.stream_id);
    }

    #[test]
    fn the_longest_message_is_max_message_len() {
        assert_eq!(samples().iter().map(|m| m.encode().len()).max(), Some(MAX_MESSAGE_LEN));
    }

    #[test]
    fn round_trip_every_kind() {
        for m in samples() {
            let bytes = m.encode();
            assert_eq!(bytes.len(), HEADER_LEN + m.kind().payload_len());
            assert!(bytes.len() <= MAX_MESSAGE_LEN);
            let back = Message::decode(&bytes).expect("valid message decodes");
            assert_eq!(back.kind(), m.kind());
            assert_close(&m, &back);
            // A second round trip is bit-exact.
            assert_eq!(Message::decode(&back.encode()).unwrap(), back);
        }
    }

    #[test]
    fn command_values_survive_round_trip() {
        let m = sample_command();
        let Message::SurgeonCommand(back) = Message::decode(&m.encode()).unwrap() else { panic!("wrong kind") };
        let Message::SurgeonCommand(orig) = m else { unreachable!() };
        assert_eq!(back.seq, orig.seq);
        assert_eq!(back.sent_ns, orig.sent_ns);
        assert!((back.delta.arms[0].delta_position_m - orig.delta.arms[0].delta_position_m).norm() < 1e-9);
        assert!(back.delta.arms[0].delta_orientation.angle_to(&orig.delta.arms[0].delta_orientation) < 1e-6);
        assert!(back.drives_robot());
    }

    #[test]
    fn every_truncation_is_an_error() {
        for m in samples() {
            let bytes = m.encode();
            for len in 0..bytes.len() {
                assert!(Message::decode(&bytes[..len]).is_err(), "truncated to {len} decoded");
            }
            let mut longer = bytes.clone();
            longer.push(0);
            assert!(matches!(Message::decode(&longer), Err(DecodeError::LengthMismatch { .. })));
        }
    }

    #[test]
    fn every_bit_flip_decodes_or_errors_without_panic() {
        for m in samples() {
            let bytes = m.encode();
            let mut errors = 0;
            for i in 0..bytes.len() * 8 {
                let mut b = bytes.clone();
                b[i / 8] ^= 1 << (i % 8);
                if Message::decode(&b).is_err() {
                    errors += 1;
                }
            }
            // Every header flip must be caught (magic, version, kind, length, reserved).
            for i in 0..HEADER_LEN * 8 {
                let mut b = bytes.clone();
                b[i / 8] ^= 1 << (i % 8);
                let r = Message::decode(&b);
                assert!(
                    r.is_err() || r.as_ref().map(|x| x.kind()) != Ok(m.kind()),
                    "header bit {i} flip accepted as the same kind"
                );
            }
            assert!(errors >= HEADER_LEN * 8 - 8, "too few errors: {errors}");
        }
    }

    #[test]
    fn nan_and_non_unit_quaternion_are_rejected() {
        let mut bytes = sample_command().encode();
        // First arm's Δp.x sits after session(4) seq(8) sent(8) flags(1) pad(3) = 24.
        bytes[HEADER_LEN + 24..HEADER_LEN + 28].copy_from_slice(&f32::NAN.to_le_bytes());
        assert_eq!(Message::decode(&bytes), Err(DecodeError::NonFinite { field: "delta_position_m" }));
        let mut bytes = sample_command().encode();
        // First arm's quaternion w at 24 + 12 + 12.
        bytes[HEADER_LEN + 48..HEADER_LEN + 52].copy_from_slice(&3.0f32.to_le_bytes());
        assert!(matches!(Message::decode(&bytes), Err(DecodeError::NotUnitQuaternion { .. })));
    }

    #[test]
    fn decode_kind_rejects_other_kinds() {
        let reset = samples().pop().unwrap().encode();
        assert!(matches!(
            Message::decode_kind(&reset, MessageKind::SurgeonCommand),
            Err(DecodeError::UnexpectedKind { .. })
        ));
    }

    proptest! {
        #[test]
        fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..200)) {
            let _ = Message::decode(&bytes);
        }

        #[test]
        fn valid_header_random_payload_never_panics(kind in 1u8..=4, payload in proptest::collection::vec(any::<u8>(), 0..120)) {
            let mut b = vec![b'T', b'L', PROTOCOL_VERSION, kind];
            b.extend_from_slice(&(payload.len() as u16).to_le_bytes());
            b.extend_from_slice(&[0, 0]);
            b.extend_from_slice(&payload);
            let _ = Message::decode(&b);
        }
    }
}
