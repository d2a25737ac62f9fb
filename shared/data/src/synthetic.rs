//! The synthetic peg-transfer demonstration generator: the embedded default data set.
//!
//! **Everything it makes is synthetic** and says so (`manifest.json`: `"synthetic": true`).
//! It writes the COMPASS layout and format, so the same loaders serve real and synthetic data:
//!
//! ```text
//! OUT/kinematics/Peg_Transfer_Sxx_Tyy.csv         16 columns, tab-separated, 30 Hz
//! OUT/motion_primitives/Peg_Transfer_Sxx_Tyy.txt  START STOP LABEL
//! OUT/outcomes/Peg_Transfer_Sxx_Tyy.csv           start,stop,label,success (per MP)
//! OUT/manifest.json                               synthetic, generator, seed, skills
//! ```
//!
//! ## Board (metres, board frame: x to the right, y away from the camera, z up)
//!
//! Six source poles on the left at x = −0.040 / −0.028, y = −0.012 / 0 / +0.012, six target
//! poles mirrored on the right; poles 25 mm tall, a peg grasped 22 mm up; the exchange zone at
//! (0, 0, 0.035); the graspers rest at (∓0.030, 0, 0.050). Every pose stays inside
//! ±(0.08, 0.08, 0.06) m of the arm's rest pose, the patient's default workspace box. The
//! poles, heights, exchange centre and rest positions are `teleop_protocol::task::PegBoard`'s
//! defaults, the board long-term recovery plans on.
//!
//! ## Task
//!
//! Three transfers per trial. As in the four real COMPASS label files, the left grasper picks
//! and the right places in every transfer: Touch(L, peg) → Grasp(L) → Untouch(peg, pole) →
//! Touch(R, peg) → Grasp(R) → Release(L) → Untouch(L, peg) → Touch(peg, pole) → Release(R),
//! then the right grasper returns to rest (Idle). Durations are lognormal with the paper's
//! Table I means, scaled by skill (novice ×1.35, intermediate ×1.0, expert ×0.75), and
//! heavy-tailed as in the four real DESK label files of `shared/data`, where Touch's 90th
//! percentile is 3–5× its median. A duration is `mean · (f + (1 − f)·L)`: a floor of
//! [`DURATION_FLOOR`] of the mean (no hand moves a peg across the board in a blink) plus a
//! lognormal `L` of mean 1 with log-standard deviation [`DURATION_SIGMA`] for Touch, Grasp
//! and Release, [`DURATION_SIGMA_LIGHT`] for Untouch and idle moves (whose real spread is
//! about 2×), cut at [`DURATION_MAX_FACTOR`]× the mean. Irregularities, more frequent for novices: an interrupted Touch
//! (Touch, Untouch, Touch again) and a failed grasp (Grasp marked failed, Release, Grasp
//! again). Skills follow DESK's proportions (2 novices, 4 intermediates, 2 experts of 8).
//!
//! ## Motion
//!
//! Each move between via points is two overlapping minimum-jerk submovements, as human
//! reaches are: a primary one that covers 75–97 % of the way (less for novices) with a
//! sideways error of up to 6 % of the distance and ends at 60–85 % of the move's time, and a
//! corrective one that starts before it ends and brings the hand onto the target. The speed
//! profile therefore has a second, smaller peak, not minimum jerk's single bell. A sideways
//! bow curves approaches; a wrist rotation about z during Touch; the gripper opening in Touch
//! and Release and closing in Grasp; the peg lifted vertically in Untouch(peg, pole); tremor
//! (a sum of 6–11 Hz sinusoids, 0.05 mm for experts to 0.2 mm for novices, its amplitude
//! waxing and waning at 0.1–0.5 Hz). Deterministic by seed.
//!
//! Versions ([`GENERATOR`]): 0.1 drew durations with a coefficient of variation of 0.3
//! (Touch's p90 was 1.75× its median) and moved by single minimum-jerk segments; 0.2 has the
//! heavy tails and the submovements above.

