//! Live input: a person drives the two arms from a keyboard or a gamepad.
//!
//! Sans-IO. The shells (`master-console stream --source keyboard|gamepad`) turn key bytes or
//! gamepad events into [`LiveEvent`]s with [`KeyParser`] and [`pad_events`]; [`LiveTeleop`]
//! takes them with the time and gives the commanded poses of both arms at any later time, as
//! every other [`crate::source::CommandSource`] does. The console samples it at its send rate
//! and sends the frame-to-frame deltas, so nothing here knows about rates, threads or the
//! network.
//!
//! Safety, in the order the poses pass through it:
//! - **Dead-man clutch.** Nothing moves unless it is engaged, and the command's
//!   `PEDAL_ENGAGED` flag says whether it is. On a gamepad it is a held button (released
//!   means disengaged). A terminal reports key presses but not releases, so on the keyboard
//!   Space engages it and it releases itself after [`LiveConfig::keyboard_deadman_s`] without a
//!   key (each motion key renews it), or at once on Space or Esc.
//! - **Speed.** Every axis is driven at most at its full speed × the motion scale, and a step is
//!   integrated over at most [`LiveConfig::max_step_s`]: a late sample loses motion, it never
//!   jumps.
//! - **Envelope.** The commanded pose stays within [`LiveConfig::workspace_half_extent_m`] of
//!   where it started on each axis, [`LiveConfig::max_rotation_rad`] of its start orientation,
//!   and the gripper within ± [`LiveConfig::gripper_range_rad`] of its start. The patient side
//!   applies its own limits as well; these keep a stuck key from walking the target away.
//! - **Bad input.** A non-finite stick value counts as centred.

use nalgebra::{UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use teleop_protocol::pose::ArmPose;
use teleop_protocol::wire::ARM_COUNT;
use thiserror::Error;

use crate::source::SourceSample;

/// `[live]` of `configs/console.toml`: speeds at motion scale 1, the scale, the envelope.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LiveConfig {
    /// Motion scale at start (the dVRK's master-to-slave scale plays the same part): every
    /// speed below is multiplied by it. `-` and `=` (or `+`) step it by a factor of 2^(1/2).
    pub scale: f64,
    /// The smallest and largest scale the keys reach.
    pub scale_min: f64,
    pub scale_max: f64,
    /// Tool-tip speed at full deflection and scale 1, m/s.
    pub max_speed_m_s: f64,
    /// Rotation rate at full deflection and scale 1, rad/s.
    pub max_rate_rad_s: f64,
    /// Gripper opening rate at full deflection and scale 1, rad/s.
    pub gripper_rate_rad_s: f64,
    /// The commanded position stays within this distance of its start on each axis, m.
    pub workspace_half_extent_m: f64,
    /// The commanded orientation stays within this angle of its start, rad.
    pub max_rotation_rad: f64,
    /// The gripper stays within ± this of its start angle, rad.
    pub gripper_range_rad: f64,
    /// A key press drives its axis for this long; a held key's auto-repeat keeps it going, s.
    pub key_hold_s: f64,
    /// The keyboard's dead-man clutch releases itself this long after the last key, s.
    pub keyboard_deadman_s: f64,
    /// Stick deflections below this fraction count as centred.
    pub stick_deadzone: f64,
    /// Motion is integrated over at most this long per sample: a late sample loses motion
    /// rather than jumping, s.
    pub max_step_s: f64,
}

impl Default for LiveConfig {
    fn default() -> Self {
        Self {
            scale: 0.5,
            scale_min: 0.1,
            scale_max: 1.0,
            max_speed_m_s: 0.05,
            max_rate_rad_s: 0.8,
            gripper_rate_rad_s: 1.5,
            workspace_half_extent_m: 0.05,
            max_rotation_rad: 1.0,
            gripper_range_rad: 0.6,
            key_hold_s: 0.12,
            keyboard_deadman_s: 2.0,
            stick_deadzone: 0.1,
            max_step_s: 0.05,
        }
    }
}

#[derive(Debug, Error, PartialEq)]
#[error("[live] {key} = {value}: {why}")]
pub struct LiveConfigError {
    pub key: &'static str,
    pub value: f64,
    pub why: &'static str,
}

