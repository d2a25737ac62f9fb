//! `patient-side resim`: the determinism gate. A live session's recording holds every
//! control iteration's inputs (`/patient/tick`: the [`TickInputs`] themselves: the time, the
//! packets and surgeon requests it consumed, the recognizer's and predictor's outputs it
//! took, the measured poses it read). Resim is the runtime's replay adapter: it feeds them,
//! in order, through the same [`PatientLoop::tick`] in virtual time and compares what comes
//! out with what the live node recorded: every executed command and every mode transition,
//! bit for bit.
//!
//! The records are the typed ones the live node writes (`PATIENT_TICK` of
//! `patient_core::tick_inputs`; `COMMAND_EXECUTED`, `PATIENT_MODE_EVENT`, `LOOP_START` of
//! `teleop_record::records`).

use std::path::Path;

use std::ops::ControlFlow;

use anyhow::{anyhow, Context, Result};
use patient_core::controller::CommandOrigin;
use patient_core::tick_inputs::{
    PlanDelivery, PlanRequest, TickInputs, PATIENT_TICK, TICK_FORMAT_KEY, TICK_FORMAT_VERSION,
};
use patient_robot::arm::SimulatedArm;
use patient_stack::config::PatientConfig;
use patient_stack::frames::mode_event_record;
use patient_stack::runtime::{self, LoopIo};
use patient_stack::tick::{PatientLoop, TickOutput};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use teleop_protocol::pose::ArmPose;
use teleop_protocol::wire::ARM_COUNT;
use teleop_record::records::{self, ExecutedRecord, ModeEventRecord};
use teleop_record::{read_recording, RecordingContents};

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
    check_tick_format(path, &rec)?;
    let home = SimulatedArm::new(cfg.robot.clone()).measured();
    let mut patient = PatientLoop::new(&cfg, session_id, [home; ARM_COUNT]);
    patient.start(start_ns);
    let mut io = Replay {
        ticks: Box::new(rec.records(&PATIENT_TICK)),
        current: None,
        error: None,
        home,
        missing_measured: 0,
        produced: Vec::new(),
        plans: Vec::new(),
    };
    let ticks = runtime::run(&mut patient, &mut io);
    let Replay { error, missing_measured, produced, .. } = io;
    if let Some(e) = error {
        return Err(e).with_context(|| path.display().to_string());
    }
    if missing_measured > 0 {
        tracing::warn!(missing_measured, "resim re-anchored where the live node did not");
    }
    let time_offset_ns = rec.metadata.get("time_offset_ns").and_then(|s| s.parse().ok()).unwrap_or(0);
    let recorded = recorded_outputs(&rec, time_offset_ns).with_context(|| path.display().to_string())?;
    Ok(compare(path, recorded, produced, ticks, rec.truncated.clone()))
}

/// Refuses a recording whose tick records have another shape than this build reads
/// ([`TICK_FORMAT_VERSION`]): replayed, it would differ for that reason alone.
fn check_tick_format(path: &Path, rec: &RecordingContents) -> Result<()> {
    let version = rec.metadata.get(TICK_FORMAT_KEY).map_or(Ok(1), |v| v.parse::<u32>());
    match version {
        Ok(v) if v == TICK_FORMAT_VERSION => Ok(()),
        Ok(v) => Err(anyhow!(
            "{}: its {} records are of format {v}, this patient-side reads format {TICK_FORMAT_VERSION}: \
             resim it with the patient-side that recorded it",
            path.display(),
            PATIENT_TICK.name
        )),
        Err(e) => Err(anyhow!("{}: metadata {TICK_FORMAT_KEY} is not a number: {e}", path.display())),
    }
}

/// A recording as the runtime's adapter: the recorded ticks' times are the clock, their
/// inputs the input source, their measured poses the robot; the outputs are collected to be
/// compared with what the live node recorded.
struct Replay<'a> {
    ticks: Box<dyn Iterator<Item = Result<(u64, TickInputs), teleop_record::RecordError>> + 'a>,
    current: Option<TickInputs>,
    /// The first tick record that could not be read; the replay stops there.
    error: Option<teleop_record::RecordError>,
    home: ArmPose,
    /// Ticks that needed measured poses their record does not hold.
    missing_measured: u64,
    produced: Vec<Output>,
    /// The plans the loop asked for, made again here, until the tick whose record says it
    /// took them.
    plans: Vec<PlanDelivery>,
}