use std::fmt::Write as _;
use std::path::Path;

use nalgebra::{UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::dataset::{Manifest, Skill};
use teleop_protocol::pose::{min_jerk, ArmPose};
use teleop_protocol::task::PegBoard;
use teleop_protocol::wire::ARM_COUNT;

/// Generator name and version (in the manifest); the version changes whenever the same seed
/// gives other trials (module docs).
pub const GENERATOR: &str = "teleop-synthetic-peg-transfer/0.2.0";
/// Log-standard deviation of the lognormal part of Touch, Grasp and Release durations: with
/// the floor, p90 ≈ 2.5× the median before the skill spread.
pub const DURATION_SIGMA: f64 = 1.0;
/// Log-standard deviation of the lognormal part of Untouch and idle durations.
pub const DURATION_SIGMA_LIGHT: f64 = 0.5;
/// The shortest duration, as a fraction of the (skill-scaled) mean.
pub const DURATION_FLOOR: f64 = 0.3;
/// No duration exceeds this many times its (skill-scaled) mean.
pub const DURATION_MAX_FACTOR: f64 = 5.0;
pub const RATE_HZ: f64 = 30.0;
const OBJ: &str = "Ball/Block/Sleeve";

/// The paper's Table I mean durations, seconds.
pub mod table1 {
    pub const TOUCH_L_PEG: f64 = 4.4;
    pub const GRASP_L: f64 = 1.22;
    pub const UNTOUCH_PEG_POLE: f64 = 1.77;
    pub const TOUCH_R_PEG: f64 = 4.52;
    pub const GRASP_R: f64 = 1.93;
    pub const RELEASE_L: f64 = 0.91;
    pub const UNTOUCH_L_PEG: f64 = 1.11;
    pub const TOUCH_PEG_POLE: f64 = 5.88;
    pub const RELEASE_R: f64 = 0.33;
}

/// The board's rest positions by arm (PSM1 = R, PSM2 = L).
fn rest(arm: usize) -> Vector3<f64> {
    let b = PegBoard::default();
    Vector3::from(if arm == R { b.rest_right_m } else { b.rest_left_m })
}
const OPEN: f64 = 0.95;
const CLOSED: f64 = 0.15;
const RELAXED: f64 = 0.5;
/// Arm indices (COMPASS: PSM1 = right grasper, PSM2 = left).
const R: usize = 0;
const L: usize = 1;

/// Each grasper's tool orientation at wrist yaw 0: pointing down (rolled by π), turned
/// inwards by 0.3 rad.
fn base_orientation(arm: usize) -> UnitQuaternion<f64> {
    let yaw = if arm == R { -0.3 } else { 0.3 };
    UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, yaw)
}

/// The tool orientation of `arm` at wrist yaw `yaw_rad` about the board's z.
fn tool_orientation(arm: usize, yaw_rad: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_rad) * base_orientation(arm)
}

/// Where each grasper rests, in the board (task) frame: the pose every trial starts from.
/// The patient's default `[task_frame]` registration puts it on the arm's home pose.
pub fn rest_pose(arm: usize) -> ArmPose {
    let arm = arm.min(ARM_COUNT - 1);
    ArmPose { position_m: rest(arm), orientation: tool_orientation(arm, 0.0), gripper_rad: RELAXED }
}

fn source_pole(board: &PegBoard, i: usize) -> Vector3<f64> {
    Vector3::from(board.source_poles_m[i])
}

fn target_pole(board: &PegBoard, i: usize) -> Vector3<f64> {
    Vector3::from(board.target_poles_m[i])
}

/// Skill of subject `s` (0-based) of `n`, in DESK's 2 : 4 : 2 proportions.
pub fn skill_of(s: usize, n: usize) -> Skill {
    let f = (s as f64 + 0.5) / n.max(1) as f64;
    if f < 0.25 {
        Skill::Novice
    } else if f < 0.75 {
        Skill::Intermediate
    } else {
        Skill::Expert
    }
}

