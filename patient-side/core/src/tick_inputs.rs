//! Everything one control iteration of the patient takes in, as one value: [`TickInputs`].
//!
//! It is the argument of the patient's tick (`patient_stack::tick::PatientLoop::tick`) and,
//! unchanged, the `/patient/tick` record ([`PATIENT_TICK`]) that resim replays: the live node,
//! resim and the virtual-time harness hand the loop the same type, so what the live loop saw
//! is what a recording holds. Adding an input to the loop is one field here (with its record
//! format, below, when its type is not plain data).
//!
//! The record keeps the JSON shapes of `teleop_topics::records` (`CommandRecord`,
//! `PoseRecord`, `HorizonRecord`, `RecognizedMpRecord`), written and read by the `serde`
//! adapters of this module; every float is written so that it reads back bit for bit. A
//! record whose command or pose is not valid (a non-unit quaternion, a non-finite delta) does
//! not read back: the reader gets the error, never a repaired value.

use serde::{Deserialize, Serialize};
use teleop_protocol::pose::ArmPose;
use teleop_protocol::wire::ARM_COUNT;
use teleop_topics::records::{
    CommandRecord, HorizonRecord, PoseRecord, RecognizedArmRecord, RecognizedMpRecord, Topic,
};
use teleop_topics::schemas;

use crate::context::{ArmActivity, MotionContext};
use crate::controller::ReceivedCommand;
use crate::horizon::Horizon;
use crate::predictor::{PlanJob, PlanOutcome};

/// One control iteration's inputs, for resim: the record of every tick.
pub const PATIENT_TICK: Topic<TickInputs> = Topic::new("/patient/tick", schemas::PATIENT_TICK);

/// Version of the [`PATIENT_TICK`] record's shape, stored in a recording's metadata under
/// [`TICK_FORMAT_KEY`]. 2: the surgeon's requests with their ids (`requests`), every horizon
/// offered (`horizons`), the measured poses read (`measured`). 3: the long-term plan made off
/// the control thread arrives as an input (`plan`, its job id). Recordings without the key
/// hold version 1 (resets and aborts as counts after de-duplication).
pub const TICK_FORMAT_VERSION: u32 = 3;
/// The metadata key of [`TICK_FORMAT_VERSION`].
pub const TICK_FORMAT_KEY: &str = "tick_format";

/// What the surgeon asked of the patient, from the console's reset or abort key.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RequestKind {
    /// Leave E-Stop (honoured only there).
    Reset,
    /// Stop the autonomy of Long-Term Recovery (honoured only there).
    Abort,
}

/// One surgeon request as it reached the patient. A console re-sends a request with the same
/// id until it is acknowledged, so the loop lets an id act once per kind.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct SurgeonRequest {
    pub request_id: u32,
    pub kind: RequestKind,
}

/// One control iteration's inputs (module docs).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TickInputs {
    /// The iteration's time, nanoseconds on the loop's clock.
    pub now_ns: u64,
    /// The surgeon packets that arrived since the last iteration, in arrival order.
    #[serde(with = "packets_format")]
    pub packets: Vec<ReceivedCommand>,
    /// The surgeon's resets and aborts that arrived since the last iteration, repeats
    /// included (the loop drops a repeated id, and counts it).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub requests: Vec<SurgeonRequest>,
    /// The recognizer's newest output, if a new one came, offered to the controller's
    /// `MotionContext` slot before the step.
    #[serde(default, skip_serializing_if = "Option::is_none", with = "context_format")]
    pub motion_context: Option<MotionContext>,
    /// The learned predictor's horizons that came since the last iteration, in order,
    /// offered to the short-term predictor before the step.
    #[serde(default, skip_serializing_if = "Vec::is_empty", with = "horizons_format")]
    pub horizons: Vec<Horizon>,
    /// The arms' measured poses (base frames), read by the tick only when it needs them (to
    /// re-anchor after a reset, to judge the safe state when Long-Term Recovery ends). A tick
    /// given them uses these instead of reading the robot: that is how resim reads what the
    /// live loop read.
    #[serde(default, skip_serializing_if = "Option::is_none", with = "measured_format")]
    pub measured: Option<[ArmPose; ARM_COUNT]>,
    /// The long-term plan made off the control thread, handed to the controller at this
    /// tick ([`PlanDelivery`]): the record keeps which plan came when, not the plan.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub plan: Option<PlanDelivery>,
}

