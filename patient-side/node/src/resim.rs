//! `patient-side resim`: the determinism gate. A live session's recording holds every
//! control iteration's inputs (`/patient/tick`: the time, the packets it consumed, the resets
//! it was asked for, the measured poses it re-anchored at). Resim feeds them, in order,
//! through the same [`PatientLoop::tick`] in virtual time and compares what comes out with
//! what the live node recorded: every executed command and every mode transition, bit for
//! bit.
//!
//! The records are the typed ones of `teleop_record::records` (`PATIENT_TICK`,
//! `COMMAND_EXECUTED`, `PATIENT_MODE_EVENT`, `LOOP_START`), the same types the live node writes.

use std::path::Path;

use anyhow::{anyhow, Context, Result};
use patient_core::context::MotionContext;
use patient_core::controller::{CommandOrigin, ReceivedCommand};
use patient_robot::arm::SimulatedArm;
use patient_stack::config::PatientConfig;
use patient_stack::frames::{horizon_of, mode_event_record, motion_context_of};
use patient_stack::tick::PatientLoop;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use teleop_protocol::pose::ArmPose;
use teleop_protocol::wire::ARM_COUNT;
use teleop_record::records::{self, CommandRecord, ExecutedRecord, ModeEventRecord, TickPacket, TickRecord};
use teleop_record::{read_recording, RecordingContents};

/// The packets an iteration consumed, as its tick record holds them.
pub fn tick_packets(packets: &[ReceivedCommand]) -> Vec<TickPacket> {
    packets
        .iter()
        .map(|p| TickPacket {
            recv_ns: p.recv_ns,
            session_id: p.command.session_id,
            command: CommandRecord::new(&p.command, None),
        })
        .collect()
}

/// One recorded iteration's inputs, decoded.
struct TickInput {
    now_ns: u64,
    packets: Vec<ReceivedCommand>,
    resets: u32,
    aborts: u32,
    reanchored_at: Option<[ArmPose; ARM_COUNT]>,
    motion_context: Option<MotionContext>,
    horizon: Option<patient_core::horizon::Horizon>,
}

/// Decodes a tick record, `None` if a command or pose in it is not valid.
fn tick_input(t: &TickRecord) -> Option<TickInput> {
    let packets = t
        .packets
        .iter()
        .map(|p| Some(ReceivedCommand { recv_ns: p.recv_ns, command: p.command.to_command(p.session_id)? }))
        .collect::<Option<Vec<_>>>()?;
    let reanchored_at = match &t.reanchored_at {
        None => None,
        Some([a, b]) => Some([a.to_pose()?, b.to_pose()?]),
    };
    let motion_context = match &t.motion_context {
        None => None,
        Some(r) => Some(motion_context_of(r)?),
    };
    let horizon = match &t.horizon {
        None => None,
        Some(r) => Some(horizon_of(r)?),
    };
    Some(TickInput {
        now_ns: t.now_ns,
        packets,
        resets: t.resets,
        aborts: t.aborts,
        reanchored_at,
        motion_context,
        horizon,
    })
}

/// One output of the loop, in the form the live node recorded it. Records compare by value:
/// every float bit for bit.
#[derive(Clone, Debug, PartialEq, Serialize)]
enum Output {
    Executed { time_ns: u64, record: ExecutedRecord },
    Transition { time_ns: u64, record: ModeEventRecord },
}

