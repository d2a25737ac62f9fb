//! Long-term recovery as a configuration assembles it: the primitive library (the shipped one
//! or a file, with the CNMPs it attaches), the primitives planner with the envelope and inverse-kinematics check of its goals,
//! and the safe-state judge that [`crate::tick::PatientLoop`] runs beside any planner.

use std::path::Path;
use std::sync::{Arc, OnceLock};

use patient_primitives::library::{DmpLibrary, LibraryFile};
use patient_primitives::planner::{PlannerParts, PrimitivePlanner, SpeedLimits};
use patient_primitives::safe_state::SafeStateJudge;
use patient_primitives::task_state::TaskTracker;
use patient_robot::arm::{CartesianReference, SimulatedArm};
use patient_robot::psm::forward_pose;
use teleop_protocol::frame::TaskFrame;
use teleop_protocol::pose::ArmPose;
use teleop_protocol::task::GrasperArms;
use teleop_protocol::wire::ARM_COUNT;

use crate::config::{LongTermConfig, PatientConfig};

/// The shipped library: every model per MP learned from every trial of the default SYNTHETIC
/// set, with the choice per MP (`models/README.md` says how), and its CNMPs.
const SHIPPED_LIBRARY: &str = include_str!("../../../models/primitives/library_all.json");
const SHIPPED_CNMP: (&str, &[u8]) = (
    include_str!("../../../models/primitives/cnmp_all.json"),
    include_bytes!("../../../models/primitives/cnmp_all.safetensors"),
);

/// How errors name the shipped library.
pub const SHIPPED_LIBRARY_NAME: &str = "models/primitives/library_all.json (embedded)";

/// An IK residual above this makes a goal unreachable, metres.
const MAX_IK_RESIDUAL_M: f64 = 1e-3;

#[derive(Debug, Clone, thiserror::Error)]
pub enum LibraryError {
    #[error("DMP library {path}: {message}")]
    Read { path: String, message: String },
}

/// Where the arms' envelopes are centred (their home tool poses, base frames) and the task
/// frame that maps between the planner's poses and theirs.
#[derive(Clone, Debug)]
pub struct Site {
    pub home_base: [ArmPose; ARM_COUNT],
    pub task_frame: TaskFrame,
}

impl Site {
    pub fn new(cfg: &PatientConfig, home_base: [ArmPose; ARM_COUNT]) -> Self {
        Self { home_base, task_frame: cfg.task_frame.task_frame() }
    }

    /// The arms at the configuration's `home_joints`.
    pub fn of_home_joints(cfg: &PatientConfig) -> Self {
        Self::new(cfg, [forward_pose(&cfg.robot.home_joints); ARM_COUNT])
    }
}

/// Where a library file's attached models are: beside the file, or embedded (the shipped
/// library's CNMP set: header text and weights).
pub enum Attachments<'a> {
    Beside(&'a Path),
    Embedded(&'a str, &'a [u8]),
}

/// A library file's text, parsed and checked, its attached models loaded (the CNMP set its
/// `attached.cnmp` names); `path` names it in errors.
pub fn parse_library(text: &str, path: &str, attachments: Attachments) -> Result<DmpLibrary, LibraryError> {
    let err = |message: String| LibraryError::Read { path: path.into(), message };
    let file: LibraryFile = serde_json::from_str(text).map_err(|e| err(e.to_string()))?;
    library_from_file(file, path, attachments)
}

/// [`parse_library`] of a file already parsed (its `made_from` read first, for example).
pub fn library_from_file(file: LibraryFile, path: &str, attachments: Attachments) -> Result<DmpLibrary, LibraryError> {
    let err = |message: String| LibraryError::Read { path: path.into(), message };
    let cnmp_stem = file.attached.get("cnmp").cloned();
    if let Some(other) = file.attached.keys().find(|k| *k != "cnmp") {
        return Err(err(format!("attached model `{other}` is not known (only `cnmp`)")));
    }
    let mut lib = DmpLibrary::from_file(file).map_err(|e| err(e.to_string()))?;
    let Some(stem) = cnmp_stem else { return Ok(lib) };
    let set = match attachments {
        Attachments::Beside(dir) => patient_learned::cnmp::read_set(&dir.join(&stem)),
        Attachments::Embedded(header, weights) => patient_learned::cnmp::load_set(header, weights, Path::new(&stem)),
    }
    .map_err(|e| err(format!("its CNMP set `{stem}`: {e}")))?;
    for m in set {
        let key = (m.mp, patient_primitives::shape::ModelKind::Cnmp);
        lib.attached.insert(key, Arc::new(m));
    }
    Ok(lib)
}

/// Reads a library file and the models attached beside it.
pub fn read_library(path: &Path) -> Result<DmpLibrary, LibraryError> {
    let text = std::fs::read_to_string(path).map_err(|e| LibraryError::Read {
        path: path.display().to_string(),
        message: format!("{e} (give \"shipped\" or a file from `patient-side train primitives`)"),
    })?;
    let dir = path.parent().unwrap_or(Path::new("."));
    parse_library(&text, &path.display().to_string(), Attachments::Beside(dir))
}

/// Writes a library file (pretty JSON).
pub fn write_library(path: &Path, file: &LibraryFile) -> Result<(), LibraryError> {
    let err = |message: String| LibraryError::Read { path: path.display().to_string(), message };
    let text = serde_json::to_string_pretty(file).map_err(|e| err(e.to_string()))?;
    std::fs::write(path, text + "\n").map_err(|e| err(e.to_string()))
}

