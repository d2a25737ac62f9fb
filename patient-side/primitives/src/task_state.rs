//! The task state: where every peg is and who holds it, tracked from the executed tool poses
//! and jaw angles (task frame), not from the planner's belief.
//!
//! The board starts with a peg on every source pole. A grasper *closing* (its jaw falling
//! below [`TrackerConfig::closed_below_rad`]) within [`TrackerConfig::grasp_radius_m`] of a
//! peg takes hold of the nearest one; while held, a peg moves with the grasper that took it
//! first. A grasper *opening* (above [`TrackerConfig::open_above_rad`]; the gap between the
//! two thresholds is hysteresis against jaw noise) lets go; a peg no grasper holds any more
//! rests on the pole whose grasp point is nearest, if one is within
//! [`TrackerConfig::rest_radius_m`], and is dropped where it is otherwise.
//!
//! From that, [`TaskTracker::peg_state`] gives the grammar's [`PegState`] of the transfer
//! under way (the peg held, or the last one let go), and [`TaskTracker::source_pole`] and
//! [`TaskTracker::destination_pole`] the poles that turn the grammar's targets into positions.
//! Which free target pole the surgeon means is not observable until the peg heads for it: the
//! destination is the free target pole nearest (in the board plane) to where the holding
//! tool will be after [`TrackerConfig::heading_lookahead_s`] at its current velocity.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};
use teleop_protocol::pose::ArmPose;
use teleop_protocol::task::{Grasper, GrasperArms, PegBoard, PegState};
use teleop_protocol::wire::ARM_COUNT;

/// `[task.tracker]`: how grasps and releases are read from the jaw and the tool position.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrackerConfig {
    /// A jaw below this is closed, radians.
    pub closed_below_rad: f64,
    /// A closed jaw above this is open again, radians (≥ `closed_below_rad`).
    pub open_above_rad: f64,
    /// A closing jaw takes the nearest peg within this distance of the tool, metres.
    pub grasp_radius_m: f64,
    /// A peg let go within this distance of a pole's grasp point rests on that pole, metres
    /// (the safe state's `r`).
    pub rest_radius_m: f64,
    /// How far ahead a holding tool's velocity is extrapolated to pick the destination, s.
    pub heading_lookahead_s: f64,
}

impl Default for TrackerConfig {
    fn default() -> Self {
        Self {
            closed_below_rad: 0.30,
            open_above_rad: 0.45,
            grasp_radius_m: 0.015,
            rest_radius_m: 0.005,
            heading_lookahead_s: 0.5,
        }
    }
}

impl TrackerConfig {
    pub fn validate(&self) -> Result<(), String> {
        let finite = [self.closed_below_rad, self.open_above_rad, self.grasp_radius_m, self.rest_radius_m]
            .iter()
            .chain([&self.heading_lookahead_s])
            .all(|v| v.is_finite() && *v >= 0.0);
        if !finite {
            return Err("every value must be finite and ≥ 0".into());
        }
        if self.open_above_rad < self.closed_below_rad {
            return Err("open_above_rad must be ≥ closed_below_rad".into());
        }
        Ok(())
    }
}

/// A pole of the board.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Pole {
    Source(usize),
    Target(usize),
}

/// One peg: where it is (its grasp point, task frame), which pole it rests on, who holds it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Peg {
    pub position_m: Vector3<f64>,
    pub pole: Option<Pole>,
    /// Per arm: whether that arm's grasper holds it.
    pub held_by: [bool; ARM_COUNT],
    /// The arm whose tool the peg follows (the first to take it).
    carrier: Option<usize>,
    /// The source pole it was last taken from.
    pub taken_from: Option<usize>,
}

/// The tracker (module docs).
#[derive(Clone, Debug)]
pub struct TaskTracker {
    cfg: TrackerConfig,
    board: PegBoard,
    arms: GrasperArms,
    pegs: Vec<Peg>,
    closed: [bool; ARM_COUNT],
    /// The peg of the transfer under way, or the last one let go.
    current: Option<usize>,
    tools: [ArmPose; ARM_COUNT],
    velocity_m_s: [Vector3<f64>; ARM_COUNT],
}