/// The recorded outputs, in recording order (log times less the recording's `time_offset_ns`
/// are the loop's `now`). The mode event's `event_seq` is the node's numbering of what it
/// published, not the loop's output: it is set to 0 on both sides.
fn recorded_outputs(rec: &RecordingContents, time_offset_ns: u64) -> Result<Vec<Output>> {
    let mut out = Vec::new();
    for m in &rec.messages {
        if m.topic == records::COMMAND_EXECUTED.name {
            let record =
                ExecutedRecord::deserialize(&m.value).with_context(|| format!("executed record {}", m.sequence))?;
            out.push(Output::Executed { time_ns: m.log_time_ns.saturating_sub(time_offset_ns), record });
        } else if m.topic == records::PATIENT_MODE_EVENT.name {
            let mut record =
                ModeEventRecord::deserialize(&m.value).with_context(|| format!("mode event {}", m.sequence))?;
            record.event_seq = 0;
            out.push(Output::Transition { time_ns: record.time_ns, record });
        }
    }
    Ok(out)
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
    let effective = rec.metadata.get("config_effective_toml").filter(|t| !t.is_empty());
    let toml = effective
        .or_else(|| rec.metadata.get("config_toml"))
        .ok_or_else(|| anyhow!("{}: no config_toml in the metadata (not a patient recording?)", path.display()))?;
    let mut cfg = PatientConfig::parse(toml).context("the recorded configuration")?;
    if effective.is_none() && !toml.contains("[long_term]") {
        // Recorded before Long-Term Recovery had a kind: it was the stop in place.
        cfg.long_term.kind = &patient_stack::registry::DECELERATE_TO_STOP;
    }
    let session_id: u32 = rec
        .metadata
        .get("session_id")
        .and_then(|s| s.parse().ok())
        .ok_or_else(|| anyhow!("{}: no session_id in the metadata", path.display()))?;
    let start_ns = rec.records(&records::LOOP_START).next().transpose()?.map(|(_, r)| r.start_ns).ok_or_else(|| {
        anyhow!(
            "{}: no {} record: recorded before resim existed, or without --record",
            path.display(),
            records::LOOP_START.name
        )
    })?;
    let home = SimulatedArm::new(cfg.robot.clone()).measured();
    let mut patient = PatientLoop::new(&cfg, session_id, [home; ARM_COUNT]);
    patient.start(start_ns);

    let mut produced = Vec::new();
    let mut ticks = 0u64;
    let mut missing_measured = 0u64;
    for (i, tick) in rec.records(&records::PATIENT_TICK).enumerate() {
        let (_, tick) = tick.with_context(|| path.display().to_string())?;
        let mut input = tick_input(&tick)
            .ok_or_else(|| anyhow!("{}: tick record {i} holds an invalid command or pose", path.display()))?;
        for _ in 0..input.resets {
            patient.request_reset();
        }
        for _ in 0..input.aborts {
            patient.request_abort();
        }
        if let Some(ctx) = input.motion_context {
            patient.set_motion_context(ctx);
        }
        if let Some(h) = input.horizon.take() {
            patient.offer_horizon(h);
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
            produced.push(Output::Transition { time_ns: t.time_ns, record: mode_event_record(t, 0) });
        }
        if s.origin != CommandOrigin::Hold {
            let record = ExecutedRecord::new(s.mode.name(), s.origin.name(), s.head_seq, &s.delta);
            produced.push(Output::Executed { time_ns: input.now_ns, record });
        }
    }
    if missing_measured > 0 {
        tracing::warn!(missing_measured, "resim re-anchored where the live node did not");
    }
    let time_offset_ns = rec.metadata.get("time_offset_ns").and_then(|s| s.parse().ok()).unwrap_or(0);
    let recorded = recorded_outputs(&rec, time_offset_ns).with_context(|| path.display().to_string())?;
    Ok(compare(path, recorded, produced, ticks, rec.truncated))
}