/// The library `[long_term] library` names: the shipped one (parsed once per process) or a
/// file.
pub fn library(spec: &str) -> Result<Arc<DmpLibrary>, LibraryError> {
    static SHIPPED: OnceLock<Result<Arc<DmpLibrary>, LibraryError>> = OnceLock::new();
    if spec == LongTermConfig::SHIPPED {
        let shipped = || {
            parse_library(SHIPPED_LIBRARY, SHIPPED_LIBRARY_NAME, Attachments::Embedded(SHIPPED_CNMP.0, SHIPPED_CNMP.1))
        };
        return SHIPPED.get_or_init(|| shipped().map(Arc::new)).clone();
    }
    read_library(Path::new(spec)).map(Arc::new)
}

fn parts(cfg: &PatientConfig, library: Arc<DmpLibrary>) -> Arc<PlannerParts> {
    Arc::new(PlannerParts {
        library,
        board: cfg.task.board.clone(),
        tracker: cfg.task.tracker.clone(),
        planner: cfg.long_term.primitives.clone(),
        arms: GrasperArms::default(),
        stop_ms: cfg.predictor.long_term_stop_ms,
        speed_limits: SpeedLimits {
            linear_m_s: cfg.robot.envelope.max_speed_m_s,
            angular_rad_s: cfg.robot.envelope.max_angular_speed_rad_s,
            gripper_rad_s: cfg.robot.envelope.max_gripper_speed_rad_s,
        },
        field_of_view_m: (cfg.task.safe_state.field_of_view_min_m, cfg.task.safe_state.field_of_view_max_m),
    })
}

/// The primitives planner with `library`, its goals checked against the envelope around
/// `site` and the arm's inverse kinematics.
pub fn planner_with_library(cfg: &PatientConfig, site: &Site, library: Arc<DmpLibrary>) -> PrimitivePlanner {
    let envelopes: [CartesianReference; ARM_COUNT] =
        std::array::from_fn(|a| CartesianReference::new(cfg.robot.envelope.clone(), site.home_base[a]));
    let task_frame = site.task_frame;
    let robot = cfg.robot.clone();
    let reachable = move |arm: usize, goal_task: &ArmPose| {
        let Some(env) = envelopes.get(arm) else { return false };
        let goal = task_frame.arms[arm].to_base(goal_task);
        let mut probe = SimulatedArm::new(robot.clone());
        env.contains(&goal) && probe.place_at(&goal) < MAX_IK_RESIDUAL_M
    };
    PrimitivePlanner::new(parts(cfg, library), Arc::new(reachable))
}

/// The planner `[long_term]` describes; a library that does not load makes a planner that
/// always stops and says why (the configuration check refuses it before this).
pub fn primitive_planner(cfg: &PatientConfig, site: &Site) -> PrimitivePlanner {
    match library(&cfg.long_term.library) {
        Ok(lib) => planner_with_library(cfg, site, lib),
        Err(e) => PrimitivePlanner::unavailable(parts(cfg, Arc::new(DmpLibrary::default())), e.to_string()),
    }
}

/// The safe-state judge for arms starting at `home_task` (task frame).
pub fn judge(cfg: &PatientConfig, home_task: [ArmPose; ARM_COUNT]) -> SafeStateJudge {
    let tracker = TaskTracker::new(cfg.task.tracker.clone(), cfg.task.board.clone(), GrasperArms::default(), home_task);
    SafeStateJudge::new(cfg.task.safe_state.clone(), tracker)
}

#[cfg(test)]
mod tests {
    use super::*;
    use patient_core::context::{ArmActivity, MotionContext};
    use patient_core::predictor::{LongTermPlanner, PlannerStart};
    use teleop_protocol::task::MotionPrimitive;

    /// A Touch under way from the rest poses, planned with the shipped library.
    fn plan_touch(cfg: &PatientConfig) -> patient_core::predictor::PlanReport {
        let site = Site::of_home_joints(cfg);
        let mut planner = planner_with_library(cfg, &site, library(LongTermConfig::SHIPPED).unwrap());
        let act = |mp| ArmActivity { mp, confidence: 0.9 };
        let ctx =
            MotionContext { time_ns: 0, arms: [act(MotionPrimitive::Idle), act(MotionPrimitive::TouchGrasperPeg)] };
        let rest = site.task_frame.to_task(&site.home_base);
        planner.observe_executed(0, &rest, Some(&ctx));
        planner.observe_executed(1_000_000, &rest, Some(&ctx));
        let start =
            PlannerStart { now_ns: 1_000_000, velocity_m_s: [Default::default(); ARM_COUNT], context: Some(ctx) };
        planner.start(&start).unwrap();
        planner.report().unwrap()
    }

    #[test]
    fn the_shipped_library_plans_the_default_board_and_refuses_a_board_out_of_reach() {
        let cfg = PatientConfig::default();
        let ok = plan_touch(&cfg);
        assert_eq!(ok.fallback_reason, None, "{ok:?}");
        // Every step runs the model the shipped library chose for its MP (its executor DMP
        // follows that model's path).
        let lib = library(LongTermConfig::SHIPPED).unwrap();
        let chosen = |label: &str| MotionPrimitive::from_label(label).map(|mp| lib.chosen(mp).name());
        assert!(ok.steps.len() >= 9, "{:?}", ok.steps);
        assert!(ok.steps.iter().all(|s| Some(s.model) == chosen(s.mp)), "{:?}", ok.steps);
        assert!(ok.steps.iter().any(|s| s.model != "dmp"), "the shipped library chose more than the DMP");
        let mut far = cfg.clone();
        for p in far.task.board.source_poles_m.iter_mut() {
            p[0] += 0.3;
        }
        let refused = plan_touch(&far);
        let why = refused.fallback_reason.unwrap_or_default();
        assert!(
            why.contains("outside the envelope or the arm's reach") && why.contains("Touch(Grasper, Peg)"),
            "{why}"
        );
        assert!(refused.steps.is_empty());
    }
}