fn skill_params(skill: Skill) -> (f64, f64, f64) {
    // (duration factor, irregularity probability, tremor amplitude m)
    match skill {
        Skill::Novice => (1.35, 0.35, 0.0002),
        Skill::Intermediate => (1.0, 0.15, 0.0001),
        Skill::Expert => (0.75, 0.05, 0.00005),
    }
}

/// Range of the primary submovement's share of the way, by skill.
fn primary_share(skill: Skill) -> (f64, f64) {
    match skill {
        Skill::Novice => (0.75, 0.9),
        Skill::Intermediate => (0.82, 0.94),
        Skill::Expert => (0.88, 0.97),
    }
}

/// How a move reaches its key: two overlapping minimum-jerk submovements (module docs).
#[derive(Clone, Copy)]
struct Submovements {
    /// Share of the way the primary covers.
    primary: f64,
    /// Fraction of the move's time at which the primary ends.
    primary_end: f64,
    /// Fraction of the move's time at which the corrective one starts (< `primary_end`).
    corrective_start: f64,
    /// The primary's sideways error, as a signed fraction of the distance.
    lateral: f64,
}

impl Submovements {
    /// One minimum-jerk move.
    const SINGLE: Submovements = Submovements { primary: 1.0, primary_end: 1.0, corrective_start: 0.5, lateral: 0.0 };

    /// `(primary, corrective)` progress at fraction `s` of the move, each in [0, 1].
    fn progress(&self, s: f64) -> (f64, f64) {
        let c = self.corrective_start;
        (min_jerk(s / self.primary_end), min_jerk((s - c) / (1.0 - c)))
    }
}

#[derive(Clone, Copy)]
struct Key {
    t: f64,
    p: Vector3<f64>,
    yaw: f64,
    g: f64,
    /// How the move that ends at this key is made.
    sub: Submovements,
}

/// One generated trial.
pub struct GeneratedTrial {
    pub name: String,
    pub kinematics_tsv: String,
    pub labels_txt: String,
    pub outcomes_csv: String,
    pub frames: usize,
}

struct Builder {
    rng: ChaCha8Rng,
    t: f64,
    keys: [Vec<Key>; ARM_COUNT],
    /// (t0, t1, label, success)
    segments: Vec<(f64, f64, String, bool)>,
    factor: f64,
    primary_share: (f64, f64),
}

impl Builder {
    /// A heavy-tailed duration (Touch, Grasp, Release) with mean `mean` before the skill factor.
    fn duration(&mut self, mean: f64) -> f64 {
        self.lognormal(mean, DURATION_SIGMA)
    }

    /// A lighter-tailed duration (Untouch, idle moves).
    fn duration_light(&mut self, mean: f64) -> f64 {
        self.lognormal(mean, DURATION_SIGMA_LIGHT)
    }