impl LiveConfig {
    pub fn validate(&self) -> Result<(), LiveConfigError> {
        let positive = [
            ("scale_min", self.scale_min),
            ("max_speed_m_s", self.max_speed_m_s),
            ("max_rate_rad_s", self.max_rate_rad_s),
            ("gripper_rate_rad_s", self.gripper_rate_rad_s),
            ("workspace_half_extent_m", self.workspace_half_extent_m),
            ("max_rotation_rad", self.max_rotation_rad),
            ("gripper_range_rad", self.gripper_range_rad),
            ("key_hold_s", self.key_hold_s),
            ("keyboard_deadman_s", self.keyboard_deadman_s),
            ("max_step_s", self.max_step_s),
        ];
        for (key, value) in positive {
            if !(value > 0.0 && value.is_finite()) {
                return Err(LiveConfigError { key, value, why: "must be a positive number" });
            }
        }
        // Bounds a person could mean at the bedside, not limits of the code: 0.5 m/s or a
        // 20 cm envelope is already far outside a surgical tool's working speeds and space.
        let bounded = [
            ("max_speed_m_s", self.max_speed_m_s, 0.5),
            ("workspace_half_extent_m", self.workspace_half_extent_m, 0.2),
            ("max_rotation_rad", self.max_rotation_rad, std::f64::consts::PI),
            ("max_step_s", self.max_step_s, 0.5),
        ];
        for (key, value, max) in bounded {
            if value > max {
                return Err(LiveConfigError {
                    key,
                    value,
                    why: "is larger than any surgical use (see configs/console.toml)",
                });
            }
        }
        if !(self.scale_max >= self.scale_min && self.scale_max <= 1.0) {
            return Err(LiveConfigError { key: "scale_max", value: self.scale_max, why: "must be in [scale_min, 1]" });
        }
        if !(self.scale >= self.scale_min && self.scale <= self.scale_max) {
            return Err(LiveConfigError { key: "scale", value: self.scale, why: "must be in [scale_min, scale_max]" });
        }
        if !(0.0..1.0).contains(&self.stick_deadzone) {
            return Err(LiveConfigError {
                key: "stick_deadzone",
                value: self.stick_deadzone,
                why: "must be in [0, 1)",
            });
        }
        Ok(())
    }
}

/// One driven degree of freedom of the selected arm (world = the arm's base frame).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Axis {
    X,
    Y,
    Z,
    Roll,
    Pitch,
    Yaw,
    /// Positive opens the jaws.
    Grip,
}

const AXES: usize = 7;

impl Axis {
    fn index(self) -> usize {
        self as usize
    }
}

/// What a key or a gamepad input means.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum LiveEvent {
    /// A key press: drive `axis` at full speed in the direction of `sign` (±1) for
    /// [`LiveConfig::key_hold_s`]; a repeat renews it.
    Nudge {
        axis: Axis,
        sign: f64,
    },
    /// A stick or trigger: drive `axis` at `value` ∈ [-1, 1] of full speed until the next value.
    Stick {
        axis: Axis,
        value: f64,
    },
    /// The keyboard's Space: engage the dead-man clutch, or release it when engaged.
    DeadManToggle,
    /// Release the dead-man clutch (Esc).
    DeadManRelease,
    /// The gamepad's dead-man button, held or released.
    DeadManHeld(bool),
    SelectArm(usize),
    OtherArm,
    ScaleUp,
    ScaleDown,
    /// Ask for the surgeon's reset (E-Stop) or the abort of the autonomy: for the shell.
    Reset,
    Abort,
    /// The gamepad is gone: release everything.
    Disconnected,
}

/// What the shell has to do after an event.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Request {
    Reset,
    Abort,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum DeadMan {
    Released,
    /// Keyboard: engaged until this time (s).
    Until(f64),
    /// Gamepad: engaged while the button is held.
    Held,
}

