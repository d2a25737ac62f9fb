//! # teleop-topics
//!
//! Every recorded channel of the stack as plain data: its topic constant, its schema and the
//! record type it carries ([`records`]), and the schemas themselves ([`schemas`]). Pure: no
//! MCAP, no file, no clock; `teleop-record` writes and reads these records in MCAP files, and
//! the pure cores (the patient's tick inputs, `patient_core::tick_inputs`) name them without
//! depending on it.

pub mod records;
pub use records::Topic;

/// A jsonschema-described channel schema.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SchemaDef {
    pub name: &'static str,
    pub jsonschema: &'static str,
}

/// Channel schemas.
pub mod schemas {
    use crate::SchemaDef;

    /// Foxglove's well-known path schema.
    pub const POSES_IN_FRAME: SchemaDef = SchemaDef {
        name: "foxglove.PosesInFrame",
        jsonschema: r#"{"title":"foxglove.PosesInFrame","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer","minimum":0},"nsec":{"type":"integer","minimum":0,"maximum":999999999}}},"frame_id":{"type":"string"},"poses":{"type":"array","items":{"type":"object","properties":{"position":{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"}}},"orientation":{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"},"w":{"type":"number"}}}}}}}}"#,
    };

    /// Foxglove's well-known pose schema.
    pub const POSE_IN_FRAME: SchemaDef = SchemaDef {
        name: "foxglove.PoseInFrame",
        jsonschema: r#"{"title":"foxglove.PoseInFrame","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer","minimum":0},"nsec":{"type":"integer","minimum":0,"maximum":999999999}}},"frame_id":{"type":"string"},"pose":{"type":"object","properties":{"position":{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"}}},"orientation":{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"},"w":{"type":"number"}}}}}}}"#,
    };

    /// Foxglove's well-known transform schema.
    pub const FRAME_TRANSFORM: SchemaDef = SchemaDef {
        name: "foxglove.FrameTransform",
        jsonschema: r#"{"title":"foxglove.FrameTransform","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer","minimum":0},"nsec":{"type":"integer","minimum":0,"maximum":999999999}}},"parent_frame_id":{"type":"string"},"child_frame_id":{"type":"string"},"translation":{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"}}},"rotation":{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"},"w":{"type":"number"}}}}}"#,
    };

    /// A surgeon command as sent or received: `seq`, `sent_ns`, `recv_ns` (receiver only),
    /// `flags`, and per arm `dp_m` [x,y,z], `dq` [x,y,z,w], `dg_rad`.
    pub const SURGEON_COMMAND: SchemaDef = SchemaDef {
        name: "teleop.SurgeonCommand",
        jsonschema: r#"{"title":"teleop.SurgeonCommand","type":"object","properties":{"seq":{"type":"integer"},"sent_ns":{"type":"integer"},"recv_ns":{"type":"integer"},"flags":{"type":"integer"},"arms":{"type":"array","items":{"type":"object","properties":{"dp_m":{"type":"array","items":{"type":"number"}},"dq":{"type":"array","items":{"type":"number"}},"dg_rad":{"type":"number"}}}}}}"#,
    };

    /// What the controller executed in one control iteration: `mode`, `source`
    /// (surgeon | predicted | planner | hold), `head_seq`, per-arm deltas (`dp_m`, `dq`
    /// [x,y,z,w], `dg_rad`).
    pub const EXECUTED_COMMAND: SchemaDef = SchemaDef {
        name: "teleop.ExecutedCommand",
        jsonschema: r#"{"title":"teleop.ExecutedCommand","type":"object","properties":{"mode":{"type":"string"},"source":{"type":"string"},"head_seq":{"type":"integer"},"arms":{"type":"array"}}}"#,
    };