fn compare(
    path: &Path,
    recorded: Vec<Output>,
    produced: Vec<Output>,
    ticks: u64,
    truncated: Option<String>,
) -> ResimReport {
    let describe = |o: Option<&Output>| serde_json::to_value(o).unwrap_or(Value::Null);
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
    use nalgebra::UnitQuaternion;
    use std::collections::BTreeMap;
    use teleop_protocol::pose::BimanualDelta;
    use teleop_protocol::wire::{flags, SurgeonCommand};
    use teleop_record::Recorder;

    const MS: u64 = 1_000_000;

    /// Whether the loop runs on horizons (`short_term = "transformer"`, one offered every
    /// 33 ms as the predictor thread does), and whether the tick records keep them.
    #[derive(Clone, Copy, PartialEq)]
    enum Horizons {
        Off,
        Recorded,
        Unrecorded,
    }

    /// A horizon after command `end_seq` whose tools drift at 3 mm/s along x and y.
    fn drifting_horizon(end_seq: u64) -> patient_core::horizon::Horizon {
        let poses = (0..31)
            .map(|i| {
                let mut p = ArmPose::identity();
                p.position_m.x = i as f64 * 1e-4;
                p.position_m.y = -(i as f64) * 1e-4;
                [p; ARM_COUNT]
            })
            .collect();
        patient_core::horizon::Horizon { end_seq, frame_period_ns: 33_333_333, command_period_ns: 2 * MS, poses }
    }

    /// Records a loop the way the live node does: 2 s of 500 Hz packets, a 3 s silence
    /// (Long-Term Recovery, E-Stop), a reset, 1 s more. `tamper` may alter one executed record.
    fn record_session(path: &Path, tamper: Option<usize>, horizons: Horizons) {
        let mut cfg = PatientConfig::default();
        if horizons != Horizons::Off {
            cfg.predictor.short_term = &patient_stack::registry::TRANSFORMER;
        }
        let toml = toml::to_string(&cfg).unwrap();
        let meta = BTreeMap::from([("config_toml".to_string(), toml), ("session_id".to_string(), "1".to_string())]);
        let mut rec = Recorder::create(path, 5_000, meta).unwrap();
        let home = SimulatedArm::new(cfg.robot.clone()).measured();
        let mut patient = PatientLoop::new(&cfg, 1, [home; ARM_COUNT]);
        let start = 7 * MS;
        patient.start(start);
        rec.record(&records::LOOP_START, start, &records::LoopStartRecord { start_ns: start }).unwrap();
        let (mut seq, mut executed) = (0u64, 0usize);
        for k in 1..6000u64 {
            let now = start + k * MS;
            let sending = !(2000..=5200).contains(&k);
            let mut packets = Vec::new();
            if sending && k % 2 == 0 {
                let mut delta = BimanualDelta::zero();
                delta.arms[0].delta_position_m.x = 1e-5 * ((k as f64) * 0.01).sin();
                delta.arms[1].delta_orientation = UnitQuaternion::from_euler_angles(0.0, 0.0, 1e-4);
                let command = SurgeonCommand {
                    session_id: 1,
                    stream_id: 5,
                    seq,
                    sent_ns: now,
                    flags: flags::PEDAL_ENGAGED,
                    delta,
                };
                packets.push(ReceivedCommand { recv_ns: now - 300_000, command });
                seq += 1;
            }
            let resets = u32::from(k == 5100);
            if resets > 0 {
                patient.request_reset();
            }
            let consumed = tick_packets(&packets);
            let mut horizon = None;
            if horizons != Horizons::Off && k % 33 == 0 {
                let h = drifting_horizon(patient.controller().head_seq().unwrap_or(0));
                horizon = (horizons == Horizons::Recorded).then(|| patient_stack::frames::horizon_record(&h));
                patient.offer_horizon(h);
            }
            let out = patient.tick(now, &mut packets, || [home; ARM_COUNT]);
            for (i, t) in out.step.transitions.iter().enumerate() {
                rec.record(&records::PATIENT_MODE_EVENT, now, &mode_event_record(t, i as u32 + 7)).unwrap();
            }
            let s = &out.step;
            if s.origin != CommandOrigin::Hold {
                let mut v = ExecutedRecord::new(s.mode.name(), s.origin.name(), s.head_seq, &s.delta);
                if tamper == Some(executed) {
                    let x = v.arms[0].dp_m[0];
                    v.arms[0].dp_m[0] = f64::from_bits(x.to_bits() + 1);
                }
                rec.record(&records::COMMAND_EXECUTED, now, &v).unwrap();
                executed += 1;
            }
            let reanchored_at = out.measured.map(|m| m.each_ref().map(records::PoseRecord::from));
            let tick = TickRecord {
                now_ns: now,
                packets: consumed,
                resets,
                aborts: 0,
                reanchored_at,
                motion_context: None,
                horizon,
            };
            rec.record(&records::PATIENT_TICK, now, &tick).unwrap();
        }
        rec.finish().unwrap();
    }

    #[test]
    fn a_recorded_loop_resims_identically_and_one_ulp_is_caught() {
        let dir = tempfile::tempdir().unwrap();
        let good = dir.path().join("good.mcap");
        record_session(&good, None, Horizons::Off);
        let r = resim(&good).unwrap();
        assert!(r.identical, "{r:#?}");
        assert!(r.executed_commands > 1000 && r.transitions >= 4, "{r:#?}");

        let bad = dir.path().join("bad.mcap");
        record_session(&bad, Some(500), Horizons::Off);
        let r = resim(&bad).unwrap();
        assert!(!r.identical);
        assert_eq!(r.mismatches, 1, "{r:#?}");
        assert!(r.first_mismatch.is_some());
    }

    #[test]
    fn the_recorded_horizons_make_a_learned_predictor_loop_resim_identically() {
        let dir = tempfile::tempdir().unwrap();
        let with = dir.path().join("with.mcap");
        record_session(&with, None, Horizons::Recorded);
        let r = resim(&with).unwrap();
        assert!(r.identical, "{r:#?}");
        assert!(r.executed_commands > 1000 && r.transitions >= 4, "{r:#?}");
        let rec = read_recording(&with).unwrap();
        let ticks: Vec<TickRecord> = rec.records(&records::PATIENT_TICK).map(|t| t.unwrap().1).collect();
        assert!(ticks.iter().filter(|t| t.horizon.is_some()).count() > 100);

        // Without them the replayed loop predicts from the filter alone, and differs.
        let without = dir.path().join("without.mcap");
        record_session(&without, None, Horizons::Unrecorded);
        let r = resim(&without).unwrap();
        assert!(!r.identical && r.mismatches > 0, "{r:#?}");
    }
}