impl TaskTracker {
    /// A board with a peg on every source pole and both graspers open at `tools`.
    pub fn new(cfg: TrackerConfig, board: PegBoard, arms: GrasperArms, tools: [ArmPose; ARM_COUNT]) -> Self {
        let pegs = (0..board.source_poles_m.len())
            .map(|i| Peg {
                position_m: grasp_point(&board, Pole::Source(i)),
                pole: Some(Pole::Source(i)),
                held_by: [false; ARM_COUNT],
                carrier: None,
                taken_from: None,
            })
            .collect();
        let closed = tools.map(|t| t.gripper_rad < cfg.closed_below_rad);
        Self { cfg, board, arms, pegs, closed, current: None, tools, velocity_m_s: [Vector3::zeros(); ARM_COUNT] }
    }

    /// Takes the executed tool poses (task frame) and velocities of both arms.
    pub fn observe(&mut self, tools: &[ArmPose; ARM_COUNT], velocity_m_s: &[Vector3<f64>; ARM_COUNT]) {
        if !tools.iter().all(ArmPose::is_finite) {
            return;
        }
        self.tools = *tools;
        self.velocity_m_s = *velocity_m_s;
        for arm in 0..ARM_COUNT {
            let jaw = tools[arm].gripper_rad;
            if !self.closed[arm] && jaw < self.cfg.closed_below_rad {
                self.closed[arm] = true;
                self.take(arm);
            } else if self.closed[arm] && jaw > self.cfg.open_above_rad {
                self.closed[arm] = false;
                self.let_go(arm);
            }
        }
        for peg in &mut self.pegs {
            if let Some(c) = peg.carrier {
                peg.position_m = tools[c].position_m;
            }
        }
    }

    fn take(&mut self, arm: usize) {
        let tool = self.tools[arm].position_m;
        let nearest = self
            .pegs
            .iter()
            .enumerate()
            .filter(|(_, p)| !p.held_by[arm])
            .map(|(i, p)| (i, (p.position_m - tool).norm()))
            .filter(|(_, d)| *d <= self.cfg.grasp_radius_m)
            .min_by(|a, b| a.1.total_cmp(&b.1));
        let Some((i, _)) = nearest else { return };
        let peg = &mut self.pegs[i];
        if let Some(Pole::Source(s)) = peg.pole {
            peg.taken_from = Some(s);
        }
        peg.pole = None;
        peg.held_by[arm] = true;
        peg.carrier.get_or_insert(arm);
        self.current = Some(i);
    }

    fn let_go(&mut self, arm: usize) {
        for i in 0..self.pegs.len() {
            if !self.pegs[i].held_by[arm] {
                continue;
            }
            let peg = &mut self.pegs[i];
            peg.held_by[arm] = false;
            if peg.carrier == Some(arm) {
                peg.carrier = (0..ARM_COUNT).find(|&a| peg.held_by[a]);
            }
            if peg.carrier.is_none() {
                let at = peg.position_m;
                self.pegs[i].pole = self.pole_near(&at);
            }
        }
    }

    /// The pole whose grasp point is nearest `at` within the rest radius.
    fn pole_near(&self, at: &Vector3<f64>) -> Option<Pole> {
        let sources = (0..self.board.source_poles_m.len()).map(Pole::Source);
        let targets = (0..self.board.target_poles_m.len()).map(Pole::Target);
        sources
            .chain(targets)
            .map(|p| (p, (grasp_point(&self.board, p) - at).norm()))
            .filter(|(_, d)| *d <= self.cfg.rest_radius_m)
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map(|(p, _)| p)
    }

    pub fn pegs(&self) -> &[Peg] {
        &self.pegs
    }

    pub fn board(&self) -> &PegBoard {
        &self.board
    }

    pub fn arms(&self) -> GrasperArms {
        self.arms
    }

    /// Whether `arm`'s jaw is closed (as the tracker reads it).
    pub fn is_closed(&self, arm: usize) -> bool {
        self.closed[arm]
    }

