//! `patient-side resim`: the determinism gate. A live session's recording holds every
//! control iteration's inputs (`/patient/tick`: the time, the packets it consumed, the resets
//! it was asked for, the measured poses it re-anchored at). Resim feeds them, in order,
//! through the same [`PatientLoop::tick`] in virtual time and compares what comes out with
//! what the live node recorded: every executed command and every mode transition, bit for
//! bit.
//!
//! The records' JSON is written and read here, next to the comparison, so the writer and the
//! reader cannot drift apart.

use std::path::Path;

use anyhow::{anyhow, Context, Result};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use patient_core::controller::{CommandOrigin, ModeTransition, ReceivedCommand};
use patient_robot::arm::SimulatedArm;
use patient_stack::config::PatientConfig;
use patient_stack::frames::mode_event_json;
use patient_stack::tick::PatientLoop;
use serde::Serialize;
use serde_json::{json, Value};
use teleop_protocol::pose::{ArmDelta, ArmPose, BimanualDelta};
use teleop_protocol::wire::{Mode, SurgeonCommand, ARM_COUNT};
use teleop_record::{arm_delta_json, command_json, read_recording, RecordedMessage};

/// Topic of the per-iteration inputs (schema `teleop.PatientTick`).
pub const TICK_TOPIC: &str = "/patient/tick";
/// Topic of the executed commands (schema `teleop.ExecutedCommand`).
pub const EXECUTED_TOPIC: &str = "/patient/command_executed";
/// Topic of the mode transitions (schema `teleop.ModeEvent`).
pub const MODE_EVENT_TOPIC: &str = "/patient/mode_event";
/// Topic of the control loop's start time (`{"start_ns": …}`, schema `teleop.Stats`).
pub const LOOP_START_TOPIC: &str = "/patient/loop_start";

/// `/patient/tick`: one iteration's inputs.
pub fn tick_json(
    now_ns: u64,
    packets: &[ReceivedCommand],
    resets: u32,
    reanchored_at: Option<&[ArmPose; ARM_COUNT]>,
) -> Value {
    let packets: Vec<Value> = packets
        .iter()
        .map(|p| json!({"recv_ns": p.recv_ns, "session_id": p.command.session_id, "command": command_json(&p.command, None)}))
        .collect();
    let reanchored_at = reanchored_at.map(|m| m.iter().map(pose_json).collect::<Vec<_>>());
    json!({"now_ns": now_ns, "packets": packets, "resets": resets, "reanchored_at": reanchored_at})
}

/// `/patient/command_executed`: what one iteration executed.
pub fn executed_json(mode: Mode, origin: CommandOrigin, head_seq: Option<u64>, delta: &BimanualDelta) -> Value {
    let arms: Vec<Value> = delta.arms.iter().map(arm_delta_json).collect();
    json!({"mode": mode.name(), "source": origin, "head_seq": head_seq, "arms": arms})
}

fn pose_json(p: &ArmPose) -> Value {
    let q = p.orientation.quaternion();
    json!({"p_m": [p.position_m.x, p.position_m.y, p.position_m.z], "q": [q.i, q.j, q.k, q.w], "g_rad": p.gripper_rad})
}

fn f64s<const N: usize>(v: &Value) -> Option<[f64; N]> {
    let a = v.as_array()?;
    if a.len() != N {
        return None;
    }
    let mut out = [0.0; N];
    for (o, x) in out.iter_mut().zip(a) {
        *o = x.as_f64()?;
    }
    Some(out)
}

/// A unit quaternion exactly as recorded (`[x, y, z, w]`), not renormalised: resim needs the
/// very bits the live node used.
fn quat(v: &Value) -> Option<UnitQuaternion<f64>> {
    let [x, y, z, w] = f64s::<4>(v)?;
    Some(UnitQuaternion::new_unchecked(Quaternion::new(w, x, y, z)))
}

fn parse_arm_delta(v: &Value) -> Option<ArmDelta> {
    Some(ArmDelta {
        delta_position_m: Vector3::from(f64s::<3>(v.get("dp_m")?)?),
        delta_orientation: quat(v.get("dq")?)?,
        delta_gripper_rad: v.get("dg_rad")?.as_f64()?,
    })
}