    /// One control iteration's inputs (`patient_core::tick_inputs::TickInputs`, format 2), for
    /// resim: `now_ns`, the `packets` it consumed (each `recv_ns`, `session_id` and the command
    /// as on `teleop.SurgeonCommand`), the surgeon `requests` handed to it (`request_id`,
    /// `kind`), the recognizer's `motion_context` and the predictor's `horizons` it took, and
    /// the `measured` poses it read.
    pub const PATIENT_TICK: SchemaDef = SchemaDef {
        name: "teleop.PatientTick",
        jsonschema: r#"{"title":"teleop.PatientTick","type":"object","properties":{"now_ns":{"type":"integer"},"packets":{"type":"array"},"requests":{"type":"array"},"motion_context":{"type":["object","null"]},"horizons":{"type":"array"},"measured":{"type":["array","null"]}}}"#,
    };

    /// The live recognizer's output: the window's end and, per arm, the MP and its confidence.
    pub const RECOGNIZED_MP: SchemaDef = SchemaDef {
        name: "teleop.RecognizedMotionPrimitive",
        jsonschema: r#"{"title":"teleop.RecognizedMotionPrimitive","type":"object","properties":{"window_end_ns":{"type":"integer"},"arms":{"type":"array","items":{"type":"object","properties":{"mp":{"type":"string"},"confidence":{"type":"number"}}}}}}"#,
    };

    /// A mode transition: `from`, `to`, `reason`, `head_seq`, `time_ns`.
    pub const MODE_EVENT: SchemaDef = SchemaDef {
        name: "teleop.ModeEvent",
        jsonschema: r#"{"title":"teleop.ModeEvent","type":"object","properties":{"event_seq":{"type":"integer"},"time_ns":{"type":"integer"},"from":{"type":"string"},"to":{"type":"string"},"reason":{"type":"string"},"head_seq":{"type":"integer"}}}"#,
    };

    /// A surgeon reset request.
    pub const RESET_REQUEST: SchemaDef = SchemaDef {
        name: "teleop.ResetRequest",
        jsonschema: r#"{"title":"teleop.ResetRequest","type":"object","properties":{"request_id":{"type":"integer"},"time_ns":{"type":"integer"}}}"#,
    };

    /// Patient state at 100 Hz: mode, head_seq, per arm the commanded reference and measured
    /// tool position (m), gripper (rad) and joint positions.
    pub const PATIENT_STATE: SchemaDef = SchemaDef {
        name: "teleop.PatientState",
        jsonschema: r#"{"title":"teleop.PatientState","type":"object","properties":{"mode":{"type":"string"},"head_seq":{"type":"integer"},"arms":{"type":"array","items":{"type":"object","properties":{"reference_m":{"type":"array"},"measured_m":{"type":"array"},"gripper_rad":{"type":"number"},"joints":{"type":"array"}}}}}}"#,
    };

    /// The reference was (re-)anchored: intended(s) = position_m + Σ Δp for seq > base_seq.
    pub const ANCHOR: SchemaDef = SchemaDef {
        name: "teleop.Anchor",
        jsonschema: r#"{"title":"teleop.Anchor","type":"object","properties":{"base_seq":{"type":"integer"},"arms":{"type":"array","items":{"type":"object","properties":{"position_m":{"type":"array"}}}}}}"#,
    };

    /// The motion primitive of each arm from the sequence number `seq` on (`arms`: label or
    /// null per arm, PSM1 first), e.g. the ground truth of a labelled source.
    pub const MOTION_PRIMITIVE: SchemaDef = SchemaDef {
        name: "teleop.MotionPrimitive",
        jsonschema: r#"{"title":"teleop.MotionPrimitive","type":"object","properties":{"seq":{"type":"integer"},"arms":{"type":"array","items":{"type":["string","null"]}}}}"#,
    };

    /// A relay verdict: packet `index`, `outcome` (deliver | loss | outage), `delay_ns`.
    pub const NETEM_VERDICT: SchemaDef = SchemaDef {
        name: "teleop.NetemVerdict",
        jsonschema: r#"{"title":"teleop.NetemVerdict","type":"object","properties":{"index":{"type":"integer"},"outcome":{"type":"string"},"delay_ns":{"type":"integer"},"copies":{"type":"integer"}}}"#,
    };

    /// Free-form JSON statistics (network monitor, relay counters).
    pub const STATS: SchemaDef =
        SchemaDef { name: "teleop.Stats", jsonschema: r#"{"title":"teleop.Stats","type":"object"}"# };
}