/// A long-term plan the loop asked for at `T_max` (`PatientLoop::take_plan_job`), to be made
/// off the control thread and handed back as a [`PlanDelivery`] of the same `job_id`.
pub struct PlanRequest {
    /// The controller's number of the request (1 for the session's first plan).
    pub job_id: u64,
    /// The tick that asked for it.
    pub requested_ns: u64,
    pub job: Box<dyn PlanJob>,
}

impl PlanRequest {
    /// Makes the plan here, now (a worker thread, or virtual time), for the tick that will
    /// take it.
    pub fn make(self) -> PlanDelivery {
        PlanDelivery { job_id: self.job_id, outcome: Some(self.job.run()) }
    }
}

/// A long-term plan made off the control thread, as a tick input. The record keeps its
/// `job_id` only: the plan is a pure function of what the loop asked with, so resim makes it
/// again and hands it over at the recorded tick. A delivery read from a record carries no
/// plan until the replay puts one in ([`PlanDelivery::with_outcome`]); cloning one keeps
/// only its id, as the record does.
#[derive(Serialize, Deserialize)]
pub struct PlanDelivery {
    pub job_id: u64,
    #[serde(skip)]
    outcome: Option<PlanOutcome>,
}

impl PlanDelivery {
    /// A delivery of job `job_id` with its plan.
    pub fn with_outcome(job_id: u64, outcome: PlanOutcome) -> Self {
        Self { job_id, outcome: Some(outcome) }
    }

    /// Whether the plan is still in it (not yet taken by a tick, not a bare record).
    pub fn has_outcome(&self) -> bool {
        self.outcome.is_some()
    }

    /// Takes the plan out, leaving the id (the record).
    pub fn take_outcome(&mut self) -> Option<PlanOutcome> {
        self.outcome.take()
    }
}

impl Clone for PlanDelivery {
    fn clone(&self) -> Self {
        Self { job_id: self.job_id, outcome: None }
    }
}

impl PartialEq for PlanDelivery {
    fn eq(&self, other: &Self) -> bool {
        self.job_id == other.job_id
    }
}

impl std::fmt::Debug for PlanDelivery {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PlanDelivery").field("job_id", &self.job_id).field("has_plan", &self.has_outcome()).finish()
    }
}

impl TickInputs {
    /// No inputs at `now_ns`.
    pub fn at(now_ns: u64) -> Self {
        Self { now_ns, ..Self::default() }
    }

    /// Empties every input and sets the time, keeping the allocations.
    pub fn clear(&mut self, now_ns: u64) {
        self.now_ns = now_ns;
        self.packets.clear();
        self.requests.clear();
        self.motion_context = None;
        self.horizons.clear();
        self.measured = None;
        self.plan = None;
    }
}

/// `From` the record formats, shared by the adapters and by other records of the same data
/// (the recognizer's `/patient/recognized_mp`).
impl From<&MotionContext> for RecognizedMpRecord {
    fn from(ctx: &MotionContext) -> Self {
        RecognizedMpRecord {
            window_end_ns: ctx.time_ns,
            arms: ctx
                .arms
                .iter()
                .map(|a| RecognizedArmRecord { mp: a.mp.label().into(), confidence: a.confidence })
                .collect(),
        }
    }
}

