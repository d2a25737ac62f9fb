//! The geometric safe state, checked from the executed poses (task frame) and the task
//! state tracked from them, never from the planner's own belief.
//!
//! Safe means, each a criterion of [`SafeStateReport`]:
//! - `transfer_complete`: the peg of the transfer under way (if one was) rests on a target pole;
//! - `pegs_on_poles`: every peg rests within `r` ([`TrackerConfig::rest_radius_m`]) of a
//!   pole's grasp point, held by no grasper;
//! - `graspers_open_and_clear`: both jaws are open and each tool is at least
//!   `min_pole_clearance_m` from every pole and every peg;
//! - `in_field_of_view`: both tools are inside the field-of-view box;
//! - `instruments_apart`: the tools are at least `min_tool_clearance_m` apart;
//! - `no_envelope_clamp`: the envelope clamped no setpoint during the plan.
//!
//! [`TrackerConfig::rest_radius_m`]: crate::task_state::TrackerConfig::rest_radius_m

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};
use teleop_protocol::pose::ArmPose;
use teleop_protocol::task::{remaining_steps, MotionPrimitive, PegBoard, PegState};
use teleop_protocol::wire::ARM_COUNT;

use crate::task_state::{Pole, TaskTracker};

/// `[task.safe_state]`: the geometry of "safe" beyond the board.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SafeStateConfig {
    /// The camera's field of view as a box in the task frame, metres.
    pub field_of_view_min_m: [f64; 3],
    pub field_of_view_max_m: [f64; 3],
    /// Smallest distance between the two tools, metres.
    pub min_tool_clearance_m: f64,
    /// Smallest distance of a tool from a pole (its axis, base to top) or a peg, metres.
    pub min_pole_clearance_m: f64,
}

impl Default for SafeStateConfig {
    fn default() -> Self {
        Self {
            field_of_view_min_m: [-0.07, -0.05, 0.0],
            field_of_view_max_m: [0.07, 0.05, 0.09],
            min_tool_clearance_m: 0.010,
            min_pole_clearance_m: 0.005,
        }
    }
}

impl SafeStateConfig {
    pub fn validate(&self) -> Result<(), String> {
        let finite = self.field_of_view_min_m.iter().chain(&self.field_of_view_max_m).all(|v| v.is_finite());
        let ordered = (0..3).all(|a| self.field_of_view_min_m[a] < self.field_of_view_max_m[a]);
        if !finite || !ordered {
            return Err("field_of_view_min_m must be below field_of_view_max_m on every axis (finite)".into());
        }
        let clearances = [self.min_tool_clearance_m, self.min_pole_clearance_m];
        if !clearances.iter().all(|c| c.is_finite() && *c >= 0.0) {
            return Err("min_tool_clearance_m and min_pole_clearance_m must be ≥ 0 (finite)".into());
        }
        Ok(())
    }
}

/// Each criterion of the safe state (module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct SafeStateReport {
    pub transfer_complete: bool,
    pub pegs_on_poles: bool,
    pub graspers_open_and_clear: bool,
    pub in_field_of_view: bool,
    pub instruments_apart: bool,
    pub no_envelope_clamp: bool,
}

impl SafeStateReport {
    /// Every criterion holds.
    pub fn reached(&self) -> bool {
        self.failures().is_empty()
    }

    /// The names of the criteria that do not hold.
    pub fn failures(&self) -> Vec<&'static str> {
        [
            (self.transfer_complete, "transfer_complete"),
            (self.pegs_on_poles, "pegs_on_poles"),
            (self.graspers_open_and_clear, "graspers_open_and_clear"),
            (self.in_field_of_view, "in_field_of_view"),
            (self.instruments_apart, "instruments_apart"),
            (self.no_envelope_clamp, "no_envelope_clamp"),
        ]
        .into_iter()
        .filter(|(ok, _)| !ok)
        .map(|(_, name)| name)
        .collect()
    }
}

