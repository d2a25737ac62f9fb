//! Long-term recovery with the movement-primitive library (paper III-D): when the link is
//! gone, complete the transfer under way, then move every grasper clear, then stop.
//!
//! **Plan.** At the start the planner reads its own task state ([`TaskTracker`], fed the
//! executed poses every iteration) and the recognized MP of each arm. The step under way is
//! the grammar's step for that MP, grasper and peg state ([`remaining_steps`]); with no
//! usable MP (none recognized, too old, Idle, or a triple the grammar does not know) it is the
//! first step from the peg's state whose goal is not reached yet, and with no peg in hand
//! there is no transfer under way. Each step's goal position comes from the board
//! ([`PegBoard::position`]) with the source and destination poles the tracker reads; its
//! orientation is the arm's own (the synthetic demonstrations turn the wrist within an MP
//! and back, so no net turn is known in advance); its jaw angle is the learned mean end jaw
//! of the MP. After the transfer, every grasper within [`PlannerConfig::clear_distance_m`]
//! of a pole or peg, or outside the field of view, moves to its rest with
//! `Untouch(Grasper, Peg)`. Every goal must be
//! reachable (the envelope and the arm's inverse kinematics, a check the assembly supplies);
//! a plan that cannot be made says why in [`PlanReport::fallback_reason`] and the planner
//! decelerates to a stop instead ([`DecelerateToStop`]), which ends in E-Stop as every plan
//! does.
//!
//! **Off the control thread.** Making the plan (the grammar, the goals, every step's
//! executor and its time scaling) takes tens of milliseconds, so [`LongTermPlanner::begin`]
//! does not make it: it returns a [`PlanJob`] holding a snapshot of the planner (task state,
//! poses, velocity, the MPs' onsets at `T_max`) for a worker to run, and until the plan comes
//! the arms hold where they are (or decelerate over [`PlannerConfig::bridge_stop_ms`], 0 by
//! default, and then hold). [`LongTermPlanner::adopt`] then starts the plan's first step from
//! where the arms are, with the velocity and at the phase of the MP under way that it was
//! made for: the plan runs as if made at once, only later, and its time scaling holds. A plan
//! that does not come within [`PlannerConfig::plan_timeout_ms`] is given up and E-Stop
//! latches with the arms at rest. [`LongTermPlanner::start`] still plans at once (benches, tests).
//!
//! **Execution**, one step at a time: the step's arm runs the MP's DMP ([`DmpState`]) from
//! where it is to the goal, pushed away from the poles and the other tool
//! ([`ObstacleConfig`]; poles near the step's start or goal and, at the exchange, the other
//! tool are not obstacles, since the step must reach them); the grammar's companion move (the
//! left grasper bringing the peg to the exchange) is a minimum-jerk line over the step's
//! duration; an arm with nothing to do coasts to a stop from the velocity it had. The first
//! step starts at the executed pose and velocity, so the handover from short-term recovery has
//! no jump in pose or in the driven arm's velocity. A step ends when it has run its duration
//! and settled on its goal, or after [`PlannerConfig::max_duration_factor`] × its duration
//! (reported as not settled). An MP the library has no DMP for runs as a minimum-jerk line.
//!
//! **The chosen model.** Where the library chose another model than the DMP for an MP
//! ([`DmpLibrary::chosen`]: a ProMP, CNMP or TLFSD), that model generates the step's path from
//! where the step starts (for the MP under way: where it began) to the goal, and a DMP fitted
//! to that one path ([`EXECUTOR_RATE_HZ`]) runs it. The model decides the course; the DMP
//! executor gives every model the same obstacle avoidance, resumption part-way, time scaling
//! and velocity hand-over. A path that cannot be fitted (not finite), or that leaves the
//! field of view between a start and a goal inside it, runs the MP's own DMP, and the report
//! names the model that ran.
//!
//! The planner's report is what it did; whether the result is safe is checked elsewhere, from
//! the executed poses ([`crate::safe_state`]).

use std::sync::Arc;

use nalgebra::Vector3;
use patient_core::context::MotionContext;
use patient_core::predictor::{
    DecelerateToStop, LongTermPlanner, PlanBegin, PlanJob, PlanOutcome, PlanReport, PlannedStepReport, PlannerStart,
    PlannerStep, PredictorError,
};
use serde::{Deserialize, Serialize};
use teleop_protocol::pose::{min_jerk, ArmPose, BimanualDelta};
use teleop_protocol::task::{remaining_steps, Grasper, MotionPrimitive, PegBoard, PegState, StepTarget, TRANSFER};
use teleop_protocol::wire::ARM_COUNT;

use crate::dmp::{resample, CartesianDmp, Demonstration, DmpState, NoObstacles, PoseVelocity, Repulsion};
use crate::library::DmpLibrary;
use crate::safe_state::{closest_on_segment, poles};
use crate::shape::ModelKind;
use crate::task_state::{Pole, TaskTracker, TrackerConfig};

/// The rate of the path a chosen model's executor DMP is fitted to (module docs): the model
/// generates at the demonstrations' rate and its path is resampled to this, so that every
/// basis of the DMP has samples under it.
pub const EXECUTOR_RATE_HZ: f64 = 100.0;

/// The rate a chosen model generates its path at before the resampling (the data sets' rate).
const MODEL_RATE_HZ: f64 = 30.0;

/// The DMP that runs a step and the model whose path it follows.
type Executor = (Arc<CartesianDmp>, ModelKind);

/// Khatib's repulsive potential around the poles and the other tool:
/// `a = η (1/d − 1/ρ₀) / d²` away from the nearest point, for `d < ρ₀`, at most `a_max`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ObstacleConfig {
    /// ρ₀: the distance beyond which an obstacle does not push, metres.
    pub influence_m: f64,
    /// η, m³/s².
    pub gain_m3_s2: f64,
    /// The largest push, m/s².
    pub max_acceleration_m_s2: f64,
    /// Poles within this distance (in the board plane) of a step's start or goal are the
    /// step's own and do not push, metres.
    pub own_pole_radius_m: f64,
}

impl Default for ObstacleConfig {
    fn default() -> Self {
        Self { influence_m: 0.010, gain_m3_s2: 2.5e-6, max_acceleration_m_s2: 10.0, own_pole_radius_m: 0.006 }
    }
}

/// `[long_term.primitives]`: how the plan runs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlannerConfig {
    /// A step has settled within this distance of its goal (and below this speed per s), m.
    pub settle_tolerance_m: f64,
    /// A step that has not settled after this many times its duration ends anyway.
    pub max_duration_factor: f64,
    /// An arm with nothing to do slows with this time constant, milliseconds.
    pub coast_time_constant_ms: f64,
    /// Time constant of the executed-velocity estimate handed to the first step, ms.
    pub velocity_time_constant_ms: f64,
    /// A recognized MP older than this is not used, milliseconds.
    pub context_max_age_ms: f64,
    /// After the transfer, a tool nearer than this to a pole or a peg moves to its rest, m.
    pub clear_distance_m: f64,
    /// A step whose goal is nearer than this is reached already (when choosing the step from
    /// the peg's state alone), metres.
    pub reached_m: f64,
    /// A step whose DMP would move faster than this fraction of an envelope speed limit runs
    /// slower (its duration stretched: the same path, within the limits).
    pub speed_margin: f64,
    /// The plan is made off the control thread; until it comes the arms decelerate from
    /// their velocity at `T_max` (the stop's ramp). A plan that has not come after this long
    /// is given up: the stop goes on to its end, and the summary says why. Milliseconds.
    pub plan_timeout_ms: f64,
    /// While the plan is made, the arms decelerate from their executed velocity to rest over
    /// this ramp and then hold, milliseconds; 0 (the default) holds them where they are at
    /// `T_max`, and the plan then starts from there with the velocity it was made for, as if
    /// it had been made at once. A ramp makes the plan start from another pose and velocity
    /// than it was scaled for: 50 ms cost 13 of 180 interruptions an envelope clamp, 300 ms
    /// coasted a tool into the envelope in a 230 ms wait (BENCHMARKS.md, "Planning off the
    /// control thread").
    pub bridge_stop_ms: f64,
    /// In virtual time (`eval`), how long making the plan takes: the loop waits for it this
    /// long, decelerating, as the live loop waits for its planner thread. Milliseconds.
    pub virtual_plan_latency_ms: f64,
    pub obstacles: ObstacleConfig,
}