    /// The grammar's state of the transfer under way: the held peg's holders, or where the
    /// last peg let go rests (on a target pole: the transfer is complete).
    pub fn peg_state(&self) -> PegState {
        let Some(peg) = self.current.map(|i| &self.pegs[i]) else { return PegState::OnSource };
        let grasper = |a: usize| self.arms.grasper(a);
        match (0..ARM_COUNT).filter(|&a| peg.held_by[a]).collect::<Vec<_>>().as_slice() {
            [a] => PegState::HeldBy(grasper(*a)),
            [_, _] => PegState::HeldByBoth,
            _ => match peg.pole {
                Some(Pole::Target(_)) => PegState::OnTarget,
                _ => PegState::OnSource,
            },
        }
    }

    /// The index of the peg of the transfer under way (or the last one let go).
    pub fn current_index(&self) -> Option<usize> {
        self.current
    }

    /// The peg resting on `pole`.
    pub fn peg_on(&self, pole: Pole) -> Option<usize> {
        self.pegs.iter().position(|p| p.pole == Some(pole))
    }

    /// The peg of the transfer under way, if a grasper took one.
    pub fn current_peg(&self) -> Option<&Peg> {
        self.current.map(|i| &self.pegs[i])
    }

    /// The source pole of the transfer: the one the held peg came from; with none held, the
    /// occupied source pole nearest where `grasper` is heading.
    pub fn source_pole(&self, grasper: Grasper) -> Option<usize> {
        if let Some(s) = self.current_peg().filter(|p| p.pole.is_none()).and_then(|p| p.taken_from) {
            return Some(s);
        }
        let heading = self.heading(self.arms.arm(grasper));
        let occupied = |i: usize| self.pegs.iter().any(|p| p.pole == Some(Pole::Source(i)));
        nearest_in_plane(&self.board.source_poles_m, &heading, occupied)
    }

    /// The free target pole nearest where the tool holding the peg (else `grasper`'s) is
    /// heading.
    pub fn destination_pole(&self, grasper: Grasper) -> Option<usize> {
        let arm = self.current_peg().and_then(|p| p.carrier).unwrap_or(self.arms.arm(grasper));
        let free = |i: usize| !self.pegs.iter().any(|p| p.pole == Some(Pole::Target(i)));
        nearest_in_plane(&self.board.target_poles_m, &self.heading(arm), free)
    }

    fn heading(&self, arm: usize) -> Vector3<f64> {
        self.tools[arm].position_m + self.velocity_m_s[arm] * self.cfg.heading_lookahead_s
    }
}

/// Where a peg on `pole` is grasped.
pub fn grasp_point(board: &PegBoard, pole: Pole) -> Vector3<f64> {
    let base = match pole {
        Pole::Source(i) => board.source_poles_m[i],
        Pole::Target(i) => board.target_poles_m[i],
    };
    Vector3::from(base) + Vector3::new(0.0, 0.0, board.grasp_height_m)
}