    /// `m · (floor + (1 − floor)·L)`, `L` lognormal of mean 1 (module docs).
    fn lognormal(&mut self, mean: f64, sigma: f64) -> f64 {
        let m = mean * self.factor;
        // Box–Muller.
        let u1: f64 = 1.0 - self.rng.random::<f64>();
        let u2: f64 = self.rng.random();
        let z = (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos();
        let l = (sigma * z - 0.5 * sigma * sigma).exp();
        (m * (DURATION_FLOOR + (1.0 - DURATION_FLOOR) * l)).clamp(0.2, DURATION_MAX_FACTOR * m)
    }

    /// The submovements of one move (module docs).
    fn submovements(&mut self) -> Submovements {
        let (lo, hi) = self.primary_share;
        let primary_end = self.rng.random_range(0.6..0.85);
        Submovements {
            primary: self.rng.random_range(lo..hi),
            primary_end,
            corrective_start: primary_end - self.rng.random_range(0.05..0.25),
            lateral: self.rng.random_range(-0.06..0.06),
        }
    }

    /// A key at (t, p, yaw, g) reached by fresh submovements.
    fn key(&mut self, t: f64, p: Vector3<f64>, yaw: f64, g: f64) -> Key {
        Key { t, p, yaw, g, sub: self.submovements() }
    }

    fn last(&self, arm: usize) -> Key {
        *self.keys[arm].last().unwrap_or(&Key {
            t: 0.0,
            p: Vector3::zeros(),
            yaw: 0.0,
            g: RELAXED,
            sub: Submovements::SINGLE,
        })
    }

    /// Holds `arm` where it is until `t` (a key with no motion).
    fn hold_until(&mut self, arm: usize, t: f64) {
        let k = self.last(arm);
        if k.t < t {
            self.keys[arm].push(Key { t, sub: Submovements::SINGLE, ..k });
        }
    }

    /// Moves `arm` to (p, yaw, g) over [t, t+d]; the other arm holds.
    fn go(&mut self, arm: usize, d: f64, p: Vector3<f64>, yaw: f64, g: f64) {
        let key = self.key(self.t + d, p, yaw, g);
        self.keys[arm].push(key);
    }

    /// A labelled MP of duration `d` for `arm`, ending at (p, yaw, g).
    /// `to` = (position, wrist yaw, gripper) at the end of the MP.
    fn mp(&mut self, label: String, success: bool, arm: usize, d: f64, to: (Vector3<f64>, f64, f64)) {
        let (p, yaw, g) = to;
        // Hold the arm where it is until now, then move.
        self.hold_until(arm, self.t);
        self.go(arm, d, p, yaw, g);
        self.segments.push((self.t, self.t + d, label, success));
        self.t += d;
    }

    fn idle(&mut self, d: f64) {
        self.t += d;
    }
}

fn sample(keys: &[Key], t: f64) -> (Vector3<f64>, f64, f64) {
    let i = keys.partition_point(|k| k.t <= t);
    if i == 0 {
        let k = keys[0];
        return (k.p, k.yaw, k.g);
    }
    if i >= keys.len() {
        let k = keys[keys.len() - 1];
        return (k.p, k.yaw, k.g);
    }
    let (a, b) = (keys[i - 1], keys[i]);
    let u = if b.t > a.t { (t - a.t) / (b.t - a.t) } else { 1.0 };
    let (p1, p2) = b.sub.progress(u);
    let w = b.sub.primary;
    let d = b.p - a.p;
    // Curved paths: bow sideways (perpendicular to the motion, in the horizontal plane); the
    // primary submovement misses sideways and the corrective one takes the miss back.
    let side = Vector3::new(-d.y, d.x, 0.0);
    let (bow, miss) = if side.norm() > 1e-9 {
        let unit = side.normalize();
        (unit * 0.15 * d.norm() * (std::f64::consts::PI * min_jerk(u)).sin(), unit * b.sub.lateral * d.norm())
    } else {
        (Vector3::zeros(), Vector3::zeros())
    };
    let p = a.p + (d * w + miss) * p1 + (d * (1.0 - w) - miss) * p2 + bow;
    let share = w * p1 + (1.0 - w) * p2;
    (p, a.yaw + (b.yaw - a.yaw) * share, a.g + (b.g - a.g) * share)
}

/// Generates one trial of subject `subject` (e.g. "S03") with the given skill.
pub fn generate_trial(subject: &str, trial: u32, skill: Skill, seed: u64) -> GeneratedTrial {
    let (factor, p_irregular, tremor) = skill_params(skill);
    let mut b = Builder {
        rng: ChaCha8Rng::seed_from_u64(seed),
        t: 0.0,
        keys: [Vec::new(), Vec::new()],
        segments: Vec::new(),
        factor,
        primary_share: primary_share(skill),
    };
    for arm in [R, L] {
        b.keys[arm].push(Key { t: 0.0, p: rest(arm), yaw: 0.0, g: RELAXED, sub: Submovements::SINGLE });
    }
    let board = PegBoard::default();
    let mut sources: Vec<usize> = (0..6).collect();
    let mut targets: Vec<usize> = (0..6).collect();
    for transfer in 0..3 {
        let si = sources.swap_remove(b.rng.random_range(0..sources.len()));
        let ti = targets.swap_remove(b.rng.random_range(0..targets.len()));
        let peg = source_pole(&board, si) + Vector3::new(0.0, 0.0, board.grasp_height_m);
        let pole = target_pole(&board, ti) + Vector3::new(0.0, 0.0, board.grasp_height_m);
        let jitter = |b: &mut Builder, s: f64| Vector3::new(b.rng.random_range(-s..s), b.rng.random_range(-s..s), 0.0);
        let yaw_l = b.rng.random_range(-0.5..0.5);
        let yaw_r = b.rng.random_range(-0.5..0.5);
        if transfer > 0 {
            let d = b.duration_light(0.8);
            b.idle(d);
        }
        // Touch(L, peg), possibly interrupted.
        if b.rng.random::<f64>() < p_irregular {
            let d = b.duration(table1::TOUCH_L_PEG) * 0.6;
            let near = peg + Vector3::new(0.0, 0.0, 0.01) + jitter(&mut b, 0.003);
            b.mp(format!("Touch(L, {OBJ})"), false, L, d, (near, yaw_l * 0.6, OPEN));
            let d = b.duration_light(0.7);
            b.mp(format!("Untouch(L, {OBJ})"), true, L, d, (near + Vector3::new(0.0, 0.0, 0.01), yaw_l * 0.6, OPEN));
            let d = b.duration(table1::TOUCH_L_PEG) * 0.4;
            b.mp(format!("Touch(L, {OBJ})"), true, L, d, (peg, yaw_l, OPEN));
        } else {
            let d = b.duration(table1::TOUCH_L_PEG);
            b.mp(format!("Touch(L, {OBJ})"), true, L, d, (peg, yaw_l, OPEN));
        }
        // Grasp(L), possibly failed and retried.
        if b.rng.random::<f64>() < p_irregular {
            let d = b.duration(table1::GRASP_L);
            let miss = peg + jitter(&mut b, 0.002);
            b.mp(format!("Grasp(L, {OBJ})"), false, L, d, (miss, yaw_l, CLOSED));
            let d = b.duration(0.5);
            b.mp(format!("Release(L, {OBJ})"), true, L, d, (peg, yaw_l, OPEN));
        }
        let d = b.duration(table1::GRASP_L);
        b.mp(format!("Grasp(L, {OBJ})"), true, L, d, (peg, yaw_l, CLOSED));
        // Untouch(peg, pole): straight up.
        let d = b.duration_light(table1::UNTOUCH_PEG_POLE);
        b.mp(format!("Untouch({OBJ}, Pole)"), true, L, d, (peg + Vector3::new(0.0, 0.0, board.lift_m), yaw_l, CLOSED));
        // Touch(R, peg): R comes to the exchange zone while L brings the peg there.
        let ex = Vector3::from(board.exchange_m);
        let d = b.duration(table1::TOUCH_R_PEG);
        let t0 = b.t;
        b.hold_until(L, t0);
        let k = b.key(t0 + 0.6 * d, ex + Vector3::new(-0.006, 0.0, 0.0), 0.0, CLOSED);
        b.keys[L].push(k);
        b.mp(format!("Touch(R, {OBJ})"), true, R, d, (ex + Vector3::new(0.006, 0.0, 0.0), yaw_r * 0.5, OPEN));
        let d = b.duration(table1::GRASP_R);
        b.mp(format!("Grasp(R, {OBJ})"), true, R, d, (ex + Vector3::new(0.004, 0.0, 0.0), yaw_r * 0.5, CLOSED));
        let d = b.duration(table1::RELEASE_L);
        b.mp(format!("Release(L, {OBJ})"), true, L, d, (ex + Vector3::new(-0.006, 0.0, 0.0), 0.0, OPEN));
        let d = b.duration_light(table1::UNTOUCH_L_PEG);
        b.mp(format!("Untouch(L, {OBJ})"), true, L, d, (rest(L), 0.0, RELAXED));
        // Touch(peg, pole): up and over, then down onto the target pole.
        let d = b.duration(table1::TOUCH_PEG_POLE);
        let above = pole + Vector3::new(0.0, 0.0, board.lift_m);
        let t0 = b.t;
        b.hold_until(R, t0);
        let k = b.key(t0 + 0.65 * d, above, yaw_r, CLOSED);
        b.keys[R].push(k);
        b.mp(format!("Touch({OBJ}, Pole)"), true, R, d, (pole, yaw_r, CLOSED));
        let d = b.duration(table1::RELEASE_R);
        b.mp(format!("Release(R, {OBJ})"), true, R, d, (pole, yaw_r, OPEN));
        // R returns to rest (Idle, as in the real labels).
        let d = b.duration_light(1.0);
        let k = b.key(b.t + d, rest(R), 0.0, RELAXED);
        b.keys[R].push(k);
        b.idle(d);
    }
    let total = b.t + 0.5;
    let frames = (total * RATE_HZ).ceil() as usize;
    // Tremor: per arm and axis, three sinusoids at 6–11 Hz; per arm, a 0.1–0.5 Hz envelope.
    let mut tremor_terms = [[[(0.0f64, 0.0f64); 3]; 3]; ARM_COUNT];
    for arm in tremor_terms.iter_mut() {
        for axis in arm.iter_mut() {
            for term in axis.iter_mut() {
                *term = (b.rng.random_range(6.0..11.0), b.rng.random_range(0.0..std::f64::consts::TAU));
            }
        }
    }
    let envelope: [(f64, f64); ARM_COUNT] =
        std::array::from_fn(|_| (b.rng.random_range(0.1..0.5), b.rng.random_range(0.0..std::f64::consts::TAU)));
    let mut kin = String::with_capacity(frames * 180);
    kin.push_str("PSM1_position_x\tPSM1_position_y\tPSM1_position_z\tPSM1_orientation_x\tPSM1_orientation_y\tPSM1_orientation_z\tPSM1_orientation_w\tPSM1_gripper_angle\tPSM2_position_x\tPSM2_position_y\tPSM2_position_z\tPSM2_orientation_x\tPSM2_orientation_y\tPSM2_orientation_z\tPSM2_orientation_w\tPSM2_gripper_angle\n");
    for k in 0..frames {
        let t = k as f64 / RATE_HZ;
        for arm in [R, L] {
            let (mut p, yaw, g) = sample(&b.keys[arm], t);
            let (f_env, ph_env) = envelope[arm];
            let amplitude = tremor * (0.6 + 0.4 * (std::f64::consts::TAU * f_env * t + ph_env).sin());
            for (axis, terms) in tremor_terms[arm].iter().enumerate() {
                p[axis] += terms.iter().map(|(f, ph)| (std::f64::consts::TAU * f * t + ph).sin()).sum::<f64>()
                    * amplitude
                    / 3.0;
            }
            let q = tool_orientation(arm, yaw);
            let q = q.quaternion();
            let sep = if arm == R { '\t' } else { '\n' };
            let _ = write!(
                kin,
                "{:.7}\t{:.7}\t{:.7}\t{:.7}\t{:.7}\t{:.7}\t{:.7}\t{:.6}{sep}",
                p.x, p.y, p.z, q.i, q.j, q.k, q.w, g
            );
        }
    }
    let mut labels = String::from("Start Stop Motion Primitive\n");
    let mut outcomes = String::from("start,stop,label,success\n");
    let mut next_free = 0usize;
    for (t0, t1, label, ok) in &b.segments {
        let start = ((t0 * RATE_HZ).round() as usize).max(next_free);
        let stop = ((t1 * RATE_HZ).round() as usize).saturating_sub(1).min(frames - 1);
        if stop < start {
            continue;
        }
        let _ = writeln!(labels, "{start} {stop} {label}");
        let _ = writeln!(outcomes, "{start},{stop},\"{label}\",{ok}");
        next_free = stop + 1;
    }
    GeneratedTrial {
        name: format!("Peg_Transfer_{subject}_T{trial:02}"),
        kinematics_tsv: kin,
        labels_txt: labels,
        outcomes_csv: outcomes,
        frames,
    }
}

/// Generates `subjects × trials` trials under `out` (see the module docs); returns the
/// manifest written.
pub fn generate_dataset(out: &Path, subjects: usize, trials: u32, seed: u64) -> std::io::Result<Manifest> {
    generate_dataset_with_progress(out, subjects, trials, seed, |_, _| {})
}

/// [`generate_dataset`], calling `on_trial(done, total)` after each trial is written (for a
/// progress bar); `done` runs from 1 to `total = subjects × trials`, in order.
pub fn generate_dataset_with_progress(
    out: &Path,
    subjects: usize,
    trials: u32,
    seed: u64,
    mut on_trial: impl FnMut(u64, u64),
) -> std::io::Result<Manifest> {
    let total = subjects as u64 * u64::from(trials);
    let mut done = 0u64;
    for d in ["kinematics", "motion_primitives", "outcomes"] {
        std::fs::create_dir_all(out.join(d))?;
    }
    let mut manifest = Manifest {
        synthetic: true,
        generator: Some(GENERATOR.into()),
        seed: Some(seed),
        frame: Some(teleop_protocol::frame::TASK_FRAME.into()),
        ..Default::default()
    };
    for s in 0..subjects {
        let subject = format!("S{:02}", s + 1);
        let skill = skill_of(s, subjects);
        manifest.skills.insert(subject.clone(), skill);
        for t in 1..=trials {
            let trial_seed = seed ^ ((s as u64 + 1) << 32) ^ (t as u64).wrapping_mul(0x9E37_79B9);
            let g = generate_trial(&subject, t, skill, trial_seed);
            std::fs::write(out.join("kinematics").join(format!("{}.csv", g.name)), &g.kinematics_tsv)?;
            std::fs::write(out.join("motion_primitives").join(format!("{}.txt", g.name)), &g.labels_txt)?;
            std::fs::write(out.join("outcomes").join(format!("{}.csv", g.name)), &g.outcomes_csv)?;
            done += 1;
            on_trial(done, total);
        }
    }
    let json = serde_json::to_string_pretty(&manifest).map_err(std::io::Error::other)?;
    std::fs::write(out.join("manifest.json"), json)?;
    Ok(manifest)
}

/// A SYNTHETIC recorded console session as console-CSV text in the study's device units: a
/// generated trial's path (subject S01, intermediate, `seed`) sampled, cubic as the console
/// samples, for `seconds` at `rate_hz` with ±0.2 ms of seeded timing jitter, the clutch released for 1 s every 15 s,
/// written by [`crate::console_csv::write_console_csv`] under `scale`. For trying
/// `--source console-csv:` and `--data console-csv:` without real data; the caller names the
/// file so that it says synthetic.
pub fn console_session_csv(
    seconds: f64,
    rate_hz: f64,
    seed: u64,
    scale: &crate::console_csv::ConsoleCsvScale,
) -> Result<String, crate::compass::DataError> {
    let g = generate_trial("S01", 1, Skill::Intermediate, seed);
    let trial = crate::compass::parse_kinematics(&g.kinematics_tsv, Path::new(&g.name))?;
    let span_s = seconds.min(trial.duration_s()).max(0.0);
    let n = if rate_hz > 0.0 && rate_hz.is_finite() { (span_s * rate_hz).floor() as usize + 1 } else { 1 };
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xc0_501e);
    let mut times: Vec<f64> = (0..n).map(|k| k as f64 / rate_hz + rng.random_range(-2e-4..2e-4)).collect();
    times[0] = 0.0;
    for k in 1..n {
        times[k] = times[k].max(times[k - 1]);
    }
    let poses: Vec<_> =
        times.iter().map(|&t| crate::dataset::pose_at(&trial, t, crate::interpolation::Interpolation::Cubic)).collect();
    let pedal: Vec<bool> = times.iter().map(|&t| t % 15.0 < 14.0).collect();
    Ok(crate::console_csv::write_console_csv(&times, &poses, &pedal, scale, 1.7e9))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_bytes_other_seed_other_bytes() {
        let a = generate_trial("S01", 1, Skill::Intermediate, 7);
        let b = generate_trial("S01", 1, Skill::Intermediate, 7);
        let c = generate_trial("S01", 1, Skill::Intermediate, 8);
        assert_eq!(a.kinematics_tsv, b.kinematics_tsv);
        assert_eq!(a.labels_txt, b.labels_txt);
        assert_ne!(a.kinematics_tsv, c.kinematics_tsv);
    }