/// The live teleoperation state: both arms' commanded poses, the selected arm, the scale, the
/// dead-man clutch and what drives each axis.
#[derive(Clone, Debug)]
pub struct LiveTeleop {
    config: LiveConfig,
    start: [ArmPose; ARM_COUNT],
    poses: [ArmPose; ARM_COUNT],
    arm: usize,
    scale: f64,
    dead_man: DeadMan,
    /// Per axis: stick value, and until when a key nudge drives it (with its sign).
    stick: [f64; AXES],
    nudge: [(f64, f64); AXES],
    now_s: f64,
    /// Motion keys pressed while the clutch was released (they moved nothing).
    pub ignored_while_released: u64,
}

impl LiveTeleop {
    /// Starts at `start` (the arms' poses at time 0) with PSM1 selected.
    pub fn new(config: LiveConfig, start: [ArmPose; ARM_COUNT]) -> Self {
        let scale = config.scale;
        Self {
            config,
            start,
            poses: start,
            arm: 0,
            scale,
            dead_man: DeadMan::Released,
            stick: [0.0; AXES],
            nudge: [(f64::NEG_INFINITY, 0.0); AXES],
            now_s: 0.0,
            ignored_while_released: 0,
        }
    }

    pub fn selected_arm(&self) -> usize {
        self.arm
    }

    pub fn scale(&self) -> f64 {
        self.scale
    }

    /// Whether the dead-man clutch is engaged at the last time given.
    pub fn engaged(&self) -> bool {
        match self.dead_man {
            DeadMan::Released => false,
            DeadMan::Until(t) => self.now_s < t,
            DeadMan::Held => true,
        }
    }

    /// Moves time on to `now_s`, then takes `event`; says what the shell must send.
    pub fn apply(&mut self, now_s: f64, event: LiveEvent) -> Option<Request> {
        self.advance(now_s);
        match event {
            LiveEvent::Nudge { axis, sign } => {
                if self.engaged() {
                    self.nudge[axis.index()] = (self.now_s + self.config.key_hold_s, sign.signum());
                    self.renew_keyboard_dead_man();
                } else {
                    self.ignored_while_released += 1;
                }
            }
            LiveEvent::Stick { axis, value } => {
                self.stick[axis.index()] = self.deadzoned(value);
            }
            LiveEvent::DeadManToggle => {
                self.dead_man = if self.engaged() {
                    self.release_all();
                    DeadMan::Released
                } else {
                    DeadMan::Until(self.now_s + self.config.keyboard_deadman_s)
                };
            }
            LiveEvent::DeadManRelease | LiveEvent::DeadManHeld(false) => {
                self.release_all();
                self.dead_man = DeadMan::Released;
            }
            LiveEvent::DeadManHeld(true) => self.dead_man = DeadMan::Held,
            LiveEvent::Disconnected => {
                self.release_all();
                self.stick = [0.0; AXES];
                self.dead_man = DeadMan::Released;
            }
            LiveEvent::SelectArm(arm) if arm < ARM_COUNT => self.select(arm),
            LiveEvent::SelectArm(_) => {}
            LiveEvent::OtherArm => self.select((self.arm + 1) % ARM_COUNT),
            LiveEvent::ScaleUp => self.scale = (self.scale * std::f64::consts::SQRT_2).min(self.config.scale_max),
            LiveEvent::ScaleDown => self.scale = (self.scale / std::f64::consts::SQRT_2).max(self.config.scale_min),
            LiveEvent::Reset => return Some(Request::Reset),
            LiveEvent::Abort => return Some(Request::Abort),
        }
        None
    }

    /// The surgeon's state at `now_s` (times before the last one given count as it).
    pub fn sample(&mut self, now_s: f64) -> SourceSample {
        self.advance(now_s);
        SourceSample { poses: self.poses, pedal_engaged: self.engaged(), motion_primitive: [None; ARM_COUNT] }
    }

    fn select(&mut self, arm: usize) {
        if arm != self.arm {
            // The other arm starts still: no key or stick carries over.
            self.release_all();
            self.arm = arm;
        }
    }

    fn release_all(&mut self) {
        self.nudge = [(f64::NEG_INFINITY, 0.0); AXES];
    }

    fn renew_keyboard_dead_man(&mut self) {
        if let DeadMan::Until(_) = self.dead_man {
            self.dead_man = DeadMan::Until(self.now_s + self.config.keyboard_deadman_s);
        }
    }