impl Default for PlannerConfig {
    fn default() -> Self {
        Self {
            settle_tolerance_m: 0.001,
            max_duration_factor: 2.5,
            coast_time_constant_ms: 100.0,
            velocity_time_constant_ms: 20.0,
            context_max_age_ms: 500.0,
            clear_distance_m: 0.015,
            reached_m: 0.003,
            speed_margin: 0.8,
            plan_timeout_ms: 1000.0,
            bridge_stop_ms: 0.0,
            virtual_plan_latency_ms: 36.0,
            obstacles: ObstacleConfig::default(),
        }
    }
}

impl PlannerConfig {
    pub fn validate(&self) -> Result<(), String> {
        let o = &self.obstacles;
        let values = [
            self.settle_tolerance_m,
            self.coast_time_constant_ms,
            self.velocity_time_constant_ms,
            self.context_max_age_ms,
            self.clear_distance_m,
            self.reached_m,
            self.plan_timeout_ms,
            self.bridge_stop_ms,
            self.virtual_plan_latency_ms,
            o.influence_m,
            o.gain_m3_s2,
            o.max_acceleration_m_s2,
            o.own_pole_radius_m,
        ];
        if !values.iter().all(|v| v.is_finite() && *v >= 0.0) {
            return Err("every value must be finite and ≥ 0".into());
        }
        if !(self.speed_margin > 0.0 && self.speed_margin <= 1.0) {
            return Err("speed_margin must be in (0, 1]".into());
        }
        if self.plan_timeout_ms <= self.virtual_plan_latency_ms {
            return Err("plan_timeout_ms must be longer than virtual_plan_latency_ms".into());
        }
        if !(self.max_duration_factor.is_finite() && self.max_duration_factor >= 1.0) {
            return Err("max_duration_factor must be ≥ 1".into());
        }
        Ok(())
    }
}

/// The jaw's settling tolerance per metre of `settle_tolerance_m` (1 mm ↔ 0.01 rad).
const JAW_TOLERANCE_RAD_PER_M: f64 = 10.0;

/// Whether an arm may be sent to a pose (task frame): the assembly checks the envelope and
/// the inverse kinematics.
/// Shared with the plans made off the control thread.
pub type Reachable = Arc<dyn Fn(usize, &ArmPose) -> bool + Send + Sync>;

/// What the planner is built from (shared, read-only).
#[derive(Clone)]
pub struct PlannerParts {
    pub library: Arc<DmpLibrary>,
    pub board: PegBoard,
    pub tracker: TrackerConfig,
    pub planner: PlannerConfig,
    pub arms: teleop_protocol::task::GrasperArms,
    /// `[predictor] long_term_stop_ms`: the fallback's ramp.
    pub stop_ms: f64,
    /// The envelope's speed limits, which every step keeps below (temporal scaling).
    pub speed_limits: SpeedLimits,
    /// The camera's field of view (`[task.safe_state]`): a tool outside it goes to its rest.
    pub field_of_view_m: ([f64; 3], [f64; 3]),
}

/// Speed limits: linear (m/s), angular (rad/s), jaw (rad/s).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SpeedLimits {
    pub linear_m_s: f64,
    pub angular_rad_s: f64,
    pub gripper_rad_s: f64,
}

impl SpeedLimits {
    /// No limit.
    pub const NONE: Self =
        Self { linear_m_s: f64::INFINITY, angular_rad_s: f64::INFINITY, gripper_rad_s: f64::INFINITY };
}