fn parse_delta(arms: &Value) -> Option<BimanualDelta> {
    let arms = arms.as_array()?;
    if arms.len() != ARM_COUNT {
        return None;
    }
    let mut d = BimanualDelta::zero();
    for (slot, a) in d.arms.iter_mut().zip(arms) {
        *slot = parse_arm_delta(a)?;
    }
    Some(d)
}

fn parse_pose(v: &Value) -> Option<ArmPose> {
    Some(ArmPose {
        position_m: Vector3::from(f64s::<3>(v.get("p_m")?)?),
        orientation: quat(v.get("q")?)?,
        gripper_rad: v.get("g_rad")?.as_f64()?,
    })
}

fn parse_packet(v: &Value) -> Option<ReceivedCommand> {
    let c = v.get("command")?;
    Some(ReceivedCommand {
        recv_ns: v.get("recv_ns")?.as_u64()?,
        command: SurgeonCommand {
            session_id: u32::try_from(v.get("session_id")?.as_u64()?).ok()?,
            seq: c.get("seq")?.as_u64()?,
            sent_ns: c.get("sent_ns")?.as_u64()?,
            flags: u8::try_from(c.get("flags")?.as_u64()?).ok()?,
            delta: parse_delta(c.get("arms")?)?,
        },
    })
}

/// One recorded iteration's inputs.
struct TickInput {
    now_ns: u64,
    packets: Vec<ReceivedCommand>,
    resets: u32,
    reanchored_at: Option<[ArmPose; ARM_COUNT]>,
}

fn parse_tick(v: &Value) -> Option<TickInput> {
    let packets = v.get("packets")?.as_array()?.iter().map(parse_packet).collect::<Option<Vec<_>>>()?;
    let reanchored_at = match v.get("reanchored_at") {
        None | Some(Value::Null) => None,
        Some(m) => {
            let m = m.as_array()?;
            if m.len() != ARM_COUNT {
                return None;
            }
            Some([parse_pose(&m[0])?, parse_pose(&m[1])?])
        }
    };
    Some(TickInput {
        now_ns: v.get("now_ns")?.as_u64()?,
        packets,
        resets: u32::try_from(v.get("resets")?.as_u64()?).ok()?,
        reanchored_at,
    })
}

/// One output of the loop, in the form the live node recorded it.
#[derive(Clone, Debug, PartialEq)]
enum Output {
    Executed { time_ns: u64, record: Value },
    Transition { time_ns: u64, record: Value },
}

/// A transition as the live node records it (`frames::mode_event_json`), without the node's
/// `event_seq` numbering.
fn transition_record(t: &ModeTransition) -> Value {
    let mut v = mode_event_json(t, 0);
    if let Some(o) = v.as_object_mut() {
        o.remove("event_seq");
    }
    v
}

/// The recorded outputs, in recording order (log times less the recording's `time_offset_ns`
/// are the loop's `now`). The mode event's `event_seq` is the node's numbering, not the
/// loop's output, and is left out.
fn recorded_outputs(messages: &[RecordedMessage], time_offset_ns: u64) -> Vec<Output> {
    let mut out = Vec::new();
    for m in messages {
        match m.topic.as_str() {
            EXECUTED_TOPIC => out.push(Output::Executed {
                time_ns: m.log_time_ns.saturating_sub(time_offset_ns),
                record: m.value.clone(),
            }),
            MODE_EVENT_TOPIC => {
                let mut v = m.value.clone();
                if let Some(o) = v.as_object_mut() {
                    o.remove("event_seq");
                }
                let time_ns = v.get("time_ns").and_then(Value::as_u64).unwrap_or(0);
                out.push(Output::Transition { time_ns, record: v });
            }
            _ => {}
        }
    }
    out
}

/// What `resim` found.
#[derive(Debug, Serialize)]
pub struct ResimReport {
    pub recording: String,
    /// Every executed command and mode transition was reproduced bit for bit.
    pub identical: bool,
    /// Outputs compared (executed commands and transitions).
    pub compared: u64,
    pub mismatches: u64,
    /// The first difference: index, what was recorded, what resim produced.
    pub first_mismatch: Option<Value>,
    /// Control iterations replayed.
    pub ticks: u64,
    pub executed_commands: u64,
    pub transitions: u64,
    /// Set when the recording was cut (crash); the comparison covers what was recorded.
    pub truncated: Option<String>,
}