/// Checks the safe state: `tools` are the executed tool poses (task frame) the tracker has
/// seen last, `transfer_peg` the peg the plan was to transfer, `envelope_clamps` the clamps
/// counted during the plan.
pub fn check(
    cfg: &SafeStateConfig,
    tracker: &TaskTracker,
    tools: &[ArmPose; ARM_COUNT],
    transfer_peg: Option<usize>,
    envelope_clamps: u64,
) -> SafeStateReport {
    let pegs = tracker.pegs();
    let board = tracker.board();
    let free = |p: &crate::task_state::Peg| !p.held_by.iter().any(|h| *h);
    let transfer_complete =
        transfer_peg.is_none_or(|i| pegs.get(i).is_some_and(|p| free(p) && matches!(p.pole, Some(Pole::Target(_)))));
    let pegs_on_poles = pegs.iter().all(|p| free(p) && p.pole.is_some());
    let clear = |t: &ArmPose| {
        let d_pole = poles(board)
            .map(|(base, top)| distance_to_segment(&t.position_m, &base, &top))
            .fold(f64::INFINITY, f64::min);
        let d_peg = pegs.iter().map(|p| (p.position_m - t.position_m).norm()).fold(f64::INFINITY, f64::min);
        d_pole.min(d_peg) >= cfg.min_pole_clearance_m
    };
    let graspers_open_and_clear = (0..ARM_COUNT).all(|a| !tracker.is_closed(a) && clear(&tools[a]));
    let inside = |t: &ArmPose| {
        (0..3).all(|a| (cfg.field_of_view_min_m[a]..=cfg.field_of_view_max_m[a]).contains(&t.position_m[a]))
    };
    let in_field_of_view = tools.iter().all(inside);
    let instruments_apart = (tools[0].position_m - tools[1].position_m).norm() >= cfg.min_tool_clearance_m;
    SafeStateReport {
        transfer_complete,
        pegs_on_poles,
        graspers_open_and_clear,
        in_field_of_view,
        instruments_apart,
        no_envelope_clamp: envelope_clamps == 0,
    }
}

/// The checker's own view of a session, independent of any planner: a task tracker fed the
/// executed poses, and, per long-term episode, whether a transfer was under way when it began
/// and which peg it is about.
///
/// A transfer is under way when a peg is held, or when the recognized MP of an arm is one of
/// the transfer's (not Idle). Its peg is the one held then or, when none was, the first one a
/// grasper takes during the episode; an episode that began with a transfer under way and never
/// took a peg has not completed it.
#[derive(Clone, Debug)]
pub struct SafeStateJudge {
    cfg: SafeStateConfig,
    tracker: TaskTracker,
    episode: Option<Episode>,
}

#[derive(Clone, Copy, Debug)]
struct Episode {
    under_way: bool,
    peg: Option<usize>,
    clamps_at_start: u64,
}

impl SafeStateJudge {
    pub fn new(cfg: SafeStateConfig, tracker: TaskTracker) -> Self {
        Self { cfg, tracker, episode: None }
    }

    /// The executed tool poses (task frame) of one iteration.
    pub fn observe(&mut self, tools: &[ArmPose; ARM_COUNT]) {
        self.tracker.observe(tools, &[Vector3::zeros(); ARM_COUNT]);
        if let Some(e) = self.episode.as_mut().filter(|e| e.under_way && e.peg.is_none()) {
            e.peg = self.tracker.current_index().filter(|&i| self.tracker.pegs()[i].held_by.iter().any(|h| *h));
        }
    }

    /// A long-term episode begins: `mps` are the arms' recognized MPs (if any); `clamps` is
    /// the envelope's clamp count so far.
    ///
    /// With a peg held, the transfer is that peg's. With none held and an MP under way, it is
    /// the last peg let go if that one rests on a target pole and no arm's MP begins a new
    /// transfer (a Release that has let go, a retreat): complete already. Otherwise it is the
    /// first peg a grasper takes during the episode.
    pub fn begin(&mut self, mps: Option<[MotionPrimitive; ARM_COUNT]>, clamps: u64) {
        let t = &self.tracker;
        let held = t.current_index().filter(|&i| t.pegs()[i].held_by.iter().any(|h| *h));
        let active: Vec<usize> =
            (0..ARM_COUNT).filter(|&a| mps.is_some_and(|m| m[a] != MotionPrimitive::Idle)).collect();
        let begins_new =
            |a: &usize| mps.is_some_and(|m| remaining_steps(m[*a], t.arms().grasper(*a), PegState::OnSource).is_some());
        let placed = t.current_index().filter(|&i| matches!(t.pegs()[i].pole, Some(Pole::Target(_))));
        let peg = held.or(placed.filter(|_| !active.iter().any(begins_new)));
        let under_way = held.is_some() || !active.is_empty();
        self.episode = Some(Episode { under_way, peg, clamps_at_start: clamps });
    }