/// Why no plan could be made.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum PlanError {
    #[error("no executed pose was observed before the plan")]
    NoPose,
    #[error("the board has no free {0} pole")]
    NoPole(&'static str),
    #[error("the goal of step {step} ({mp}, arm {arm}) at {goal_m:?} m is outside the envelope or the arm's reach")]
    Unreachable { step: usize, mp: &'static str, arm: usize, goal_m: [f64; 3] },
}

/// One step of a plan: its MP, arm and goal, and the companion's move.
#[derive(Clone, Debug, PartialEq)]
pub struct PlannedStep {
    pub mp: MotionPrimitive,
    pub target: StepTarget,
    pub arm: usize,
    pub goal: ArmPose,
    pub companion: Option<(usize, ArmPose)>,
}

/// A plan and the peg it transfers.
#[derive(Clone, Debug, PartialEq)]
pub struct Plan {
    pub steps: Vec<PlannedStep>,
    /// The peg to end on a target pole (`None`: no transfer was under way).
    pub transfer_peg: Option<usize>,
    /// What it was made from (the task state, the MPs), for the report.
    pub from: String,
}

/// A minimum-jerk move of one arm.
#[derive(Clone, Copy, Debug)]
struct Line {
    start: ArmPose,
    goal: ArmPose,
    duration_s: f64,
}

impl Line {
    fn at(&self, t_s: f64) -> ArmPose {
        self.start.interpolate(&self.goal, min_jerk((t_s / self.duration_s.max(1e-9)).clamp(0.0, 1.0)))
    }
}

/// The step under way.
struct Active {
    index: usize,
    /// The DMP's state, or a line for an MP without one.
    dmp: Option<DmpState>,
    line: Option<Line>,
    companion: Option<(usize, Line)>,
    duration_s: f64,
    elapsed_s: f64,
    /// `elapsed_s` when the step began (a resumed MP begins part-way).
    begun_at_s: f64,
    /// The poles that push this step's tool.
    obstacles: Vec<(Vector3<f64>, Vector3<f64>)>,
    avoid_other_tool: bool,
}

struct Run {
    plan: Plan,
    /// Each step's duration, its DMP's stretched to keep within the speed limits (computed
    /// with the plan, so no step start costs a rollout on the 1 kHz path).
    durations: Vec<f64>,
    /// Each step's executor (module docs; `None`: no DMP, a minimum-jerk line).
    executors: Vec<Option<Executor>>,
    active: Option<Active>,
    commanded: [ArmPose; ARM_COUNT],
    coast_m_s: [Vector3<f64>; ARM_COUNT],
    last_ns: u64,
}

/// The planner (module docs).
pub struct PrimitivePlanner {
    parts: Arc<PlannerParts>,
    reachable: Reachable,
    tracker: Option<TaskTracker>,
    executed: Option<(u64, [ArmPose; ARM_COUNT])>,
    velocity: [PoseVelocity; ARM_COUNT],
    run: Option<Run>,
    fallback: Option<DecelerateToStop>,
    report: Option<PlanReport>,
    /// Why this planner can never plan (its library could not be loaded): every start falls
    /// back to the stop and says this.
    unavailable: Option<String>,
    last_from: Option<String>,
    /// Per arm: the recognized MP, when it began (the context's time) and the executed pose
    /// then: where the MP under way started, which the first step resumes from.
    onsets: [Option<(MotionPrimitive, u64, ArmPose)>; ARM_COUNT],
    /// Waiting for the plan being made off the control thread ([`LongTermPlanner::begin`]).
    waiting: Option<Waiting>,
}

/// While the plan is made off the control thread: the stop from the velocity at `T_max`
/// drives the arms, since `since_ns`.
struct Waiting {
    bridge: DecelerateToStop,
    since_ns: u64,
}

/// A plan made (off the control thread, or at once): the steps, each one's executor and
/// duration.
struct Made {
    plan: Plan,
    durations: Vec<f64>,
    executors: Vec<Option<Executor>>,
    /// When it was planned from (`T_max`): the MP under way is resumed at its phase then,
    /// however long the plan took to come (the arms waited, they did not go on with it).
    planned_ns: u64,
    /// The executed velocity it was planned with (every step's time scaling assumes it): the
    /// first step starts with it.
    velocity: [PoseVelocity; ARM_COUNT],
}

/// What the job made: the plan, or why it could not be made.
type MadeOutcome = Result<Made, String>;

/// The plan as a [`PlanJob`]: a snapshot of the planner (its task state, poses, velocity and
/// the MPs' onsets at `T_max`, sharing the library) and the start.
struct PrimitivePlanJob {
    planner: PrimitivePlanner,
    start: PlannerStart,
}

impl PlanJob for PrimitivePlanJob {
    fn run(self: Box<Self>) -> PlanOutcome {
        let made: MadeOutcome = self.planner.make(&self.start).map_err(|e| e.to_string());
        Box::new(made)
    }
}

impl PrimitivePlanner {
    pub fn new(parts: Arc<PlannerParts>, reachable: Reachable) -> Self {
        Self {
            unavailable: None,
            last_from: None,
            onsets: [None; ARM_COUNT],
            parts,
            reachable,
            tracker: None,
            executed: None,
            velocity: [PoseVelocity::default(); ARM_COUNT],
            run: None,
            fallback: None,
            report: None,
            waiting: None,
        }
    }

    /// What a plan made elsewhere needs of this planner: its task state, poses, velocity and
    /// onsets, sharing its parts; no run, no report.
    fn snapshot(&self) -> Self {
        Self {
            tracker: self.tracker.clone(),
            executed: self.executed,
            velocity: self.velocity,
            onsets: self.onsets,
            ..Self::new(Arc::clone(&self.parts), Arc::clone(&self.reachable))
        }
    }

    /// A planner that always stops, saying `why` (for example, its library did not load).
    pub fn unavailable(parts: Arc<PlannerParts>, why: String) -> Self {
        Self { unavailable: Some(why), ..Self::new(parts, Arc::new(|_, _| false)) }
    }

    /// The planner's task state (its belief; the safe state is checked elsewhere).
    pub fn tracker(&self) -> Option<&TaskTracker> {
        self.tracker.as_ref()
    }

    /// The plan from the current task state, MPs and poses (module docs).
    pub fn plan(&self, context: Option<&MotionContext>, now_ns: u64) -> Result<Plan, PlanError> {
        let (Some(tracker), Some((_, tools))) = (&self.tracker, self.executed) else { return Err(PlanError::NoPose) };
        let p = &self.parts;
        let max_age_ns = (p.planner.context_max_age_ms * 1e6) as u64;
        let mps = context.and_then(|c| c.fresh_at(now_ns, max_age_ns)).map(|c| c.arms.map(|a| a.mp));
        let (steps, state) = self.steps_under_way(tracker, mps, tracker.peg_state(), &tools);
        let steps = self.with_approach(tracker, steps, &tools);
        let mut poses = tools;
        let mut out = Vec::new();
        let (mut source, mut destination) = (None, None);
        for s in steps {
            let need_source = matches!(s.target, StepTarget::PegOnSource | StepTarget::PegLifted);
            if need_source && source.is_none() {
                source = Some(tracker.source_pole(s.grasper).ok_or(PlanError::NoPole("source"))?);
            }
            if s.target == StepTarget::TargetPole && destination.is_none() {
                destination = Some(tracker.destination_pole(s.grasper).ok_or(PlanError::NoPole("target"))?);
            }
            let (src, dst) = (source.unwrap_or(0), destination.unwrap_or(0));
            let arm = p.arms.arm(s.grasper);
            let goal = self.goal(s.mp, s.target, s.grasper, src, dst, &poses[arm]);
            let companion = s.companion.map(|(g, target)| {
                let a = p.arms.arm(g);
                let mut to = poses[a];
                if let Some(pos) = p.board.position(target, g, src, dst) {
                    to.position_m = pos;
                }
                (a, to)
            });
            poses[arm] = goal;
            if let Some((a, to)) = companion {
                poses[a] = to;
            }
            out.push(PlannedStep { mp: s.mp, target: s.target, arm, goal, companion });
        }
        self.clear_moves(tracker, &mut poses, &mut out);
        for (i, s) in out.iter().enumerate() {
            let goals = std::iter::once((s.arm, s.goal)).chain(s.companion);
            if let Some((arm, goal)) = goals.into_iter().find(|(a, g)| !(self.reachable)(*a, g)) {
                let goal_m = goal.position_m.into();
                return Err(PlanError::Unreachable { step: i, mp: s.mp.label(), arm, goal_m });
            }
        }
        let held = tracker.current_index().filter(|&i| tracker.pegs()[i].pole.is_none());
        let transfer_peg = match state {
            PegState::OnTarget => None,
            _ if out.is_empty() => None,
            _ => held.or_else(|| source.and_then(|s| tracker.peg_on(Pole::Source(s)))),
        };
        let from = format!(
            "peg {state:?}, MPs {}, source pole {source:?}, target pole {destination:?}",
            mps.map_or("none".into(), |m| format!("{:?}", m.map(|x| x.label())))
        );
        Ok(Plan { steps: out, transfer_peg, from })
    }

    /// The grammar's steps from the step under way (module docs), and the peg state they
    /// start from (a peg on its target pole with a new transfer's MP under way: the new
    /// transfer's peg is on its source pole).
    fn steps_under_way(
        &self,
        tracker: &TaskTracker,
        mps: Option<[MotionPrimitive; ARM_COUNT]>,
        state: PegState,
        tools: &[ArmPose; ARM_COUNT],
    ) -> (&'static [teleop_protocol::task::Step], PegState) {
        let arms = self.parts.arms;
        let states: &[PegState] =
            if state == PegState::OnTarget { &[PegState::OnSource, PegState::OnTarget] } else { &[state] };
        if let Some(mps) = mps {
            let mut order: Vec<usize> = (0..ARM_COUNT).filter(|&a| mps[a] != MotionPrimitive::Idle).collect();
            order.extend((0..ARM_COUNT).filter(|&a| mps[a] == MotionPrimitive::Idle));
            for &st in states {
                for &a in &order {
                    if let Some(steps) = remaining_steps(mps[a], arms.grasper(a), st).filter(|s| !s.is_empty()) {
                        return (steps, st);
                    }
                }
            }
        }
        if matches!(state, PegState::OnSource | PegState::OnTarget) {
            return (&[], state);
        }
        let (src, dst) = (tracker.source_pole(Grasper::Left).unwrap_or(0), tracker.destination_pole(Grasper::Right));
        let first = TRANSFER.iter().position(|s| {
            let at = tools[arms.arm(s.grasper)].position_m;
            let goal = self.parts.board.position(s.target, s.grasper, src, dst.unwrap_or(0));
            s.before == state && goal.is_none_or(|g| (g - at).norm() > self.parts.planner.reached_m)
        });
        let i = first.or_else(|| TRANSFER.iter().position(|s| s.before == state));
        (i.map_or(&[], |i| &TRANSFER[i..]), state)
    }

    /// A Grasp or Release moves only the jaw, where the approach before it ended; when short-term
    /// recovery has taken the tool away from there, the approach (the grammar's step before,
    /// of the same grasper toward the same target) runs again first, so the jaw closes or
    /// opens where it should.
    fn with_approach(
        &self,
        tracker: &TaskTracker,
        steps: &'static [teleop_protocol::task::Step],
        tools: &[ArmPose; ARM_COUNT],
    ) -> &'static [teleop_protocol::task::Step] {
        let (Some(first), Some(i)) = (steps.first(), TRANSFER.len().checked_sub(steps.len())) else { return steps };
        let jaw_only = matches!(first.mp, MotionPrimitive::GraspGrasperPeg | MotionPrimitive::ReleaseGrasperPeg);
        let Some(before) = i.checked_sub(1).map(|b| &TRANSFER[b]) else { return steps };
        if !jaw_only || before.grasper != first.grasper || before.target != first.target || TRANSFER[i] != *first {
            return steps;
        }
        let src = tracker.source_pole(Grasper::Left).unwrap_or(0);
        let dst = tracker.destination_pole(first.grasper).unwrap_or(0);
        let at = tools[self.parts.arms.arm(first.grasper)].position_m;
        match self.parts.board.position(first.target, first.grasper, src, dst) {
            Some(goal) if (goal - at).norm() > self.parts.planner.reached_m => &TRANSFER[i - 1..],
            _ => steps,
        }
    }

    /// A step's goal: the board's position, the arm's orientation, the MP's learned end jaw.
    fn goal(
        &self,
        mp: MotionPrimitive,
        target: StepTarget,
        g: Grasper,
        src: usize,
        dst: usize,
        from: &ArmPose,
    ) -> ArmPose {
        let mut goal = *from;
        if let Some(p) = self.parts.board.position(target, g, src, dst) {
            goal.position_m = p;
        }
        if let Some(dmp) = self.parts.library.by_mp.get(&mp) {
            goal.gripper_rad = dmp.mean_goal.gripper_rad;
        }
        goal
    }

    /// Each tool that ends near a pole or a peg, or outside the field of view, moves to its rest.
    fn clear_moves(&self, tracker: &TaskTracker, poses: &mut [ArmPose; ARM_COUNT], out: &mut Vec<PlannedStep>) {
        let p = &self.parts;
        for arm in 0..ARM_COUNT {
            let at = poses[arm].position_m;
            let near_pole = poles(&p.board)
                .any(|(a, b)| (closest_on_segment(&at, &a, &b) - at).norm() < p.planner.clear_distance_m);
            let near_peg = tracker.pegs().iter().any(|q| (q.position_m - at).norm() < p.planner.clear_distance_m);
            let (lo, hi) = p.field_of_view_m;
            let outside = (0..3).any(|i| !(lo[i]..=hi[i]).contains(&at[i]));
            if !(near_pole || near_peg || outside) {
                continue;
            }
            let g = p.arms.grasper(arm);
            let mp = MotionPrimitive::UntouchGrasperPeg;
            let goal = self.goal(mp, StepTarget::Rest, g, 0, 0, &poses[arm]);
            poses[arm] = goal;
            out.push(PlannedStep { mp, target: StepTarget::Rest, arm, goal, companion: None });
        }
    }

    /// Starts step `index` of the run from the commanded poses; the first step resumes the
    /// MP under way from where it began, when the arm's recognized MP is the step's, at its
    /// phase at `phase_ns` (`now_ns` but for a plan made off the control thread: when it was
    /// planned).
    fn begin_step(&self, run: &Run, index: usize, velocity: PoseVelocity, phase_ns: u64) -> Active {
        let p = &self.parts;
        let s = &run.plan.steps[index];
        let from = run.commanded[s.arm];
        let dmp = run.executors.get(index).and_then(|e| e.as_ref()).map(|(d, _)| d.as_ref());
        let resume = self.resumed(index, s, phase_ns);
        let duration_s = run.durations.get(index).copied().unwrap_or(1.0);
        // A resumed DMP is that far into its (scaled) duration.
        let begun_at_s = match (dmp, resume) {
            (Some(d), Some((_, e))) => (e * duration_s / d.duration_s).min(duration_s),
            _ => 0.0,
        };
        let own = |c: &Vector3<f64>| {
            let flat = |v: &Vector3<f64>| Vector3::new(v.x, v.y, 0.0);
            [from.position_m, s.goal.position_m]
                .iter()
                .any(|e| (flat(c) - flat(e)).norm() < p.planner.obstacles.own_pole_radius_m)
        };
        Active {
            index,
            dmp: dmp.map(|d| match resume {
                Some((o, _)) => d.resume_state(&o, &from, &velocity, &s.goal, begun_at_s, duration_s),
                None => d.start_state_over(&from, &velocity, &s.goal, duration_s),
            }),
            line: dmp.is_none().then_some(Line { start: from, goal: s.goal, duration_s }),
            companion: s.companion.map(|(a, to)| {
                let line = Line { start: run.commanded[a], goal: to, duration_s };
                (a, Line { duration_s: duration_s.max(self.line_duration(&line)), ..line })
            }),
            duration_s,
            elapsed_s: begun_at_s,
            begun_at_s,
            obstacles: poles(&p.board).filter(|(a, _)| !own(a)).collect(),
            avoid_other_tool: s.target != StepTarget::Exchange && s.companion.is_none(),
        }
    }

    /// Where the MP under way began and how long ago, when step `index` is its resumption.
    fn resumed(&self, index: usize, s: &PlannedStep, now_ns: u64) -> Option<(ArmPose, f64)> {
        self.onsets[s.arm]
            .filter(|(mp, _, _)| index == 0 && *mp == s.mp)
            .map(|(_, onset_ns, origin)| (origin, now_ns.saturating_sub(onset_ns) as f64 / 1e9))
    }

    /// Every step's executor and duration (module docs: within the speed limits), each step
    /// starting where the plan has its arm by then (the first from the executed pose and
    /// velocity).
    fn prepare(&self, plan: &Plan, executed: &[ArmPose; ARM_COUNT], now_ns: u64) -> (Vec<f64>, Vec<Option<Executor>>) {
        let mut at = *executed;
        let (mut durations, mut executors) = (Vec::with_capacity(plan.steps.len()), Vec::new());
        for (i, s) in plan.steps.iter().enumerate() {
            let velocity = if i == 0 { self.velocity[s.arm] } else { PoseVelocity::default() };
            let (origin, elapsed) = self.resumed(i, s, now_ns).unwrap_or((at[s.arm], 0.0));
            let executor = self.executor(s.mp, &origin, &s.goal);
            let duration = executor.as_ref().map_or(1.0, |(d, _)| {
                d.duration_s * self.time_scale(d, &origin, &at[s.arm], &velocity, &s.goal, elapsed)
            });
            durations.push(duration);
            executors.push(executor);
            at[s.arm] = s.goal;
            if let Some((a, to)) = s.companion {
                at[a] = to;
            }
        }
        (durations, executors)
    }

    /// The DMP that runs `mp` from `origin` to `goal`: the MP's own, or one fitted to the
    /// chosen model's path (module docs).
    fn executor(&self, mp: MotionPrimitive, origin: &ArmPose, goal: &ArmPose) -> Option<Executor> {
        let lib = &self.parts.library;
        let dmp = lib.by_mp.get(&mp)?;
        let kind = lib.chosen(mp);
        let own = Some((Arc::clone(dmp), ModelKind::Dmp));
        let Some(model) = lib.model(mp, kind).filter(|_| kind != ModelKind::Dmp) else { return own };
        let frames = ((dmp.duration_s * MODEL_RATE_HZ).round() as usize + 1).max(8);
        let path = model.path(origin, goal, frames);
        let (lo, hi) = self.parts.field_of_view_m;
        let inside = |p: &ArmPose| (0..3).all(|i| (lo[i]..=hi[i]).contains(&p.position_m[i]));
        // A path that leaves the field of view between a start and a goal inside it is not
        // the MP the model was shown: the DMP runs instead.
        let strays = inside(origin) && inside(goal) && !path.iter().all(inside);
        if path.len() < 2 || !path.iter().all(ArmPose::is_finite) || strays {
            return own;
        }
        let fine = ((dmp.duration_s * EXECUTOR_RATE_HZ).round() as usize + 1).max(frames);
        let mut path = resample(&path, fine);
        // A jaw opens or closes within an MP: it stays between its start and its goal (a
        // learned jaw channel that overshot pinned the jaw at its range's end, counted as
        // envelope clamps).
        let (j0, j1) = (origin.gripper_rad.min(goal.gripper_rad), origin.gripper_rad.max(goal.gripper_rad));
        for p in &mut path {
            p.gripper_rad = p.gripper_rad.clamp(j0, j1);
        }
        let rate_hz = (fine - 1) as f64 / dmp.duration_s;
        match CartesianDmp::learn(dmp.cfg.clone(), &[Demonstration { poses: &path, rate_hz }]) {
            Ok(d) => Some((Arc::new(d), kind)),
            Err(_) => own,
        }
    }

    /// The shortest duration of a minimum-jerk line within the speed limits' margin (its peak
    /// speed is 1.875 × distance / duration).
    fn line_duration(&self, line: &Line) -> f64 {
        let p = &self.parts;
        let l = p.speed_limits;
        let m = p.planner.speed_margin;
        let d = [
            (line.goal.position_m - line.start.position_m).norm() / (l.linear_m_s * m),
            line.start.orientation.angle_to(&line.goal.orientation) / (l.angular_rad_s * m),
            (line.goal.gripper_rad - line.start.gripper_rad).abs() / (l.gripper_rad_s * m),
        ];
        1.875 * d.into_iter().fold(0.0, f64::max)
    }

    /// How much slower than learned a step must run to keep within the speed limits: its
    /// rollout without obstacles (approximate forcing, 2 ms steps, over 1.5 × its duration,
    /// where the peaks are) and its peak speeds against the limits' margin.
    fn time_scale(
        &self,
        dmp: &CartesianDmp,
        origin: &ArmPose,
        from: &ArmPose,
        velocity: &PoseVelocity,
        goal: &ArmPose,
        elapsed_s: f64,
    ) -> f64 {
        let p = &self.parts;
        let mut state = dmp.resume_state(origin, from, velocity, goal, elapsed_s, dmp.duration_s).approximate();
        let mut peak = [0.0f64; 3];
        let steps = (p.planner.max_duration_factor.min(1.5) * dmp.duration_s / 2e-3).ceil() as usize;
        for _ in 0..steps {
            state.step(dmp, 2e-3, &NoObstacles);
            let v = state.velocity();
            let now = [v.linear_m_s.norm(), v.angular_rad_s.norm(), v.gripper_rad_s.abs()];
            for i in 0..3 {
                peak[i] = peak[i].max(now[i]);
            }
        }
        let l = p.speed_limits;
        let limits = [l.linear_m_s, l.angular_rad_s, l.gripper_rad_s].map(|x| x * p.planner.speed_margin);
        (0..3).map(|i| peak[i] / limits[i]).fold(1.0, f64::max).min(10.0)
    }

    /// The plan from the task state now, with every step's executor and duration.
    fn make(&self, start: &PlannerStart) -> Result<Made, PlanError> {
        let plan = self.plan(start.context.as_ref(), start.now_ns)?;
        let Some((_, executed)) = self.executed else { return Err(PlanError::NoPose) };
        let (durations, executors) = self.prepare(&plan, &executed, start.now_ns);
        Ok(Made { plan, durations, executors, planned_ns: start.now_ns, velocity: self.velocity })
    }

    /// Makes the plan and starts its first step; the report's steps.
    fn start_plan(&mut self, start: &PlannerStart) -> Result<Vec<PlannedStepReport>, PlanError> {
        let made = self.make(start)?;
        self.run_made(made, start.now_ns)
    }

    /// Starts a plan's first step at `now_ns` from the executed poses and velocity now
    /// (for a plan made off the control thread, where the arms are when it came); the
    /// report's steps.
    fn run_made(&mut self, made: Made, now_ns: u64) -> Result<Vec<PlannedStepReport>, PlanError> {
        let Some((_, executed)) = self.executed else { return Err(PlanError::NoPose) };
        let Made { plan, durations, executors, planned_ns, velocity } = made;
        self.last_from = Some(plan.from.clone());
        let steps = plan
            .steps
            .iter()
            .zip(&executors)
            .map(|(s, e)| PlannedStepReport {
                mp: s.mp.label(),
                arm: s.arm,
                model: e.as_ref().map_or("min_jerk", |(_, k)| k.name()),
                goal_m: s.goal.position_m.into(),
                ran_s: None,
                settled: None,
            })
            .collect();
        let mut run = Run {
            plan,
            durations,
            executors,
            active: None,
            commanded: executed,
            coast_m_s: velocity.map(|v| v.linear_m_s),
            last_ns: now_ns,
        };
        if !run.plan.steps.is_empty() {
            let arm = run.plan.steps[0].arm;
            run.coast_m_s[arm] = Vector3::zeros();
            run.active = Some(self.begin_step(&run, 0, velocity[arm], planned_ns));
        }
        self.run = Some(run);
        Ok(steps)
    }

    /// The report of a plan that started (its steps, what it was made from) or, when it could
    /// not be made, why; then the stop `stop` makes runs in its place.
    fn settle_report(
        &mut self,
        planned: Result<Vec<PlannedStepReport>, String>,
        stop: impl FnOnce() -> Result<DecelerateToStop, PredictorError>,
    ) -> Result<(), PredictorError> {
        let report = self.report.get_or_insert_with(PlanReport::default);
        match planned {
            Ok(steps) => {
                report.steps = steps;
                report.from = self.last_from.take();
            }
            Err(e) => {
                report.fallback_reason = Some(e);
                self.fallback = Some(stop()?);
            }
        }
        Ok(())
    }

    /// While the plan is being made: the stop's step (never the end: the plan is awaited),
    /// until `plan_timeout_ms`; then the plan is given up and the stop runs to its end.
    fn bridge_step(&mut self, now_ns: u64) -> Option<Result<PlannerStep, PredictorError>> {
        let w = self.waiting.as_mut()?;
        let waited_ms = now_ns.saturating_sub(w.since_ns) as f64 / 1e6;
        if waited_ms < self.parts.planner.plan_timeout_ms {
            return Some(w.bridge.step(now_ns).map(|s| PlannerStep { safe_state_reached: false, ..s }));
        }
        let w = self.waiting.take()?;
        if let Some(r) = self.report.as_mut() {
            r.fallback_reason = Some(format!("no plan came within {} ms", self.parts.planner.plan_timeout_ms));
        }
        self.fallback = Some(w.bridge);
        None
    }

    /// The velocity estimate from consecutive executed poses.
    fn update_velocity(&mut self, dt_s: f64, from: &[ArmPose; ARM_COUNT], to: &[ArmPose; ARM_COUNT]) {
        let beta = (dt_s / (self.parts.planner.velocity_time_constant_ms * 1e-3).max(1e-9)).min(1.0);
        for a in 0..ARM_COUNT {
            let v = &mut self.velocity[a];
            let lin = (to[a].position_m - from[a].position_m) / dt_s;
            let ang = (to[a].orientation * from[a].orientation.inverse()).scaled_axis() / dt_s;
            let jaw = (to[a].gripper_rad - from[a].gripper_rad) / dt_s;
            v.linear_m_s += (lin - v.linear_m_s) * beta;
            v.angular_rad_s += (ang - v.angular_rad_s) * beta;
            v.gripper_rad_s += (jaw - v.gripper_rad_s) * beta;
        }
    }

    /// One iteration of the run: the active step's arm, its companion, the others coasting.
    fn advance(&mut self, now_ns: u64) -> Result<PlannerStep, PredictorError> {
        let parts = Arc::clone(&self.parts);
        let Some(mut run) = self.run.take() else { return Err(PredictorError::Failed("no plan was started".into())) };
        let dt_s = now_ns.saturating_sub(run.last_ns) as f64 / 1e9;
        run.last_ns = now_ns;
        let mut next = run.commanded;
        let mut driven = [false; ARM_COUNT];
        let mut finished = None;
        if let Some(act) = run.active.as_mut() {
            let step = &run.plan.steps[act.index];
            driven[step.arm] = true;
            act.elapsed_s += dt_s;
            let other = (step.arm + 1) % ARM_COUNT;
            let push = Push {
                cfg: &parts.planner.obstacles,
                poles: &act.obstacles,
                other_tool: act.avoid_other_tool.then_some(run.commanded[other].position_m),
            };
            let executor = run.executors.get(act.index).and_then(|e| e.as_ref());
            let (pose, settled) = match (&mut act.dmp, &act.line, executor) {
                (Some(state), _, Some((dmp, _))) => {
                    let pose = state.step(dmp, dt_s, &push);
                    // The jaw settles too, so the next step starts from rest as it was planned.
                    let jaw_tol = parts.planner.settle_tolerance_m * JAW_TOLERANCE_RAD_PER_M;
                    let jaw_settled = (pose.gripper_rad - step.goal.gripper_rad).abs() < jaw_tol
                        && state.velocity().gripper_rad_s.abs() < jaw_tol;
                    (pose, state.settled(parts.planner.settle_tolerance_m) && jaw_settled)
                }
                (_, Some(line), _) => {
                    let t = act.elapsed_s - act.begun_at_s;
                    (line.at(t), t >= line.duration_s)
                }
                _ => (run.commanded[step.arm], true),
            };
            next[step.arm] = pose;
            if let Some((a, line)) = &act.companion {
                driven[*a] = true;
                next[*a] = line.at(act.elapsed_s - act.begun_at_s);
            }
            let companion_done =
                act.companion.as_ref().is_none_or(|(_, l)| act.elapsed_s - act.begun_at_s >= l.duration_s);
            let done = act.elapsed_s >= act.duration_s && settled && companion_done;
            if done || act.elapsed_s >= parts.planner.max_duration_factor * act.duration_s {
                finished = Some((act.index, act.elapsed_s, done));
            }
        }
        let decay = (-dt_s / (parts.planner.coast_time_constant_ms * 1e-3).max(1e-9)).exp();
        for a in (0..ARM_COUNT).filter(|&a| !driven[a]) {
            next[a].position_m += run.coast_m_s[a] * dt_s;
            run.coast_m_s[a] *= decay;
        }
        let mut delta = BimanualDelta::zero();
        for a in 0..ARM_COUNT {
            delta.arms[a] = run.commanded[a].delta_to(&next[a]);
        }
        run.commanded = next;
        let end = self.after_step(&mut run, finished, now_ns);
        self.run = Some(run);
        Ok(PlannerStep { delta, safe_state_reached: end })
    }

    /// Records a finished step and begins the next; whether the plan is over.
    fn after_step(&mut self, run: &mut Run, finished: Option<(usize, f64, bool)>, now_ns: u64) -> bool {
        if let Some((index, ran_s, settled)) = finished {
            let velocity = run.active.as_ref().and_then(|a| Some(a.dmp.as_ref()?.velocity()));
            if let Some(r) = self.report.as_mut().and_then(|r| r.steps.get_mut(index)) {
                r.ran_s = Some(ran_s);
                r.settled = Some(settled);
            }
            run.active = None;
            if index + 1 < run.plan.steps.len() {
                let next_arm = run.plan.steps[index + 1].arm;
                let same_arm = run.plan.steps[index].arm == next_arm;
                let v = if same_arm { velocity.unwrap_or_default() } else { PoseVelocity::default() };
                run.active = Some(self.begin_step(run, index + 1, v, now_ns));
            }
        }
        // The plan is over once no step is left and every coasting arm has come to rest.
        let resting = run.coast_m_s.iter().all(|v| v.norm() < self.parts.planner.settle_tolerance_m);
        let over = run.active.is_none() && resting;
        if over {
            if let Some(r) = self.report.as_mut() {
                r.ended_ns.get_or_insert(now_ns);
            }
        }
        over
    }
}