/// Replays `path` through the loop its recorded configuration describes.
pub fn resim(path: &Path) -> Result<ResimReport> {
    let rec = read_recording(path).with_context(|| format!("reading {}", path.display()))?;
    let toml = rec
        .metadata
        .get("config_toml")
        .ok_or_else(|| anyhow!("{}: no config_toml in the metadata (not a patient recording?)", path.display()))?;
    let cfg = PatientConfig::parse(toml).context("the recorded configuration")?;
    let session_id: u32 = rec
        .metadata
        .get("session_id")
        .and_then(|s| s.parse().ok())
        .ok_or_else(|| anyhow!("{}: no session_id in the metadata", path.display()))?;
    let start_ns =
        rec.on_topic(LOOP_START_TOPIC).next().and_then(|m| m.value.get("start_ns")?.as_u64()).ok_or_else(|| {
            anyhow!(
                "{}: no {LOOP_START_TOPIC} record: recorded before resim existed, or without --record",
                path.display()
            )
        })?;
    let home = SimulatedArm::new(cfg.robot.clone()).measured();
    let mut patient = PatientLoop::new(&cfg, session_id, [home; ARM_COUNT]);
    patient.start(start_ns);

    let mut produced = Vec::new();
    let mut ticks = 0u64;
    let mut missing_measured = 0u64;
    for (i, m) in rec.on_topic(TICK_TOPIC).enumerate() {
        let mut input =
            parse_tick(&m.value).ok_or_else(|| anyhow!("{}: tick record {i} is malformed", path.display()))?;
        for _ in 0..input.resets {
            patient.request_reset();
        }
        let recorded_measured = input.reanchored_at;
        let out = patient.tick(input.now_ns, &mut input.packets, || {
            recorded_measured.unwrap_or_else(|| {
                missing_measured += 1;
                [home; ARM_COUNT]
            })
        });
        ticks += 1;
        let s = &out.step;
        // In the order the live node records them: a tick's transitions, then its command.
        for t in &s.transitions {
            produced.push(Output::Transition { time_ns: t.time_ns, record: transition_record(t) });
        }
        if s.origin != CommandOrigin::Hold {
            produced.push(Output::Executed {
                time_ns: input.now_ns,
                record: executed_json(s.mode, s.origin, s.head_seq, &s.delta),
            });
        }
    }
    if missing_measured > 0 {
        tracing::warn!(missing_measured, "resim re-anchored where the live node did not");
    }
    let time_offset_ns = rec.metadata.get("time_offset_ns").and_then(|s| s.parse().ok()).unwrap_or(0);
    Ok(compare(path, recorded_outputs(&rec.messages, time_offset_ns), produced, ticks, rec.truncated))
}