impl LoopIo for Replay<'_> {
    fn next_tick(&mut self) -> Option<u64> {
        match self.ticks.next()? {
            Ok((_, inputs)) => {
                let now_ns = inputs.now_ns;
                self.current = Some(inputs);
                Some(now_ns)
            }
            Err(e) => {
                self.error = Some(e);
                None
            }
        }
    }

    /// The recorded inputs; a plan they name is the one made again for that job.
    fn gather(&mut self, inputs: &mut TickInputs) {
        if let Some(recorded) = self.current.take() {
            *inputs = recorded;
        }
        if let Some(wanted) = &inputs.plan {
            if let Some(i) = self.plans.iter().position(|p| p.job_id == wanted.job_id) {
                inputs.plan = Some(self.plans.swap_remove(i));
            }
        }
    }

    /// The live node made this plan on its worker; it is a pure function of the request.
    fn submit_plan(&mut self, request: PlanRequest) {
        self.plans.push(request.make());
    }

    fn measured(&mut self) -> [ArmPose; ARM_COUNT] {
        self.missing_measured += 1;
        [self.home; ARM_COUNT]
    }

    fn emit(&mut self, inputs: &TickInputs, out: &TickOutput, _: &PatientLoop) -> ControlFlow<()> {
        let s = &out.step;
        // In the order the live node records them: a tick's transitions, then its command.
        for t in &s.transitions {
            self.produced.push(Output::Transition { time_ns: t.time_ns, record: mode_event_record(t, 0) });
        }
        if s.origin != CommandOrigin::Hold {
            let record = ExecutedRecord::new(s.mode.name(), s.origin.name(), s.head_seq, &s.delta);
            self.produced.push(Output::Executed { time_ns: inputs.now_ns, record });
        }
        ControlFlow::Continue(())
    }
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
    use patient_core::controller::ReceivedCommand;
    use patient_core::tick_inputs::{RequestKind, SurgeonRequest};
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
    /// (Long-Term Recovery, E-Stop), a reset (sent twice with one id, as a console retries),
    /// 1 s more. `tamper` may alter one executed record.
    fn record_session(path: &Path, tamper: Option<usize>, horizons: Horizons) {
        let mut cfg = PatientConfig::default();
        if horizons != Horizons::Off {
            cfg.predictor.short_term = &patient_stack::registry::TRANSFORMER;
        }
        let toml = toml::to_string(&cfg).unwrap();
        let meta = BTreeMap::from([
            ("config_toml".to_string(), toml),
            ("session_id".to_string(), "1".to_string()),
            (TICK_FORMAT_KEY.to_string(), TICK_FORMAT_VERSION.to_string()),
        ]);
        let mut rec = Recorder::create(path, 5_000, meta).unwrap();
        let home = SimulatedArm::new(cfg.robot.clone()).measured();
        let mut patient = PatientLoop::new(&cfg, 1, [home; ARM_COUNT]);
        let start = 7 * MS;
        patient.start(start);
        rec.record(&records::LOOP_START, start, &records::LoopStartRecord { start_ns: start }).unwrap();
        let (mut seq, mut executed) = (0u64, 0usize);
        for k in 1..6000u64 {
            let now = start + k * MS;
            let mut inputs = TickInputs::at(now);
            let sending = !(2000..=5200).contains(&k);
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
                inputs.packets.push(ReceivedCommand { recv_ns: now - 300_000, command });
                seq += 1;
            }
            if k == 5100 || k == 5101 {
                inputs.requests.push(SurgeonRequest { request_id: 77, kind: RequestKind::Reset });
            }
            if horizons != Horizons::Off && k % 33 == 0 {
                inputs.horizons.push(drifting_horizon(patient.controller().head_seq().unwrap_or(0)));
            }
            let out = patient.tick(&mut inputs, || [home; ARM_COUNT]);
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
            if horizons == Horizons::Unrecorded {
                inputs.horizons.clear();
            }
            rec.record(&PATIENT_TICK, now, &inputs).unwrap();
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
        let ticks: Vec<TickInputs> = rec.records(&PATIENT_TICK).map(|t| t.unwrap().1).collect();
        assert!(ticks.iter().filter(|t| !t.horizons.is_empty()).count() > 100);
        assert_eq!(ticks.iter().map(|t| t.requests.len()).sum::<usize>(), 2, "the reset and its retry");

        // Without them the replayed loop predicts from the filter alone, and differs.
        let without = dir.path().join("without.mcap");
        record_session(&without, None, Horizons::Unrecorded);
        let r = resim(&without).unwrap();
        assert!(!r.identical && r.mismatches > 0, "{r:#?}");
    }

    #[test]
    fn a_recording_of_another_tick_format_is_refused_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        let old = dir.path().join("old.mcap");
        let toml = toml::to_string(&PatientConfig::default()).unwrap();
        // No `tick_format` key: recorded before it existed (format 1, resets as counts).
        let meta = BTreeMap::from([("config_toml".to_string(), toml), ("session_id".to_string(), "1".to_string())]);
        let mut rec = Recorder::create(&old, 0, meta).unwrap();
        rec.record(&records::LOOP_START, 0, &records::LoopStartRecord { start_ns: 0 }).unwrap();
        rec.finish().unwrap();
        let e = resim(&old).unwrap_err().to_string();
        assert!(e.contains("format 1") && e.contains(&format!("format {TICK_FORMAT_VERSION}")), "{e}");
    }
}