/// The obstacles of one iteration.
struct Push<'a> {
    cfg: &'a ObstacleConfig,
    poles: &'a [(Vector3<f64>, Vector3<f64>)],
    other_tool: Option<Vector3<f64>>,
}

impl Repulsion for Push<'_> {
    fn acceleration(&self, p: &Vector3<f64>, _velocity: &Vector3<f64>) -> Vector3<f64> {
        let c = self.cfg;
        let away = |from: Vector3<f64>| {
            let d_vec = p - from;
            let d = d_vec.norm();
            if d >= c.influence_m || d < 1e-6 {
                return Vector3::zeros();
            }
            d_vec / d * (c.gain_m3_s2 * (1.0 / d - 1.0 / c.influence_m) / (d * d))
        };
        let mut a: Vector3<f64> = self.poles.iter().map(|(b, t)| away(closest_on_segment(p, b, t))).sum();
        if let Some(o) = self.other_tool {
            a += away(o);
        }
        let n = a.norm();
        if n > c.max_acceleration_m_s2 {
            a *= c.max_acceleration_m_s2 / n;
        }
        a
    }
}

impl LongTermPlanner for PrimitivePlanner {
    fn name(&self) -> &'static str {
        "primitives"
    }

    fn start(&mut self, start: &PlannerStart) -> Result<(), PredictorError> {
        self.run = None;
        self.fallback = None;
        self.waiting = None;
        let planned = match &self.unavailable {
            Some(why) => Err(why.clone()),
            None => self.start_plan(start).map_err(|e| e.to_string()),
        };
        self.report = Some(PlanReport { planner: "primitives", started_ns: start.now_ns, ..PlanReport::default() });
        let stop_ms = self.parts.stop_ms;
        self.settle_report(planned, || {
            let mut stop = DecelerateToStop::new(stop_ms);
            stop.start(start).map(|()| stop)
        })
    }

    /// Defers the plan to a job (module docs), decelerating until it comes; a planner that
    /// cannot plan stops at once.
    fn begin(&mut self, start: &PlannerStart) -> Result<PlanBegin, PredictorError> {
        if self.unavailable.is_some() {
            return self.start(start).map(|()| PlanBegin::Started);
        }
        self.run = None;
        self.fallback = None;
        // The bridge continues the executed motion (the planner's own estimate, from the
        // setpoints, within the envelope's speed limits), not the commanded one: short-term
        // predictions may have commanded more than the envelope let through.
        let executed = PlannerStart { velocity_m_s: self.velocity.map(|v| v.linear_m_s), ..*start };
        let mut bridge = DecelerateToStop::new(self.parts.planner.bridge_stop_ms);
        bridge.start(&executed)?;
        self.waiting = Some(Waiting { bridge, since_ns: start.now_ns });
        self.report = Some(PlanReport { planner: "primitives", started_ns: start.now_ns, ..PlanReport::default() });
        Ok(PlanBegin::Deferred(Box::new(PrimitivePlanJob { planner: self.snapshot(), start: *start })))
    }

    /// The plan made off the control thread: its first step starts now from where the arms
    /// are; a plan that could not be made leaves the stop running to its end, saying why.
    fn adopt(&mut self, outcome: PlanOutcome, now_ns: u64) -> Result<(), PredictorError> {
        let Some(w) = self.waiting.take() else {
            return Err(PredictorError::Failed("a plan came that was not awaited".into()));
        };
        let made = outcome
            .downcast::<MadeOutcome>()
            .map_err(|_| PredictorError::Failed("the plan handed over is not a primitives plan".into()))?;
        let planned = (*made).and_then(|m| self.run_made(m, now_ns).map_err(|e| e.to_string()));
        self.report.get_or_insert_with(PlanReport::default).adopted_ns = Some(now_ns);
        self.settle_report(planned, || Ok(w.bridge))
    }

    fn step(&mut self, now_ns: u64) -> Result<PlannerStep, PredictorError> {
        if let Some(bridged) = self.bridge_step(now_ns) {
            return bridged;
        }
        if let Some(stop) = self.fallback.as_mut() {
            let s = stop.step(now_ns)?;
            if s.safe_state_reached {
                if let Some(r) = self.report.as_mut() {
                    r.ended_ns.get_or_insert(now_ns);
                }
            }
            return Ok(s);
        }
        self.advance(now_ns)
    }

    fn observe_executed(&mut self, now_ns: u64, poses: &[ArmPose; ARM_COUNT], context: Option<&MotionContext>) {
        if !poses.iter().all(ArmPose::is_finite) {
            return;
        }
        if let Some(c) = context {
            for a in 0..ARM_COUNT {
                let mp = c.arms[a].mp;
                if self.onsets[a].is_none_or(|(m, _, _)| m != mp) {
                    self.onsets[a] = Some((mp, c.time_ns.min(now_ns), poses[a]));
                }
            }
        }
        if let Some((t, prev)) = self.executed {
            let dt_s = now_ns.saturating_sub(t) as f64 / 1e9;
            if dt_s > 0.0 {
                self.update_velocity(dt_s, &prev, poses);
            }
        }
        self.executed = Some((now_ns, *poses));
        let p = &self.parts;
        let velocity = self.velocity.map(|v| v.linear_m_s);
        let tracker =
            self.tracker.get_or_insert_with(|| TaskTracker::new(p.tracker.clone(), p.board.clone(), p.arms, *poses));
        tracker.observe(poses, &velocity);
    }

    fn report(&self) -> Option<PlanReport> {
        self.report.clone()
    }

    fn holds_peg(&self, arm: usize) -> bool {
        self.tracker.as_ref().is_some_and(|t| t.pegs().iter().any(|p| p.held_by.get(arm).copied().unwrap_or(false)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dmp::{Demonstration, DmpConfig};
    use crate::safe_state::{check, SafeStateConfig};
    use nalgebra::UnitQuaternion;
    use patient_core::context::ArmActivity;
    use teleop_protocol::task::GrasperArms;

    const MS: u64 = 1_000_000;

    /// The jaw at the end of each MP, as the synthetic demonstrations close and open it.
    fn end_jaw(mp: MotionPrimitive) -> f64 {
        use MotionPrimitive as M;
        match mp {
            M::TouchGrasperPeg | M::ReleaseGrasperPeg => 0.95,
            M::GraspGrasperPeg | M::UntouchPegPole | M::TouchPegPole => 0.15,
            _ => 0.5,
        }
    }

    /// A library of one DMP per MP from minimum-jerk reaches in four directions (synthetic;
    /// Grasp and Release only move the jaw).
    fn library() -> DmpLibrary {
        let mut lib = DmpLibrary::default();
        for mp in MotionPrimitive::ALL.into_iter().skip(1) {
            let demos: Vec<Vec<ArmPose>> = (0..4)
                .map(|k| {
                    let still = matches!(mp, MotionPrimitive::GraspGrasperPeg | MotionPrimitive::ReleaseGrasperPeg);
                    let reach = if still { Vector3::zeros() } else { Vector3::new(0.02, 0.0, 0.005) };
                    let dir = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), k as f64 * 1.3) * reach;
                    let a = ArmPose {
                        position_m: Vector3::zeros(),
                        orientation: UnitQuaternion::identity(),
                        gripper_rad: 0.5,
                    };
                    let b = ArmPose { position_m: dir, gripper_rad: end_jaw(mp), ..a };
                    (0..31).map(|i| a.interpolate(&b, min_jerk(i as f64 / 30.0))).collect()
                })
                .collect();
            let d: Vec<Demonstration> = demos.iter().map(|p| Demonstration { poses: p, rate_hz: 30.0 }).collect();
            lib.by_mp.insert(mp, Arc::new(crate::dmp::CartesianDmp::learn(DmpConfig::default(), &d).unwrap()));
        }
        lib
    }

    fn parts() -> Arc<PlannerParts> {
        Arc::new(PlannerParts {
            library: Arc::new(library()),
            board: PegBoard::default(),
            tracker: TrackerConfig::default(),
            planner: PlannerConfig::default(),
            arms: GrasperArms::default(),
            stop_ms: 300.0,
            speed_limits: SpeedLimits::NONE,
            field_of_view_m: ([-1.0; 3], [1.0; 3]),
        })
    }

    fn rest_poses(board: &PegBoard) -> [ArmPose; ARM_COUNT] {
        let arms = GrasperArms::default();
        std::array::from_fn(|a| ArmPose {
            position_m: board.position(StepTarget::Rest, arms.grasper(a), 0, 0).unwrap(),
            orientation: UnitQuaternion::identity(),
            gripper_rad: 0.5,
        })
    }

    fn context(now_ns: u64, right: MotionPrimitive, left: MotionPrimitive) -> MotionContext {
        let act = |mp| ArmActivity { mp, confidence: 0.9 };
        MotionContext { time_ns: now_ns, arms: [act(right), act(left)] }
    }

    /// Runs the planner from `poses` in closed loop (its deltas applied, the poses observed)
    /// with a judge tracker beside it; returns the final poses, the judge, the deltas.
    fn run(
        planner: &mut PrimitivePlanner,
        mut poses: [ArmPose; ARM_COUNT],
        mut t: u64,
        ctx: Option<MotionContext>,
    ) -> ([ArmPose; ARM_COUNT], TaskTracker, Vec<BimanualDelta>, u64) {
        let p = parts();
        let mut judge = TaskTracker::new(p.tracker.clone(), p.board.clone(), p.arms, poses);
        let v0 = [Vector3::zeros(); ARM_COUNT];
        // The surgeon reaches for source pole 2 with the left grasper for 300 ms.
        let target = crate::task_state::grasp_point(&p.board, Pole::Source(2));
        for _ in 0..300 {
            t += MS;
            poses[1].position_m += (target - poses[1].position_m) * 0.004;
            poses[1].gripper_rad = 0.9;
            planner.observe_executed(t, &poses, ctx.as_ref());
            judge.observe(&poses, &v0);
        }
        planner.start(&PlannerStart { now_ns: t, velocity_m_s: v0, context: ctx }).unwrap();
        let mut deltas = Vec::new();
        for _ in 0..120_000 {
            t += MS;
            let s = planner.step(t).unwrap();
            for a in 0..ARM_COUNT {
                poses[a] = poses[a].apply(&s.delta.arms[a]);
            }
            deltas.push(s.delta);
            planner.observe_executed(t, &poses, ctx.as_ref());
            judge.observe(&poses, &v0);
            if s.safe_state_reached {
                break;
            }
        }
        (poses, judge, deltas, t)
    }

    #[test]
    fn a_touch_under_way_is_completed_to_a_safe_state_that_the_checker_confirms() {
        let board = PegBoard::default();
        let mut planner = PrimitivePlanner::new(parts(), Arc::new(|_, _| true));
        let ctx = context(300 * MS, MotionPrimitive::Idle, MotionPrimitive::TouchGrasperPeg);
        let (poses, judge, deltas, _) = run(&mut planner, rest_poses(&board), 0, Some(ctx));
        let report = planner.report().unwrap();
        assert_eq!(report.fallback_reason, None);
        let mps: Vec<&str> = report.steps.iter().map(|s| s.mp).collect();
        assert_eq!(mps.len(), 10, "the nine steps of a transfer and the right grasper's retreat: {mps:?}");
        assert_eq!(mps[9], MotionPrimitive::UntouchGrasperPeg.label());
        assert!(report.steps.iter().all(|s| s.settled == Some(true)), "{:?}", report.steps);
        assert!(report.ended_ns.is_some());
        let safe = check(&SafeStateConfig::default(), &judge, &poses, judge.peg_on(Pole::Source(2)).or(Some(2)), 0);
        assert!(safe.reached(), "{:?} {:?} {:?} {:?}", safe.failures(), judge.pegs(), poses, report.steps);
        assert!(
            matches!(judge.pegs()[2].pole, Some(Pole::Target(_))),
            "peg 2 is on a target pole: {:?}",
            judge.pegs()[2]
        );
        let max_step = deltas.iter().flat_map(|d| d.arms).map(|a| a.delta_position_m.norm()).fold(0.0, f64::max);
        assert!(max_step < 0.3e-3, "no jump: the largest step is {max_step} m per ms");
    }

    /// The history of [`run`], then [`LongTermPlanner::begin`] with the left tool moving at
    /// 20 mm/s: the planner's job, the poses and the time.
    fn begin_deferred(planner: &mut PrimitivePlanner) -> (Box<dyn PlanJob>, [ArmPose; ARM_COUNT], u64) {
        let p = parts();
        let mut poses = rest_poses(&p.board);
        let ctx = context(300 * MS, MotionPrimitive::Idle, MotionPrimitive::TouchGrasperPeg);
        let target = crate::task_state::grasp_point(&p.board, Pole::Source(2));
        let mut t = 0;
        for _ in 0..300 {
            t += MS;
            poses[1].position_m += (target - poses[1].position_m) * 0.004;
            poses[1].gripper_rad = 0.9;
            planner.observe_executed(t, &poses, Some(&ctx));
        }
        let v0 = [Vector3::zeros(), Vector3::new(0.02, 0.0, 0.0)];
        let start = PlannerStart { now_ns: t, velocity_m_s: v0, context: Some(ctx) };
        match planner.begin(&start).unwrap() {
            PlanBegin::Deferred(job) => (job, poses, t),
            PlanBegin::Started => panic!("the primitives planner defers its plan"),
        }
    }

    /// Steps the planner in closed loop for `ticks` (or to its end); the deltas and the time.
    fn steps(
        planner: &mut PrimitivePlanner,
        poses: &mut [ArmPose; ARM_COUNT],
        t: &mut u64,
        ticks: usize,
    ) -> Vec<(BimanualDelta, bool)> {
        let mut out = Vec::new();
        for _ in 0..ticks {
            *t += MS;
            let s = planner.step(*t).unwrap();
            for a in 0..ARM_COUNT {
                poses[a] = poses[a].apply(&s.delta.arms[a]);
            }
            planner.observe_executed(*t, poses, None);
            out.push((s.delta, s.safe_state_reached));
            if s.safe_state_reached {
                break;
            }
        }
        out
    }

    #[test]
    fn a_plan_made_off_the_control_thread_is_adopted_from_where_the_arms_are_without_a_jump() {
        let mut planner = PrimitivePlanner::new(parts(), Arc::new(|_, _| true));
        let (job, mut poses, mut t) = begin_deferred(&mut planner);
        // While the plan is made (36 ms) the arms hold (bridge_stop_ms = 0); never the end.
        let executed_m_s = planner.velocity[1].linear_m_s;
        let waiting = steps(&mut planner, &mut poses, &mut t, 36);
        assert!(waiting.iter().all(|(_, end)| !end), "waiting for the plan is not the safe state");
        assert!(waiting.iter().all(|(d, _)| d.arms.iter().all(|a| a.delta_position_m.norm() == 0.0)), "held");
        planner.adopt(job.run(), t).unwrap();
        let run = steps(&mut planner, &mut poses, &mut t, 120_000);
        // After the hold it runs, delta for delta, as the same plan made at once at T_max.
        let mut at_once = PrimitivePlanner::new(parts(), Arc::new(|_, _| true));
        let (_, mut poses_at_once, mut t_at_once) = begin_deferred(&mut at_once);
        let start = PlannerStart {
            now_ns: t_at_once,
            velocity_m_s: [Vector3::zeros(), Vector3::new(0.02, 0.0, 0.0)],
            context: Some(context(300 * MS, MotionPrimitive::Idle, MotionPrimitive::TouchGrasperPeg)),
        };
        at_once.start(&start).unwrap();
        let run_at_once = steps(&mut at_once, &mut poses_at_once, &mut t_at_once, 120_000);
        assert_eq!(run, run_at_once, "the deferred plan is the plan made at once, only later");
        assert!(executed_m_s.norm() > 0.0);
        assert!(run.last().is_some_and(|(_, end)| *end), "the plan ran to its end");
        let report = planner.report().unwrap();
        assert_eq!(report.fallback_reason, None);
        assert_eq!(report.adopted_ns, Some(report.started_ns + 36 * MS));
        assert_eq!(report.steps.len(), 10, "the whole transfer and the retreat: {:?}", report.steps);
        let max_step = waiting.iter().chain(&run).map(|(d, _)| d.arms[1].delta_position_m.norm()).fold(0.0, f64::max);
        assert!(max_step < 0.3e-3, "no jump at the hand-over: the largest step is {max_step} m per ms");
        // A second adoption (a stale plan) is refused.
        let (job, _, _) = begin_deferred(&mut PrimitivePlanner::new(parts(), Arc::new(|_, _| true)));
        assert!(planner.adopt(job.run(), t).is_err(), "no plan is awaited any more");
    }

    #[test]
    fn a_plan_that_does_not_come_in_time_is_given_up_and_the_stop_runs_to_its_end() {
        let mut planner = PrimitivePlanner::new(parts(), Arc::new(|_, _| true));
        let (_job, mut poses, mut t) = begin_deferred(&mut planner);
        let timeout_ticks = PlannerConfig::default().plan_timeout_ms as usize;
        let all = steps(&mut planner, &mut poses, &mut t, timeout_ticks + 1000);
        assert_eq!(all.len(), timeout_ticks, "the end at the timeout (the stop had come to rest), not before");
        assert!(all.last().is_some_and(|(_, end)| *end), "the stop ended at the timeout");
        let report = planner.report().unwrap();
        assert!(report.fallback_reason.as_deref().is_some_and(|r| r.contains("no plan came within")), "{report:?}");
        assert!(report.ended_ns.is_some() && report.adopted_ns.is_none());
    }

    /// A stand-in for a chosen model (SYNTHETIC): a straight line, or one that dips `dip_m`
    /// below it half-way.
    struct Line {
        dip_m: f64,
    }

    impl crate::shape::PathModel for Line {
        fn kind(&self) -> ModelKind {
            ModelKind::Cnmp
        }
        fn path(&self, start: &ArmPose, goal: &ArmPose, frames: usize) -> Vec<ArmPose> {
            (0..frames)
                .map(|k| {
                    let s = k as f64 / (frames - 1) as f64;
                    let mut p = start.interpolate(goal, min_jerk(s));
                    p.position_m.z -= self.dip_m * (std::f64::consts::PI * s).sin();
                    p
                })
                .collect()
        }
    }

    /// Every MP's chosen model runs through its executor and the report names it, unless its
    /// path leaves the field of view: then the MP's DMP runs and the report says `dmp`; the
    /// transfer completes either way.
    #[test]
    fn the_chosen_model_runs_and_a_stray_path_falls_back_to_the_dmp() {
        let board = PegBoard::default();
        for (dip_m, expected) in [(0.0, "cnmp"), (0.2, "dmp")] {
            let mut lib = library();
            for mp in lib.by_mp.keys().copied().collect::<Vec<_>>() {
                lib.attached.insert((mp, ModelKind::Cnmp), Arc::new(Line { dip_m }));
                lib.selected.insert(mp, ModelKind::Cnmp);
            }
            let p = parts();
            let fov = ([-0.1, -0.1, 0.0], [0.1, 0.1, 0.2]);
            let parts = Arc::new(PlannerParts { library: Arc::new(lib), field_of_view_m: fov, ..(*p).clone() });
            let mut planner = PrimitivePlanner::new(parts, Arc::new(|_, _| true));
            let ctx = context(300 * MS, MotionPrimitive::Idle, MotionPrimitive::TouchGrasperPeg);
            let (_, judge, _, _) = run(&mut planner, rest_poses(&board), 0, Some(ctx));
            let report = planner.report().unwrap();
            assert!(report.steps.iter().all(|s| s.model == expected), "dip {dip_m}: {:?}", report.steps);
            assert!(report.steps.iter().all(|s| s.settled == Some(true)), "{:?}", report.steps);
            assert!(matches!(judge.pegs()[2].pole, Some(Pole::Target(_))), "{:?}", judge.pegs()[2]);
        }
    }

    #[test]
    fn the_first_step_continues_the_executed_velocity() {
        let board = PegBoard::default();
        let mut planner = PrimitivePlanner::new(parts(), Arc::new(|_, _| true));
        let poses = rest_poses(&board);
        let mut t = 0;
        let mut p = poses;
        let v = Vector3::new(-0.02, 0.0, -0.01);
        for _ in 0..200 {
            t += MS;
            p[1].position_m += v * 1e-3;
            planner.observe_executed(t, &p, None);
        }
        let ctx = context(t, MotionPrimitive::Idle, MotionPrimitive::TouchGrasperPeg);
        planner.start(&PlannerStart { now_ns: t, velocity_m_s: [Vector3::zeros(); 2], context: Some(ctx) }).unwrap();
        let first = planner.step(t + MS).unwrap().delta.arms[1].delta_position_m / 1e-3;
        // The DMP's damping (α/τ ≈ 110 /s) slows it from there: continuous, not a jump to 0.
        assert!((first - v).norm() < 0.2 * v.norm(), "first step at {first:?} m/s, the arm moved at {v:?}");
    }

    #[test]
    fn an_unreachable_goal_falls_back_to_a_stop_and_says_why() {
        let board = PegBoard::default();
        let mut planner = PrimitivePlanner::new(parts(), Arc::new(|_, g: &ArmPose| g.position_m.x < 0.0));
        let ctx = context(300 * MS, MotionPrimitive::Idle, MotionPrimitive::TouchGrasperPeg);
        let (_, _, deltas, _) = run(&mut planner, rest_poses(&board), 0, Some(ctx));
        let report = planner.report().unwrap();
        let why = report.fallback_reason.expect("a fallback");
        assert!(why.contains("outside the envelope") && why.contains("arm 0"), "{why}");
        assert!(deltas.len() < 1000, "the stop ramp ends the recovery: {} iterations", deltas.len());
        assert!(deltas.iter().all(BimanualDelta::is_finite));
    }

    #[test]
    fn without_an_mp_or_a_peg_in_hand_there_is_no_transfer_only_a_retreat_from_the_pole() {
        let board = PegBoard::default();
        let mut planner = PrimitivePlanner::new(parts(), Arc::new(|_, _| true));
        let (poses, _, _, _) = run(&mut planner, rest_poses(&board), 0, None);
        let report = planner.report().unwrap();
        let mps: Vec<(&str, usize)> = report.steps.iter().map(|s| (s.mp, s.arm)).collect();
        assert_eq!(mps, vec![(MotionPrimitive::UntouchGrasperPeg.label(), 1)], "the left tool was near pole 2");
        assert_eq!(report.fallback_reason, None);
        assert!((poses[1].position_m - rest_poses(&board)[1].position_m).norm() < 2e-3);
    }
}