    fn deadzoned(&self, value: f64) -> f64 {
        if !value.is_finite() || value.abs() < self.config.stick_deadzone {
            return 0.0;
        }
        value.clamp(-1.0, 1.0)
    }

    /// Integrates the driven axes from the last time to `now_s`, over the part of it in which
    /// the clutch was engaged and at most `max_step_s`, then keeps the pose in its envelope.
    fn advance(&mut self, now_s: f64) {
        // A time not after the last one (or NaN) moves nothing.
        if now_s.partial_cmp(&self.now_s) != Some(std::cmp::Ordering::Greater) {
            return;
        }
        let from = self.now_s;
        let engaged_until = match self.dead_man {
            DeadMan::Released => from,
            DeadMan::Until(t) => t.min(now_s),
            DeadMan::Held => now_s,
        };
        let window_s = (engaged_until - from).clamp(0.0, self.config.max_step_s);
        let mut drive = [0.0; AXES];
        for (i, d) in drive.iter_mut().enumerate() {
            let (until, sign) = self.nudge[i];
            let nudged_s = (until.min(from + window_s) - from).max(0.0);
            // Seconds of full speed: a stick for the whole window, a key for its part of it.
            *d = self.stick[i] * window_s + sign * nudged_s;
        }
        self.now_s = now_s;
        if window_s > 0.0 {
            self.move_selected(drive);
        }
    }

    fn move_selected(&mut self, full_speed_s: [f64; AXES]) {
        let c = &self.config;
        let (start, pose) = (self.start[self.arm], &mut self.poses[self.arm]);
        let s = self.scale;
        let dp = Vector3::new(full_speed_s[0], full_speed_s[1], full_speed_s[2]) * c.max_speed_m_s * s;
        let half = c.workspace_half_extent_m;
        let offset = (pose.position_m + dp - start.position_m).map(|v| v.clamp(-half, half));
        pose.position_m = start.position_m + offset;
        let dw = Vector3::new(full_speed_s[3], full_speed_s[4], full_speed_s[5]) * c.max_rate_rad_s * s;
        let mut q = UnitQuaternion::from_scaled_axis(dw) * pose.orientation;
        q.renormalize();
        let from_start = q * start.orientation.inverse();
        if from_start.angle() > c.max_rotation_rad {
            let axis = from_start.axis().map_or(Vector3::z(), |a| a.into_inner());
            q = UnitQuaternion::from_scaled_axis(axis * c.max_rotation_rad) * start.orientation;
        }
        pose.orientation = q;
        let g = pose.gripper_rad + full_speed_s[6] * c.gripper_rate_rad_s * s;
        pose.gripper_rad = g.clamp(start.gripper_rad - c.gripper_range_rad, start.gripper_rad + c.gripper_range_rad);
    }
}

/// A key of the terminal, as [`KeyParser`] reads it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Key {
    Char(char),
    Up,
    Down,
    Left,
    Right,
    Esc,
}

/// The keyboard mapping (`master-console stream --help` and the README show the same table).
pub const KEYBOARD_HELP: &str = "\
Space        dead-man clutch: engage / release (releases itself after [live] keyboard_deadman_s without a key)
Esc          release the clutch
1 2 Tab      select PSM1 / PSM2 / the other arm
a d  ← →     −x / +x        w s  ↑ ↓     +y / −y       e q    +z / −z
u o          roll + / −     i k          pitch + / −   j l    yaw + / −
v c          open / close the gripper
- =  (+)     motion scale down / up (×2^(−1/2), ×2^(1/2))
R            surgeon reset (leaves E-Stop)      X   abort the autonomy (Long-Term Recovery)
Ctrl-C       stop streaming";