    /// Local maxima of the speed along a move from `a` to `b` (x only, no bow: a vertical move).
    fn speed_peaks(sub: Submovements) -> usize {
        let a = Key { t: 0.0, p: Vector3::zeros(), yaw: 0.0, g: 0.0, sub: Submovements::SINGLE };
        let b = Key { t: 1.0, p: Vector3::new(0.0, 0.0, 0.02), yaw: 0.0, g: 0.0, sub };
        let keys = [a, b];
        let z: Vec<f64> = (0..=1000).map(|k| sample(&keys, k as f64 / 1000.0).0.z).collect();
        let v: Vec<f64> = z.windows(2).map(|w| w[1] - w[0]).collect();
        v.windows(3).filter(|w| w[1] > w[0] && w[1] >= w[2] && w[1] > 1e-7).count()
    }

    #[test]
    fn a_move_is_two_submovements_and_ends_on_its_target() {
        assert_eq!(speed_peaks(Submovements::SINGLE), 1, "minimum jerk: one bell");
        let two = Submovements { primary: 0.85, primary_end: 0.7, corrective_start: 0.6, lateral: 0.0 };
        assert_eq!(speed_peaks(two), 2, "a primary and a corrective submovement");
        let a = Key { t: 0.0, p: Vector3::zeros(), yaw: 0.0, g: 0.0, sub: Submovements::SINGLE };
        let b = Key {
            t: 1.0,
            p: Vector3::new(0.02, 0.01, 0.0),
            yaw: 0.3,
            g: 0.9,
            sub: Submovements { lateral: 0.06, ..two },
        };
        let (p, yaw, g) = sample(&[a, b], 1.0 - 1e-12);
        assert!((p - b.p).norm() < 1e-9 && (yaw - 0.3).abs() < 1e-9 && (g - 0.9).abs() < 1e-9);
        // Mid-move, the primary's sideways miss shows.
        let mid = sample(&[a, b], 0.65).0;
        let straight = b.p * (mid - a.p).dot(&b.p) / b.p.norm_squared();
        assert!((mid - straight).norm() > 1e-4, "{mid:?}");
    }

    #[test]
    fn skills_follow_desk_proportions() {
        let s: Vec<Skill> = (0..8).map(|i| skill_of(i, 8)).collect();
        assert_eq!(s.iter().filter(|k| **k == Skill::Novice).count(), 2);
        assert_eq!(s.iter().filter(|k| **k == Skill::Intermediate).count(), 4);
        assert_eq!(s.iter().filter(|k| **k == Skill::Expert).count(), 2);
    }
}