fn nearest_in_plane(poles: &[[f64; 3]], at: &Vector3<f64>, allowed: impl Fn(usize) -> bool) -> Option<usize> {
    let d = |p: &[f64; 3]| (p[0] - at.x).hypot(p[1] - at.y);
    (0..poles.len()).filter(|&i| allowed(i)).min_by(|&a, &b| d(&poles[a]).total_cmp(&d(&poles[b])))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;

    fn tool(p: Vector3<f64>, jaw: f64) -> ArmPose {
        ArmPose { position_m: p, orientation: UnitQuaternion::identity(), gripper_rad: jaw }
    }

    /// Both arms' poses, the right (arm 0) at `r` and the left (arm 1) at `l`.
    fn step(t: &mut TaskTracker, r: (Vector3<f64>, f64), l: (Vector3<f64>, f64)) {
        t.observe(&[tool(r.0, r.1), tool(l.0, l.1)], &[Vector3::zeros(); ARM_COUNT]);
    }

    #[test]
    fn a_whole_transfer_moves_the_peg_from_its_source_to_its_target_pole() {
        let board = PegBoard::default();
        let rest = |g| board.position(teleop_protocol::task::StepTarget::Rest, g, 0, 0).unwrap();
        let (rr, rl) = (rest(Grasper::Right), rest(Grasper::Left));
        let mut t = TaskTracker::new(
            TrackerConfig::default(),
            board.clone(),
            GrasperArms::default(),
            [tool(rr, 0.5), tool(rl, 0.5)],
        );
        assert_eq!(t.peg_state(), PegState::OnSource);
        let src = grasp_point(&board, Pole::Source(2)) + Vector3::new(0.002, -0.001, 0.0);
        step(&mut t, (rr, 0.5), (src, 0.95));
        assert_eq!(t.source_pole(Grasper::Left), Some(2), "the occupied pole nearest the reaching tool");
        step(&mut t, (rr, 0.5), (src, 0.15));
        assert_eq!(t.peg_state(), PegState::HeldBy(Grasper::Left));
        let ex = Vector3::from(board.exchange_m);
        step(&mut t, (ex + Vector3::x() * 0.006, 0.95), (ex - Vector3::x() * 0.006, 0.15));
        assert_eq!(t.pegs()[2].position_m, ex - Vector3::x() * 0.006, "the peg follows its carrier");
        assert_eq!(t.source_pole(Grasper::Left), Some(2), "still the pole it came from");
        step(&mut t, (ex + Vector3::x() * 0.004, 0.15), (ex - Vector3::x() * 0.006, 0.15));
        assert_eq!(t.peg_state(), PegState::HeldByBoth);
        step(&mut t, (ex + Vector3::x() * 0.004, 0.15), (rl, 0.95));
        assert_eq!(t.peg_state(), PegState::HeldBy(Grasper::Right));
        let dst = grasp_point(&board, Pole::Target(4));
        step(&mut t, (dst, 0.15), (rl, 0.5));
        assert_eq!(t.destination_pole(Grasper::Right), Some(4));
        step(&mut t, (dst + Vector3::new(0.001, 0.0, 0.001), 0.95), (rl, 0.5));
        assert_eq!(t.peg_state(), PegState::OnTarget);
        assert_eq!(t.pegs()[2].pole, Some(Pole::Target(4)));
        assert_eq!(t.destination_pole(Grasper::Right).map(|d| d != 4), Some(true), "pole 4 is taken now");
        assert_eq!(t.source_pole(Grasper::Left).map(|s| s != 2), Some(true), "pole 2 is empty now");
    }

    #[test]
    fn a_grasp_far_from_any_peg_takes_nothing_and_a_drop_off_a_pole_is_not_on_a_pole() {
        let board = PegBoard::default();
        let far = Vector3::new(0.0, 0.0, 0.06);
        let mut t =
            TaskTracker::new(TrackerConfig::default(), board.clone(), GrasperArms::default(), [tool(far, 0.5); 2]);
        step(&mut t, (far, 0.5), (far, 0.1));
        assert!(t.pegs().iter().all(|p| p.pole.is_some()), "nothing taken");
        step(&mut t, (far, 0.5), (far, 0.9));
        let src = grasp_point(&board, Pole::Source(0));
        step(&mut t, (far, 0.5), (src, 0.1));
        step(&mut t, (far, 0.5), (src + Vector3::new(0.0, 0.0, 0.03), 0.1));
        step(&mut t, (far, 0.5), (src + Vector3::new(0.0, 0.0, 0.03), 0.9));
        assert_eq!(t.pegs()[0].pole, None, "dropped 30 mm above its pole");
        assert_eq!(t.peg_state(), PegState::OnSource, "a dropped peg is not on its target");
        // Jaw noise inside the hysteresis band changes nothing; NaN poses are ignored.
        let before = t.pegs().to_vec();
        step(&mut t, (far, 0.5), (src, 0.35));
        step(&mut t, (far, f64::NAN), (src, 0.1));
        assert_eq!(t.pegs(), &before[..]);
    }
}