/// The event a key means, if any.
pub fn key_event(key: Key) -> Option<LiveEvent> {
    use Axis::*;
    let nudge = |axis, sign| Some(LiveEvent::Nudge { axis, sign });
    match key {
        Key::Up => nudge(Y, 1.0),
        Key::Down => nudge(Y, -1.0),
        Key::Left => nudge(X, -1.0),
        Key::Right => nudge(X, 1.0),
        Key::Esc => Some(LiveEvent::DeadManRelease),
        Key::Char(c) => match c {
            ' ' => Some(LiveEvent::DeadManToggle),
            '1' => Some(LiveEvent::SelectArm(0)),
            '2' => Some(LiveEvent::SelectArm(1)),
            '\t' => Some(LiveEvent::OtherArm),
            'a' => nudge(X, -1.0),
            'd' => nudge(X, 1.0),
            'w' => nudge(Y, 1.0),
            's' => nudge(Y, -1.0),
            'e' => nudge(Z, 1.0),
            'q' => nudge(Z, -1.0),
            'u' => nudge(Roll, 1.0),
            'o' => nudge(Roll, -1.0),
            'i' => nudge(Pitch, 1.0),
            'k' => nudge(Pitch, -1.0),
            'j' => nudge(Yaw, 1.0),
            'l' => nudge(Yaw, -1.0),
            'v' => nudge(Grip, 1.0),
            'c' => nudge(Grip, -1.0),
            '-' => Some(LiveEvent::ScaleDown),
            '=' | '+' => Some(LiveEvent::ScaleUp),
            'R' => Some(LiveEvent::Reset),
            'X' => Some(LiveEvent::Abort),
            _ => None,
        },
    }
}

/// Splits the bytes a terminal in non-canonical mode sends into keys: characters (UTF-8),
/// the arrow keys' escape sequences (`ESC [ A`..`D`, also `ESC O A`..), a lone Esc. A sequence
/// cut across two reads is completed by the next one; unknown sequences are skipped.
#[derive(Debug, Default)]
pub struct KeyParser {
    pending: Vec<u8>,
}

impl KeyParser {
    pub fn push(&mut self, bytes: &[u8], out: &mut Vec<Key>) {
        self.pending.extend_from_slice(bytes);
        let mut i = 0;
        let p = &self.pending;
        while i < p.len() {
            if p[i] == 0x1b {
                match (p.get(i + 1), p.get(i + 2)) {
                    (None, _) if bytes.len() == 1 => {
                        out.push(Key::Esc);
                        i += 1;
                    }
                    (None, _) | (Some(b'[' | b'O'), None) => break,
                    (Some(b'[' | b'O'), Some(&c)) => {
                        let key = match c {
                            b'A' => Some(Key::Up),
                            b'B' => Some(Key::Down),
                            b'C' => Some(Key::Right),
                            b'D' => Some(Key::Left),
                            _ => None,
                        };
                        out.extend(key);
                        // Skip the rest of a longer CSI sequence (parameters, then a final byte).
                        let mut j = i + 2;
                        while key.is_none() && j < p.len() && !(0x40..=0x7e).contains(&p[j]) {
                            j += 1;
                        }
                        i = j + 1;
                    }
                    (Some(_), _) => {
                        out.push(Key::Esc);
                        i += 1;
                    }
                }
                continue;
            }
            let width = utf8_width(p[i]);
            if i + width > p.len() {
                break;
            }
            if let Some(c) = std::str::from_utf8(&p[i..i + width]).ok().and_then(|s| s.chars().next()) {
                out.push(Key::Char(c));
            }
            i += width;
        }
        self.pending.drain(..i.min(self.pending.len()));
    }
}

fn utf8_width(first: u8) -> usize {
    match first {
        0xc0..=0xdf => 2,
        0xe0..=0xef => 3,
        0xf0..=0xf7 => 4,
        _ => 1,
    }
}