    /// Checks the safe state at the measured poses (task frame), with the envelope's clamp
    /// count now, and ends the episode.
    pub fn check(&mut self, measured: &[ArmPose; ARM_COUNT], clamps: u64) -> SafeStateReport {
        self.observe(measured);
        let e = self.episode.take().unwrap_or(Episode { under_way: false, peg: None, clamps_at_start: clamps });
        let mut report = check(&self.cfg, &self.tracker, measured, e.peg, clamps.saturating_sub(e.clamps_at_start));
        if e.under_way && e.peg.is_none() {
            report.transfer_complete = false;
        }
        report
    }

    pub fn tracker(&self) -> &TaskTracker {
        &self.tracker
    }

    /// Whether an episode has begun and not been checked yet.
    pub fn episode_open(&self) -> bool {
        self.episode.is_some()
    }
}

/// Every pole as its axis, base to top.
pub fn poles(board: &PegBoard) -> impl Iterator<Item = (Vector3<f64>, Vector3<f64>)> + '_ {
    board.source_poles_m.iter().chain(&board.target_poles_m).map(|b| {
        let base = Vector3::from(*b);
        (base, base + Vector3::new(0.0, 0.0, board.pole_height_m))
    })
}

/// The distance from `p` to the segment `a`–`b`.
pub fn distance_to_segment(p: &Vector3<f64>, a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    (p - closest_on_segment(p, a, b)).norm()
}