impl From<&Horizon> for HorizonRecord {
    fn from(h: &Horizon) -> Self {
        HorizonRecord {
            end_seq: h.end_seq,
            frame_period_ns: h.frame_period_ns,
            command_period_ns: h.command_period_ns,
            poses: h.poses.iter().map(|p| p.each_ref().map(PoseRecord::from)).collect(),
        }
    }
}

/// The motion context a record holds; `None` if an MP label is unknown or an arm is missing.
pub fn motion_context_of(r: &RecognizedMpRecord) -> Option<MotionContext> {
    let arm = |a: usize| {
        let rec = r.arms.get(a)?;
        let mp = teleop_protocol::task::MotionPrimitive::from_label(&rec.mp)?;
        Some(ArmActivity { mp, confidence: rec.confidence })
    };
    Some(MotionContext { time_ns: r.window_end_ns, arms: [arm(0)?, arm(1)?] })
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

/// A packet as the record holds it: its arrival time, its session and the command.
#[derive(Serialize, Deserialize)]
struct PacketRecord {
    recv_ns: u64,
    session_id: u32,
    command: CommandRecord,
}

mod packets_format {
    use super::*;
    use serde::de::Error;

    pub fn serialize<S: serde::Serializer>(packets: &[ReceivedCommand], s: S) -> Result<S::Ok, S::Error> {
        s.collect_seq(packets.iter().map(|p| PacketRecord {
            recv_ns: p.recv_ns,
            session_id: p.command.session_id,
            command: CommandRecord::new(&p.command, None),
        }))
    }

    pub fn deserialize<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Vec<ReceivedCommand>, D::Error> {
        Vec::<PacketRecord>::deserialize(d)?
            .into_iter()
            .map(|p| {
                let command = p.command.to_command(p.session_id).ok_or_else(|| {
                    D::Error::custom(format!(
                        "packet {}: a delta is not finite or not a unit quaternion",
                        p.command.seq
                    ))
                })?;
                Ok(ReceivedCommand { recv_ns: p.recv_ns, command })
            })
            .collect()
    }
}

mod context_format {
    use super::*;
    use serde::de::Error;

    pub fn serialize<S: serde::Serializer>(ctx: &Option<MotionContext>, s: S) -> Result<S::Ok, S::Error> {
        ctx.as_ref().map(RecognizedMpRecord::from).serialize(s)
    }

    pub fn deserialize<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<MotionContext>, D::Error> {
        match Option::<RecognizedMpRecord>::deserialize(d)? {
            None => Ok(None),
            Some(r) => motion_context_of(&r)
                .map(Some)
                .ok_or_else(|| D::Error::custom("motion context: an unknown MP label or a missing arm")),
        }
    }
}

mod horizons_format {
    use super::*;
    use serde::de::Error;

    pub fn serialize<S: serde::Serializer>(horizons: &[Horizon], s: S) -> Result<S::Ok, S::Error> {
        s.collect_seq(horizons.iter().map(HorizonRecord::from))
    }

    pub fn deserialize<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Vec<Horizon>, D::Error> {
        Vec::<HorizonRecord>::deserialize(d)?
            .iter()
            .map(|r| {
                horizon_of(r)
                    .ok_or_else(|| D::Error::custom(format!("horizon after {}: a pose is not valid", r.end_seq)))
            })
            .collect()
    }
}

mod measured_format {
    use super::*;
    use serde::de::Error;

    pub fn serialize<S: serde::Serializer>(m: &Option<[ArmPose; ARM_COUNT]>, s: S) -> Result<S::Ok, S::Error> {
        m.as_ref().map(|m| m.each_ref().map(PoseRecord::from)).serialize(s)
    }

    pub fn deserialize<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<[ArmPose; ARM_COUNT]>, D::Error> {
        match Option::<[PoseRecord; ARM_COUNT]>::deserialize(d)? {
            None => Ok(None),
            Some([a, b]) => match (a.to_pose(), b.to_pose()) {
                (Some(a), Some(b)) => Ok(Some([a, b])),
                _ => Err(D::Error::custom("measured poses: a quaternion is not a unit one")),
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{UnitQuaternion, Vector3};
    use teleop_protocol::pose::BimanualDelta;
    use teleop_protocol::task::MotionPrimitive;

    fn odd_pose(i: usize) -> ArmPose {
        ArmPose {
            position_m: Vector3::new(0.1 / 3.0 * i as f64, -1e-7, std::f64::consts::PI),
            orientation: UnitQuaternion::from_euler_angles(0.3 * i as f64, 0.1, -0.7),
            gripper_rad: 0.2 + i as f64 / 7.0,
        }
    }

    fn every_input() -> TickInputs {
        let mut delta = BimanualDelta::zero();
        delta.arms[0].delta_position_m.x = 1.0 / 3.0 * 1e-4;
        delta.arms[1].delta_orientation = UnitQuaternion::from_euler_angles(1e-4, -2e-5, 1.0 / 7.0 * 1e-3);
        let h = Horizon {
            end_seq: 41,
            frame_period_ns: 33_333_333,
            command_period_ns: 2_000_000,
            poses: (0..4).map(|i| [odd_pose(i), ArmPose::identity()]).collect(),
        };
        let activity = |mp| ArmActivity { mp, confidence: 0.7 };
        TickInputs {
            now_ns: 123_456_789,
            packets: vec![ReceivedCommand::engaged(3, 17, 123_000_000, delta)],
            requests: vec![
                SurgeonRequest { request_id: 9, kind: RequestKind::Reset },
                SurgeonRequest { request_id: 9, kind: RequestKind::Abort },
            ],
            motion_context: Some(MotionContext {
                time_ns: 120_000_000,
                arms: [activity(MotionPrimitive::Idle), activity(MotionPrimitive::ALL[1])],
            }),
            horizons: vec![h.clone(), Horizon { end_seq: 42, ..h }],
            measured: Some([odd_pose(1), odd_pose(2)]),
            plan: Some(PlanDelivery::with_outcome(2, Box::new(17u8))),
        }
    }

    #[test]
    fn every_input_reads_back_from_its_record_bit_for_bit() {
        let inputs = every_input();
        let text = serde_json::to_string(&inputs).unwrap();
        let back: TickInputs = serde_json::from_str(&text).unwrap();
        assert_eq!(back, inputs);
        let plan = back.plan.as_ref().unwrap();
        assert!(plan.job_id == 2 && !plan.has_outcome(), "the record keeps the plan's id, not the plan");
        let empty = TickInputs::at(5);
        let text = serde_json::to_string(&empty).unwrap();
        assert_eq!(text, r#"{"now_ns":5,"packets":[]}"#, "empty inputs are left out of the record");
        assert_eq!(serde_json::from_str::<TickInputs>(&text).unwrap(), empty);
    }

    #[test]
    fn an_invalid_pose_or_command_in_a_record_is_an_error_not_a_repair() {
        let mut v = serde_json::to_value(every_input()).unwrap();
        v["measured"][1]["q"] = serde_json::json!([0.0, 0.0, 0.0, 0.0]);
        assert!(serde_json::from_value::<TickInputs>(v).is_err(), "a zero quaternion is not a pose");
        let mut v = serde_json::to_value(every_input()).unwrap();
        v["horizons"][1]["poses"][0][0]["q"] = serde_json::json!([0.0, 0.0, 2.0, 0.0]);
        assert!(serde_json::from_value::<TickInputs>(v).is_err(), "a non-unit quaternion in a horizon");
        let mut v = serde_json::to_value(every_input()).unwrap();
        v["motion_context"]["arms"][0]["mp"] = serde_json::json!("Juggle(Peg)");
        assert!(serde_json::from_value::<TickInputs>(v).is_err(), "an unknown MP label");
    }

    #[test]
    fn clear_empties_every_input() {
        let mut inputs = every_input();
        inputs.clear(7);
        assert_eq!(inputs, TickInputs::at(7));
    }
}