/// A gamepad input in the standard layout (the gilrs shell converts its events to these).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum PadInput {
    /// A stick axis in [-1, 1] (up and right positive).
    Axis(PadAxis, f64),
    /// A button, pressed or released; for the analog triggers, `value` in [0, 1].
    Button {
        button: PadButton,
        pressed: bool,
        value: f64,
    },
    Disconnected,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PadAxis {
    LeftStickX,
    LeftStickY,
    RightStickX,
    RightStickY,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PadButton {
    /// The left shoulder button (LB, L1): the dead-man clutch, held.
    LeftShoulder,
    RightShoulder,
    /// Analog triggers (LT/L2, RT/R2): open and close the gripper.
    LeftTrigger,
    RightTrigger,
    DPadUp,
    DPadDown,
    DPadLeft,
    DPadRight,
    /// Y / triangle.
    North,
    /// B / circle.
    East,
    /// X / square.
    West,
    Start,
    Select,
}

/// The gamepad mapping (the same actions as the keyboard's).
pub const GAMEPAD_HELP: &str = "\
LB (L1), held       dead-man clutch: nothing moves unless it is held
left stick          x (right +), y (up +)          right stick   z (up +), yaw (right −)
d-pad ↑ ↓           pitch + / −                    d-pad ← →     roll + / −
LT / RT             open / close the gripper (analog)
RB                  the other arm                  Y (△)         the other arm
X (□) / B (○)       motion scale down / up
Start               surgeon reset (leaves E-Stop)  Back/Select   abort the autonomy";

/// The events a gamepad input means. `triggers` holds the last trigger values (open, close):
/// the gripper is driven by their difference.
pub fn pad_events(input: PadInput, triggers: &mut [f64; 2]) -> Vec<LiveEvent> {
    use LiveEvent::*;
    let stick = |axis, value: f64| Stick { axis, value };
    let held = |pressed: bool, sign: f64| if pressed { sign } else { 0.0 };
    match input {
        PadInput::Axis(a, v) => vec![match a {
            PadAxis::LeftStickX => stick(Axis::X, v),
            PadAxis::LeftStickY => stick(Axis::Y, v),
            PadAxis::RightStickY => stick(Axis::Z, v),
            PadAxis::RightStickX => stick(Axis::Yaw, -v),
        }],
        PadInput::Button { button, pressed, value } => match button {
            PadButton::LeftShoulder => vec![DeadManHeld(pressed)],
            PadButton::RightShoulder | PadButton::North if pressed => vec![OtherArm],
            PadButton::LeftTrigger | PadButton::RightTrigger => {
                let v = if value.is_finite() { value.clamp(0.0, 1.0) } else { 0.0 };
                triggers[usize::from(button == PadButton::RightTrigger)] = if pressed { v } else { 0.0 };
                vec![stick(Axis::Grip, triggers[0] - triggers[1])]
            }
            PadButton::DPadUp => vec![stick(Axis::Pitch, held(pressed, 1.0))],
            PadButton::DPadDown => vec![stick(Axis::Pitch, held(pressed, -1.0))],
            PadButton::DPadLeft => vec![stick(Axis::Roll, held(pressed, 1.0))],
            PadButton::DPadRight => vec![stick(Axis::Roll, held(pressed, -1.0))],
            PadButton::West if pressed => vec![ScaleDown],
            PadButton::East if pressed => vec![ScaleUp],
            PadButton::Start if pressed => vec![Reset],
            PadButton::Select if pressed => vec![Abort],
            _ => vec![],
        },
        PadInput::Disconnected => {
            *triggers = [0.0; 2];
            vec![Disconnected]
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn teleop() -> LiveTeleop {
        LiveTeleop::new(LiveConfig::default(), [ArmPose::identity(); ARM_COUNT])
    }

    /// Samples every 2 ms (the console's 500 Hz) from `from_s` to `to_s`.
    fn run(t: &mut LiveTeleop, from_s: f64, to_s: f64) -> SourceSample {
        let mut s = t.sample(from_s);
        let mut now = from_s;
        while now < to_s {
            now = (now + 0.002).min(to_s);
            s = t.sample(now);
        }
        s
    }

    #[test]
    fn nothing_moves_while_the_dead_man_clutch_is_released() {
        let mut t = teleop();
        t.apply(0.0, LiveEvent::Nudge { axis: Axis::X, sign: 1.0 });
        t.apply(0.0, LiveEvent::Stick { axis: Axis::Y, value: 1.0 });
        let s = run(&mut t, 0.0, 1.0);
        assert!(!s.pedal_engaged);
        assert_eq!(s.poses[0], ArmPose::identity());
        assert_eq!(t.ignored_while_released, 1);
    }

    #[test]
    fn a_key_press_moves_the_selected_arm_by_speed_times_scale_times_hold() {
        let mut t = teleop();
        t.apply(0.0, LiveEvent::DeadManToggle);
        t.apply(0.1, LiveEvent::Nudge { axis: Axis::X, sign: 1.0 });
        let s = run(&mut t, 0.1, 1.0);
        let c = LiveConfig::default();
        let expected = c.max_speed_m_s * c.scale * c.key_hold_s;
        assert!((s.poses[0].position_m.x - expected).abs() < 1e-12, "{}", s.poses[0].position_m.x);
        assert_eq!(s.poses[0].position_m.y, 0.0);
        assert_eq!(s.poses[1], ArmPose::identity(), "the other arm does not move");
        assert!(s.pedal_engaged);
    }

    #[test]
    fn the_scale_keys_step_the_motion_and_stop_at_their_bounds() {
        let mut t = teleop();
        t.apply(0.0, LiveEvent::ScaleDown);
        assert!((t.scale() - 0.5 / 2f64.sqrt()).abs() < 1e-12);
        for _ in 0..20 {
            t.apply(0.0, LiveEvent::ScaleUp);
        }
        assert_eq!(t.scale(), 1.0);
        t.apply(0.0, LiveEvent::DeadManHeld(true));
        t.apply(0.0, LiveEvent::Stick { axis: Axis::Z, value: -1.0 });
        let s = run(&mut t, 0.0, 0.2);
        assert!((s.poses[0].position_m.z + 0.05 * 0.2).abs() < 1e-9, "{}", s.poses[0].position_m.z);
    }

    #[test]
    fn the_keyboard_clutch_releases_itself_and_a_key_renews_it() {
        let c = LiveConfig::default();
        let mut t = teleop();
        t.apply(0.0, LiveEvent::DeadManToggle);
        run(&mut t, 0.0, c.keyboard_deadman_s - 0.5);
        assert!(t.engaged());
        t.apply(c.keyboard_deadman_s - 0.5, LiveEvent::Nudge { axis: Axis::Y, sign: -1.0 });
        run(&mut t, c.keyboard_deadman_s - 0.5, c.keyboard_deadman_s + 0.5);
        assert!(t.engaged(), "the key renewed it");
        run(&mut t, c.keyboard_deadman_s + 0.5, 2.0 * c.keyboard_deadman_s);
        assert!(!t.engaged(), "released after the timeout without a key");
        t.apply(2.0 * c.keyboard_deadman_s, LiveEvent::DeadManToggle);
        assert!(t.engaged());
        t.apply(2.0 * c.keyboard_deadman_s, LiveEvent::DeadManToggle);
        assert!(!t.engaged(), "Space again releases it");
    }

    #[test]
    fn a_stuck_input_stays_inside_the_envelope_and_a_late_sample_does_not_jump() {
        let c = LiveConfig::default();
        let mut t = teleop();
        t.apply(0.0, LiveEvent::DeadManHeld(true));
        for axis in [Axis::X, Axis::Yaw, Axis::Grip] {
            t.apply(0.0, LiveEvent::Stick { axis, value: 1.0 });
        }
        let s = run(&mut t, 0.0, 60.0);
        let p = s.poses[0];
        assert!((p.position_m.x - c.workspace_half_extent_m).abs() < 1e-12);
        assert!(p.orientation.angle() <= c.max_rotation_rad + 1e-9);
        assert!((p.gripper_rad - c.gripper_range_rad).abs() < 1e-12);
        // One sample 10 s late moves at most max_step_s of motion.
        t.apply(60.0, LiveEvent::Stick { axis: Axis::X, value: -1.0 });
        let before = t.sample(60.0).poses[0].position_m.x;
        let after = t.sample(70.0).poses[0].position_m.x;
        let bound = c.max_speed_m_s * c.scale * c.max_step_s;
        assert!((before - after - bound).abs() < 1e-12, "{before} -> {after}");
    }

    #[test]
    fn selecting_the_other_arm_stops_the_first_and_nan_sticks_are_centred() {
        let mut t = teleop();
        t.apply(0.0, LiveEvent::DeadManToggle);
        t.apply(0.0, LiveEvent::Nudge { axis: Axis::Z, sign: 1.0 });
        t.apply(0.01, LiveEvent::OtherArm);
        t.apply(0.01, LiveEvent::Nudge { axis: Axis::X, sign: -1.0 });
        t.apply(0.01, LiveEvent::Stick { axis: Axis::Y, value: f64::NAN });
        let s = run(&mut t, 0.01, 1.0);
        assert!(s.poses.iter().all(|p| p.is_finite()));
        assert!(s.poses[0].position_m.z > 0.0 && s.poses[0].position_m.z < 0.001, "only 10 ms on PSM1");
        assert!(s.poses[1].position_m.x < 0.0 && s.poses[1].position_m.y == 0.0);
        assert_eq!(t.selected_arm(), 1);
    }

    #[test]
    fn requests_go_to_the_shell() {
        let mut t = teleop();
        assert_eq!(t.apply(0.0, LiveEvent::Reset), Some(Request::Reset));
        assert_eq!(t.apply(0.0, LiveEvent::Abort), Some(Request::Abort));
        assert_eq!(t.apply(0.0, LiveEvent::ScaleUp), None);
    }

    #[test]
    fn the_key_parser_reads_characters_arrows_and_split_sequences() {
        let mut p = KeyParser::default();
        let mut keys = Vec::new();
        p.push(b"d \x1b[A\x1b[", &mut keys);
        assert_eq!(keys, vec![Key::Char('d'), Key::Char(' '), Key::Up]);
        p.push(b"D\x1b[1;5Cw", &mut keys);
        assert_eq!(keys[3..], [Key::Left, Key::Char('w')], "a modified arrow is skipped whole");
        keys.clear();
        p.push(b"\x1b", &mut keys);
        assert_eq!(keys, vec![Key::Esc], "Esc alone");
        keys.clear();
        p.push("é\t".as_bytes(), &mut keys);
        assert_eq!(keys, vec![Key::Char('é'), Key::Char('\t')]);
        assert_eq!(key_event(Key::Char('\t')), Some(LiveEvent::OtherArm));
        assert_eq!(key_event(Key::Char('R')), Some(LiveEvent::Reset));
        assert_eq!(key_event(Key::Char('r')), None, "a lower-case r does not reset");
    }

    #[test]
    fn the_gamepad_mapping_drives_the_same_actions() {
        let mut trig = [0.0; 2];
        let b = |button, pressed, value| PadInput::Button { button, pressed, value };
        assert_eq!(pad_events(b(PadButton::LeftShoulder, true, 1.0), &mut trig), vec![LiveEvent::DeadManHeld(true)]);
        assert_eq!(
            pad_events(PadInput::Axis(PadAxis::RightStickX, 0.5), &mut trig),
            vec![LiveEvent::Stick { axis: Axis::Yaw, value: -0.5 }]
        );
        pad_events(b(PadButton::LeftTrigger, true, 0.75), &mut trig);
        let e = pad_events(b(PadButton::RightTrigger, true, 0.25), &mut trig);
        assert_eq!(e, vec![LiveEvent::Stick { axis: Axis::Grip, value: 0.5 }]);
        assert_eq!(pad_events(b(PadButton::Start, false, 0.0), &mut trig), vec![], "a release does not reset");
        assert_eq!(pad_events(PadInput::Disconnected, &mut trig), vec![LiveEvent::Disconnected]);
        // Driven through LiveTeleop: a disconnect stops the arm.
        let mut t = teleop();
        t.apply(0.0, LiveEvent::DeadManHeld(true));
        t.apply(0.0, LiveEvent::Stick { axis: Axis::X, value: 1.0 });
        let moving = run(&mut t, 0.0, 0.1).poses[0];
        t.apply(0.1, LiveEvent::Disconnected);
        assert_eq!(run(&mut t, 0.1, 1.0).poses[0], moving);
    }

    #[test]
    fn the_shipped_defaults_are_valid_and_bad_values_name_their_key() {
        assert_eq!(LiveConfig::default().validate(), Ok(()));
        let bad = LiveConfig { max_speed_m_s: f64::NAN, ..LiveConfig::default() };
        assert_eq!(bad.validate().unwrap_err().key, "max_speed_m_s");
        let fast = LiveConfig { workspace_half_extent_m: 1.0, ..LiveConfig::default() };
        assert_eq!(fast.validate().unwrap_err().key, "workspace_half_extent_m");
        let scale = LiveConfig { scale: 2.0, ..LiveConfig::default() };
        assert_eq!(scale.validate().unwrap_err().key, "scale");
    }
}