#[cfg(test)]
mod obstacle_tests {
    use super::*;
    use crate::dmp::{CartesianDmp, Demonstration, DmpConfig};
    use nalgebra::UnitQuaternion;

    #[test]
    fn the_repulsion_pushes_away_within_its_reach_only_and_is_bounded() {
        let cfg = ObstacleConfig::default();
        let pole = [(Vector3::zeros(), Vector3::new(0.0, 0.0, 0.025))];
        let push = Push { cfg: &cfg, poles: &pole, other_tool: None };
        let v = Vector3::zeros();
        let near = push.acceleration(&Vector3::new(0.005, 0.0, 0.01), &v);
        assert!(near.x > 0.0 && near.y.abs() < 1e-12 && near.z.abs() < 1e-12, "away from the axis: {near:?}");
        assert_eq!(push.acceleration(&Vector3::new(0.02, 0.0, 0.01), &v), Vector3::zeros(), "beyond ρ₀");
        let touching = push.acceleration(&Vector3::new(1e-4, 0.0, 0.01), &v);
        assert!((touching.norm() - cfg.max_acceleration_m_s2).abs() < 1e-9, "bounded: {touching:?}");
        let above = push.acceleration(&Vector3::new(0.0, 0.0, 0.03), &v);
        assert!(above.z > 0.0, "above the top it pushes up: {above:?}");
    }

