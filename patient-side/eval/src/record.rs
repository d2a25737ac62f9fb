//! One harness run as an MCAP file that opens in Foxglove like a live `session.mcap`:
//! executed tool poses (`/psm1/tool_pose`, `/psm2/tool_pose`), the surgeon's intended ones
//! (`/psm1/intended_pose`, `/psm2/intended_pose`), `/tf` for the 3D view, and every mode
//! change on `/patient/mode_event`. Log times are the run's virtual time from 0.

use std::collections::BTreeMap;
use std::path::Path;

use teleop_protocol::wire::ARM_COUNT;
use teleop_record::records::{INTENDED_POSE, PATIENT_MODE_EVENT, TF, TOOL_POSE};
use teleop_record::{frame_transform, pose_in_frame, RecordError, Recorder};

use crate::session::SessionResult;
use patient_stack::frames::{mode_event_record, world_from_base, ARM_FRAMES, TOOL_FRAMES};

/// Writes `run` to `path` with `metadata` (trial, network, method, seed).
pub fn write_run(path: &Path, metadata: BTreeMap<String, String>, run: &SessionResult) -> Result<(), RecordError> {
    let mut rec = Recorder::create(path, 0, metadata)?;
    rec.add_topics(&[
        TOOL_POSE[0].channel(),
        INTENDED_POSE[0].channel(),
        TOOL_POSE[1].channel(),
        INTENDED_POSE[1].channel(),
        TF.channel(),
        PATIENT_MODE_EVENT.channel(),
    ])?;
    for a in 0..ARM_COUNT {
        rec.record(&TF, 0, &frame_transform(0, "world", ARM_FRAMES[a], &world_from_base(a)))?;
    }
    let mut transitions = run.transitions.iter().enumerate().peekable();
    for s in &run.samples {
        while let Some((i, t)) = transitions.next_if(|(_, t)| t.time_ns <= s.t_ns) {
            rec.record(&PATIENT_MODE_EVENT, t.time_ns, &mode_event_record(t, i as u32))?;
        }
        for a in 0..ARM_COUNT {
            rec.record(&TOOL_POSE[a], s.t_ns, &pose_in_frame(s.t_ns, ARM_FRAMES[a], &s.executed[a]))?;
            rec.record(&INTENDED_POSE[a], s.t_ns, &pose_in_frame(s.t_ns, ARM_FRAMES[a], &s.intended[a]))?;
            rec.record(&TF, s.t_ns, &frame_transform(s.t_ns, ARM_FRAMES[a], TOOL_FRAMES[a], &s.executed[a]))?;
        }
    }
    for (i, t) in transitions {
        rec.record(&PATIENT_MODE_EVENT, t.time_ns, &mode_event_record(t, i as u32))?;
    }
    rec.finish()
}