fn compare(
    path: &Path,
    recorded: Vec<Output>,
    produced: Vec<Output>,
    ticks: u64,
    truncated: Option<String>,
) -> ResimReport {
    let describe = |o: Option<&Output>| match o {
        Some(Output::Executed { time_ns, record }) => json!({"executed": record, "time_ns": time_ns}),
        Some(Output::Transition { time_ns, record }) => json!({"transition": record, "time_ns": time_ns}),
        None => Value::Null,
    };
    let n = recorded.len().max(produced.len());
    let mut mismatches = 0u64;
    let mut first = None;
    for i in 0..n {
        let (r, p) = (recorded.get(i), produced.get(i));
        if r != p {
            mismatches += 1;
            first.get_or_insert_with(|| json!({"index": i, "recorded": describe(r), "resim": describe(p)}));
        }
    }
    let count =
        |v: &[Output], exec: bool| v.iter().filter(|o| matches!(o, Output::Executed { .. }) == exec).count() as u64;
    ResimReport {
        recording: path.display().to_string(),
        identical: mismatches == 0 && n > 0,
        compared: n as u64,
        mismatches,
        first_mismatch: first,
        ticks,
        executed_commands: count(&produced, true),
        transitions: count(&produced, false),
        truncated,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;
    use teleop_protocol::wire::flags;
    use teleop_record::{schemas, Recorder};

    const MS: u64 = 1_000_000;

    /// Records a loop the way the live node does: 2 s of 500 Hz packets, a 3 s silence
    /// (Long-Term Recovery, E-Stop), a reset, 1 s more. `tamper` may alter one executed record.
    fn record_session(path: &Path, tamper: Option<usize>) {
        let cfg = PatientConfig::default();
        let toml = toml::to_string(&cfg).unwrap();
        let meta = BTreeMap::from([("config_toml".to_string(), toml), ("session_id".to_string(), "1".to_string())]);
        let mut rec = Recorder::create(path, 5_000, meta).unwrap();
        for (topic, schema) in [
            (TICK_TOPIC, schemas::PATIENT_TICK),
            (EXECUTED_TOPIC, schemas::EXECUTED_COMMAND),
            (MODE_EVENT_TOPIC, schemas::MODE_EVENT),
            (LOOP_START_TOPIC, schemas::STATS),
        ] {
            rec.add_channel(topic, schema).unwrap();
        }
        let home = SimulatedArm::new(cfg.robot.clone()).measured();
        let mut patient = PatientLoop::new(&cfg, 1, [home; ARM_COUNT]);
        let start = 7 * MS;
        patient.start(start);
        rec.write(LOOP_START_TOPIC, start, &json!({"start_ns": start})).unwrap();
        let (mut seq, mut executed) = (0u64, 0usize);
        for k in 1..6000u64 {
            let now = start + k * MS;
            let sending = !(2000..=5200).contains(&k);
            let mut packets = Vec::new();
            if sending && k % 2 == 0 {
                let mut delta = BimanualDelta::zero();
                delta.arms[0].delta_position_m.x = 1e-5 * ((k as f64) * 0.01).sin();
                delta.arms[1].delta_orientation = UnitQuaternion::from_euler_angles(0.0, 0.0, 1e-4);
                let command = SurgeonCommand { session_id: 1, seq, sent_ns: now, flags: flags::PEDAL_ENGAGED, delta };
                packets.push(ReceivedCommand { recv_ns: now - 300_000, command });
                seq += 1;
            }
            let resets = u32::from(k == 5100);
            if resets > 0 {
                patient.request_reset();
            }
            let consumed = packets.clone();
            let out = patient.tick(now, &mut packets, || [home; ARM_COUNT]);
            for t in &out.step.transitions {
                let mut v = transition_record(t);
                v["event_seq"] = json!(0);
                rec.write(MODE_EVENT_TOPIC, now, &v).unwrap();
            }
            let s = &out.step;
            if s.origin != CommandOrigin::Hold {
                let mut v = executed_json(s.mode, s.origin, s.head_seq, &s.delta);
                if tamper == Some(executed) {
                    let x = v["arms"][0]["dp_m"][0].as_f64().unwrap();
                    v["arms"][0]["dp_m"][0] = json!(f64::from_bits(x.to_bits() + 1));
                }
                rec.write(EXECUTED_TOPIC, now, &v).unwrap();
                executed += 1;
            }
            rec.write(TICK_TOPIC, now, &tick_json(now, &consumed, resets, out.reanchored_at.as_ref())).unwrap();
        }
        rec.finish().unwrap();
    }

    #[test]
    fn a_recorded_loop_resims_identically_and_one_ulp_is_caught() {
        let dir = tempfile::tempdir().unwrap();
        let good = dir.path().join("good.mcap");
        record_session(&good, None);
        let r = resim(&good).unwrap();
        assert!(r.identical, "{r:#?}");
        assert!(r.executed_commands > 1000 && r.transitions >= 4, "{r:#?}");

        let bad = dir.path().join("bad.mcap");
        record_session(&bad, Some(500));
        let r = resim(&bad).unwrap();
        assert!(!r.identical);
        assert_eq!(r.mismatches, 1, "{r:#?}");
        assert!(r.first_mismatch.is_some());
    }
}