    /// A straight reach whose line passes 3 mm from a pole: with the pole as an obstacle the
    /// tool keeps farther from it, and still ends on its goal.
    #[test]
    fn a_reach_past_a_pole_keeps_its_distance_and_arrives() {
        let a = ArmPose { position_m: Vector3::zeros(), orientation: UnitQuaternion::identity(), gripper_rad: 0.5 };
        let b = ArmPose { position_m: Vector3::new(0.04, 0.0, 0.0), ..a };
        let shown: Vec<ArmPose> = (0..31).map(|i| a.interpolate(&b, min_jerk(i as f64 / 30.0))).collect();
        let dmp = CartesianDmp::learn(DmpConfig::default(), &[Demonstration { poses: &shown, rate_hz: 30.0 }]).unwrap();
        let pole = [(Vector3::new(0.02, 0.003, -0.02), Vector3::new(0.02, 0.003, 0.02))];
        let cfg = ObstacleConfig::default();
        let closest = |obstacles: &[(Vector3<f64>, Vector3<f64>)]| {
            let push = Push { cfg: &cfg, poles: obstacles, other_tool: None };
            let mut state = dmp.start_state(&a, &PoseVelocity::default(), &b);
            let mut min_d = f64::INFINITY;
            for _ in 0..3000 {
                let p = state.step(&dmp, 1e-3, &push).position_m;
                min_d = min_d.min((closest_on_segment(&p, &pole[0].0, &pole[0].1) - p).norm());
            }
            (min_d, (state.pose().position_m - b.position_m).norm())
        };
        let (free, _) = closest(&[]);
        let (avoided, end_error) = closest(&pole);
        assert!(free < 0.0035, "without obstacles the line passes {free} m from the pole");
        assert!(avoided > free + 0.002, "with it: {avoided} m (without: {free} m)");
        assert!(end_error < 1e-3, "and it still arrives: {end_error} m off");
    }
}