/// The point of the segment `a`–`b` nearest `p`.
pub fn closest_on_segment(p: &Vector3<f64>, a: &Vector3<f64>, b: &Vector3<f64>) -> Vector3<f64> {
    let ab = b - a;
    let len2 = ab.norm_squared();
    let s = if len2 > 0.0 { ((p - a).dot(&ab) / len2).clamp(0.0, 1.0) } else { 0.0 };
    a + ab * s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::task_state::{grasp_point, TrackerConfig};
    use nalgebra::UnitQuaternion;
    use teleop_protocol::task::{Grasper, GrasperArms, StepTarget};

    fn tool(p: Vector3<f64>, jaw: f64) -> ArmPose {
        ArmPose { position_m: p, orientation: UnitQuaternion::identity(), gripper_rad: jaw }
    }

    fn rests(board: &PegBoard) -> [ArmPose; ARM_COUNT] {
        let rest = |g| board.position(StepTarget::Rest, g, 0, 0).unwrap();
        [tool(rest(Grasper::Right), 0.5), tool(rest(Grasper::Left), 0.5)]
    }

    #[test]
    fn the_board_at_rest_is_safe_and_each_criterion_can_fail_alone() {
        let board = PegBoard::default();
        let cfg = SafeStateConfig::default();
        let at_rest = rests(&board);
        let t = TaskTracker::new(TrackerConfig::default(), board.clone(), GrasperArms::default(), at_rest);
        let ok = check(&cfg, &t, &at_rest, None, 0);
        assert!(ok.reached(), "{:?}", ok.failures());
        assert_eq!(check(&cfg, &t, &at_rest, None, 3).failures(), vec!["no_envelope_clamp"]);
        assert_eq!(check(&cfg, &t, &at_rest, Some(1), 0).failures(), vec!["transfer_complete"]);
        let mut out = at_rest;
        out[0].position_m.z = 0.2;
        assert_eq!(check(&cfg, &t, &out, None, 0).failures(), vec!["in_field_of_view"]);
        let mut close = at_rest;
        close[1].position_m = close[0].position_m - Vector3::new(0.005, 0.0, 0.0);
        assert_eq!(check(&cfg, &t, &close, None, 0).failures(), vec!["instruments_apart"]);
        let mut on_pole = at_rest;
        on_pole[1].position_m = grasp_point(&board, Pole::Source(3)) + Vector3::new(0.0, 0.0, 0.005);
        assert_eq!(check(&cfg, &t, &on_pole, None, 0).failures(), vec!["graspers_open_and_clear"]);
    }

    #[test]
    fn a_held_peg_is_not_on_a_pole_and_a_closed_jaw_is_not_open() {
        let board = PegBoard::default();
        let cfg = SafeStateConfig::default();
        let mut tools = rests(&board);
        let mut t = TaskTracker::new(TrackerConfig::default(), board.clone(), GrasperArms::default(), tools);
        tools[1] = tool(grasp_point(&board, Pole::Source(0)), 0.1);
        t.observe(&tools, &[Vector3::zeros(); ARM_COUNT]);
        tools[1].position_m.z += 0.04;
        t.observe(&tools, &[Vector3::zeros(); ARM_COUNT]);
        let r = check(&cfg, &t, &tools, Some(0), 0);
        assert!(!r.pegs_on_poles && !r.transfer_complete && !r.graspers_open_and_clear, "{r:?}");
        assert!(r.in_field_of_view && r.instruments_apart);
    }

    #[test]
    fn the_judge_says_a_transfer_stopped_before_its_grasp_is_not_complete() {
        let board = PegBoard::default();
        let cfg = SafeStateConfig::default();
        let at_rest = rests(&board);
        let tracker = TaskTracker::new(TrackerConfig::default(), board.clone(), GrasperArms::default(), at_rest);
        let mut judge = SafeStateJudge::new(cfg, tracker);
        use MotionPrimitive::{Idle, TouchGrasperPeg, UntouchGrasperPeg};
        let touch = Some([Idle, TouchGrasperPeg]);
        judge.begin(touch, 0);
        judge.observe(&at_rest);
        assert_eq!(judge.check(&at_rest, 0).failures(), vec!["transfer_complete"], "a Touch was under way");
        judge.begin(Some([Idle, Idle]), 5);
        assert!(judge.check(&at_rest, 5).reached(), "nothing under way, no new clamp");
        judge.begin(None, 5);
        assert_eq!(judge.check(&at_rest, 6).failures(), vec!["no_envelope_clamp"]);
        // A peg taken during the episode is its peg: carried to a target pole and let go, safe.
        judge.begin(touch, 0);
        let mut tools = at_rest;
        for (at, jaw) in [
            (grasp_point(&board, Pole::Source(1)), 0.9),
            (grasp_point(&board, Pole::Source(1)), 0.1),
            (grasp_point(&board, Pole::Target(3)), 0.1),
            (grasp_point(&board, Pole::Target(3)), 0.9),
            (at_rest[1].position_m, 0.5),
        ] {
            tools[1] = tool(at, jaw);
            judge.observe(&tools);
        }
        let r = judge.check(&tools, 0);
        assert!(r.reached(), "{:?}", r.failures());
        // After it, a retreat under way is of a complete transfer; a new Touch is not.
        judge.begin(Some([UntouchGrasperPeg, Idle]), 0);
        assert!(judge.check(&tools, 0).reached());
        judge.begin(touch, 0);
        assert_eq!(judge.check(&tools, 0).failures(), vec!["transfer_complete"]);
    }

    #[test]
    fn the_segment_distance_is_the_perpendicular_inside_and_the_end_outside() {
        let (a, b) = (Vector3::zeros(), Vector3::new(0.0, 0.0, 1.0));
        assert!((distance_to_segment(&Vector3::new(0.3, 0.0, 0.5), &a, &b) - 0.3).abs() < 1e-12);
        assert!((distance_to_segment(&Vector3::new(0.0, 0.0, 1.5), &a, &b) - 0.5).abs() < 1e-12);
        assert!((distance_to_segment(&Vector3::new(0.0, 0.4, 0.0), &a, &a) - 0.4).abs() < 1e-12);
    }
}
