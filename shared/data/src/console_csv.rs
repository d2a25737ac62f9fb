//! Loader for recorded surgeon-console sessions (dVTrainer CSV, about 500 Hz):
//!
//! ```text
//! time_stamp,sequence_number,pos0_x,pos0_y,pos0_z,rot0_x,rot0_y,rot0_z,pos1_x,pos1_y,pos1_z,rot1_x,rot1_y,rot1_z,grasper0,grasper1,pedal
//! 1779134372.1574168,20468,0,0,0,0.0,0.0,0.0,0,0,0,0.0,0.0,0.0,0,-30,1
//! ```
//!
//! `pos*` and `rot*` are per-packet increments of arm 0 and arm 1 in device units, `grasper*`
//! absolute readings, `pedal` 1 when engaged (0: the clutch is released and the robot must
//! not follow). The units are configuration ([`ConsoleCsvScale`], `configs/console.toml`);
//! the defaults are what the public study's own robot side does with these packets
//! (`shared/data/README.md`, from its command log compared packet by packet with the console
//! log): position × 0.01 mm with x and z negated, rotation × 0.2° with x and y swapped, the
//! graspers absolute. Columns are found by name, so their order may differ. Errors name the
//! file and the line.

use std::path::{Path, PathBuf};

use nalgebra::{UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::compass::DataError;
use teleop_protocol::pose::{ArmDelta, ArmPose};
use teleop_protocol::wire::ARM_COUNT;

/// Device units and axes to SI in our frame (`[console_csv]` in `configs/console.toml`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ConsoleCsvScale {
    /// Metres per position unit (0.01 mm, as the study's robot side scales them).
    pub position_m_per_unit: f64,
    /// Sign of each position axis x, y, z after scaling (x and z negated).
    pub position_axis_sign: [f64; 3],
    /// Radians per rotation unit (0.2°; the increments are Euler angles x, y, z).
    pub rotation_rad_per_unit: f64,
    /// Which logged rotation component becomes our x, y, z (`[1, 0, 2]`: x and y swapped).
    pub rotation_axis_from: [usize; 3],
    /// Radians per grasper unit. The reading is an absolute open/close value, not a delta;
    /// the study does not give its angle, so 1 mrad per count (readings of a few hundred give
    /// a few tenths of a radian) is our assumption.
    pub gripper_rad_per_unit: f64,
}

/// Largest |value| a device-unit column may hold: 10^6 counts is 10 m of position or
/// 200 000° of rotation in one packet, far past any hand; beyond it the file is refused with
/// the line rather than streamed.
pub const MAX_DEVICE_COUNT: f64 = 1e6;

/// 0.2° in radians: the study's rotation unit.
pub const STUDY_ROTATION_RAD_PER_UNIT: f64 = 0.2 * std::f64::consts::PI / 180.0;

impl Default for ConsoleCsvScale {
    fn default() -> Self {
        Self {
            position_m_per_unit: 1e-5,
            position_axis_sign: [-1.0, 1.0, -1.0],
            rotation_rad_per_unit: STUDY_ROTATION_RAD_PER_UNIT,
            rotation_axis_from: [1, 0, 2],
            gripper_rad_per_unit: 1e-3,
        }
    }
}

impl ConsoleCsvScale {
    /// Checks the scale: positive finite units, signs of ±1, a permutation of the axes.
    pub fn validate(&self) -> Result<(), String> {
        for (k, v) in [
            ("position_m_per_unit", self.position_m_per_unit),
            ("rotation_rad_per_unit", self.rotation_rad_per_unit),
            ("gripper_rad_per_unit", self.gripper_rad_per_unit),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return Err(format!("`console_csv.{k}` must be a finite number > 0, got {v}"));
            }
        }
        if self.position_axis_sign.iter().any(|s| s.abs() != 1.0) {
            return Err(format!(
                "`console_csv.position_axis_sign` must be ±1 per axis, got {:?}",
                self.position_axis_sign
            ));
        }
        let mut seen = [false; 3];
        for &i in &self.rotation_axis_from {
            if i > 2 || seen[i] {
                return Err(format!(
                    "`console_csv.rotation_axis_from` must be a permutation of 0, 1, 2, got {:?}",
                    self.rotation_axis_from
                ));
            }
            seen[i] = true;
        }
        Ok(())
    }

    /// A logged position increment in metres, in our axes.
    pub fn position_m(&self, logged: [f64; 3]) -> Vector3<f64> {
        Vector3::from(std::array::from_fn(|i| logged[i] * self.position_axis_sign[i] * self.position_m_per_unit))
    }

    /// A logged rotation increment in radians (Euler x, y, z), in our axes.
    pub fn rotation_rad(&self, logged: [f64; 3]) -> Vector3<f64> {
        Vector3::from(std::array::from_fn(|i| logged[self.rotation_axis_from[i]] * self.rotation_rad_per_unit))
    }
}

/// One logged packet, in SI units.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ConsolePacket {
    /// Seconds since the first packet.
    pub time_s: f64,
    pub seq: u64,
    pub delta_position_m: [Vector3<f64>; ARM_COUNT],
    /// Euler-angle increments (x, y, z), radians.
    pub delta_rotation_rad: [Vector3<f64>; ARM_COUNT],
    pub gripper_rad: [f64; ARM_COUNT],
    pub pedal_engaged: bool,
}

#[derive(Clone, Debug)]
pub struct ConsoleSession {
    pub path: PathBuf,
    pub packets: Vec<ConsolePacket>,
    /// Unix time of the first packet, seconds.
    pub start_unix_s: f64,
}

/// The CSV form's columns, in the order `write_console_csv` writes them.
pub(crate) const COLUMNS: [&str; 17] = [
    "time_stamp",
    "sequence_number",
    "pos0_x",
    "pos0_y",
    "pos0_z",
    "rot0_x",
    "rot0_y",
    "rot0_z",
    "pos1_x",
    "pos1_y",
    "pos1_z",
    "rot1_x",
    "rot1_y",
    "rot1_z",
    "grasper0",
    "grasper1",
    "pedal",
];

impl ConsoleSession {
    /// Both arms' poses after each packet, its increments integrated from the identity pose,
    /// the graspers absolute. `engaged_only`: integrate only while the pedal is engaged (the
    /// robot's path: with the clutch released it must not follow); otherwise every increment
    /// (the console device's path).
    pub fn integrated_poses(&self, engaged_only: bool) -> Vec<[ArmPose; ARM_COUNT]> {
        let mut pose = [ArmPose::identity(); ARM_COUNT];
        self.packets
            .iter()
            .map(|p| {
                for (a, arm) in pose.iter_mut().enumerate() {
                    if p.pedal_engaged || !engaged_only {
                        let r = p.delta_rotation_rad[a];
                        *arm = arm.apply(&ArmDelta {
                            delta_position_m: p.delta_position_m[a],
                            delta_orientation: UnitQuaternion::from_euler_angles(r.x, r.y, r.z),
                            delta_gripper_rad: 0.0,
                        });
                    }
                    arm.gripper_rad = p.gripper_rad[a];
                }
                pose
            })
            .collect()
    }
}

/// Parses console-session text; `path` names the file in errors.
pub fn parse_console_csv(text: &str, path: &Path, scale: &ConsoleCsvScale) -> Result<ConsoleSession, DataError> {
    scale.validate().map_err(DataError::Scale)?;
    let mut lines = text.lines().enumerate();
    let header = lines.next().map(|(_, l)| l).unwrap_or_default();
    let names: Vec<&str> = header.split(',').map(str::trim).collect();
    let mut col = [0usize; 17];
    for (k, want) in COLUMNS.iter().enumerate() {
        col[k] = names.iter().position(|n| n == want).ok_or_else(|| DataError::Parse {
            path: path.into(),
            line: 1,
            message: format!("missing column `{want}` (header: {header})"),
        })?;
    }
    let mut packets = Vec::new();
    let mut t0: Option<f64> = None;
    for (idx, line) in lines {
        let line_no = idx + 1;
        if line.trim().is_empty() {
            continue;
        }
        let err = |message: String| DataError::Parse { path: path.into(), line: line_no, message };
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        if fields.len() != names.len() {
            return Err(err(format!("expected {} fields, found {}", names.len(), fields.len())));
        }
        let num = |k: usize| -> Result<f64, DataError> {
            let s = fields[col[k]];
            let v: f64 = s.parse().map_err(|_| err(format!("`{}` = `{s}` is not a number", COLUMNS[k])))?;
            if !v.is_finite() {
                Err(err(format!("`{}` is not finite", COLUMNS[k])))
            } else if (2..16).contains(&k) && v.abs() > MAX_DEVICE_COUNT {
                Err(err(format!("`{}` = {v} is beyond {MAX_DEVICE_COUNT} device units", COLUMNS[k])))
            } else {
                Ok(v)
            }
        };
        let t = num(0)?;
        let seq = num(1)?;
        if seq < 0.0 || seq.fract() != 0.0 {
            return Err(err(format!("sequence_number {seq} is not a non-negative integer")));
        }
        let origin = *t0.get_or_insert(t);
        let mut p = ConsolePacket {
            time_s: t - origin,
            seq: seq as u64,
            delta_position_m: [Vector3::zeros(); ARM_COUNT],
            delta_rotation_rad: [Vector3::zeros(); ARM_COUNT],
            gripper_rad: [0.0; ARM_COUNT],
            pedal_engaged: num(16)? != 0.0,
        };
        for a in 0..ARM_COUNT {
            let b = 2 + a * 6;
            p.delta_position_m[a] = scale.position_m([num(b)?, num(b + 1)?, num(b + 2)?]);
            p.delta_rotation_rad[a] = scale.rotation_rad([num(b + 3)?, num(b + 4)?, num(b + 5)?]);
            p.gripper_rad[a] = num(14 + a)? * scale.gripper_rad_per_unit;
        }
        if let Some(prev) = packets.last().map(|q: &ConsolePacket| q.time_s) {
            if p.time_s < prev {
                return Err(err(format!("time_stamp goes back by {:.6} s", prev - p.time_s)));
            }
        }
        packets.push(p);
    }
    if packets.is_empty() {
        return Err(DataError::Empty { path: path.into() });
    }
    Ok(ConsoleSession { path: path.into(), packets, start_unix_s: t0.unwrap_or(0.0) })
}

/// Reads a console-session CSV file.
pub fn load_console_csv(path: &Path, scale: &ConsoleCsvScale) -> Result<ConsoleSession, DataError> {
    let text = std::fs::read_to_string(path).map_err(|source| DataError::Io { path: path.into(), source })?;
    parse_console_csv(&text, path, scale)
}

/// Writes poses sampled at `times_s` (seconds from `start_unix_s`) as a console-CSV session in
/// device units: the inverse of the loader under `scale`. Each increment is rounded to whole
/// counts with the rounding error carried to the next packet, so the integrated path stays
/// within a count of the poses. For synthetic sessions (tests and demonstrations; name the
/// file so that it says synthetic).
pub fn write_console_csv(
    times_s: &[f64],
    poses: &[[ArmPose; ARM_COUNT]],
    pedal: &[bool],
    scale: &ConsoleCsvScale,
    start_unix_s: f64,
) -> String {
    let mut out = COLUMNS.join(",");
    out.push('\n');
    let mut carry = [[0.0f64; 6]; ARM_COUNT];
    for (k, (t, pose)) in times_s.iter().zip(poses).enumerate() {
        let prev = if k == 0 { pose } else { &poses[k - 1] };
        let mut fields = vec![format!("{:.7}", start_unix_s + t), k.to_string()];
        for a in 0..ARM_COUNT {
            let d = prev[a].delta_to(&pose[a]);
            let (rx, ry, rz) = d.delta_orientation.euler_angles();
            let ours_rot = [rx, ry, rz];
            let mut logged = [0.0; 6];
            for i in 0..3 {
                logged[i] = d.delta_position_m[i] * scale.position_axis_sign[i] / scale.position_m_per_unit;
                logged[3 + scale.rotation_axis_from[i]] = ours_rot[i] / scale.rotation_rad_per_unit;
            }
            for (c, v) in carry[a].iter_mut().zip(logged.iter()) {
                let want = *c + v;
                let counts = want.round();
                *c = want - counts;
                fields.push(format!("{}", counts as i64));
            }
        }
        for arm in pose {
            fields.push(format!("{}", (arm.gripper_rad / scale.gripper_rad_per_unit).round() as i64));
        }
        fields.push(if pedal.get(k).copied().unwrap_or(true) { "1".into() } else { "0".into() });
        out.push_str(&fields.join(","));
        out.push('\n');
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const HEADER: &str = "time_stamp,sequence_number,pos0_x,pos0_y,pos0_z,rot0_x,rot0_y,rot0_z,pos1_x,pos1_y,pos1_z,rot1_x,rot1_y,rot1_z,grasper0,grasper1,pedal";

    #[test]
    fn parses_the_documented_rows() {
        let text = format!(
            "{HEADER}\n1779134372.1574168,20468,0,0,0,0.0,0.0,0.0,0,0,0,0.0,0.0,0.0,0,-30,1\n1779134372.1594168,20469,0,2,0,0.0,0.0,0.01,7,4,7,0.0,0.0,0.0,422,604,0\n"
        );
        let s = parse_console_csv(&text, Path::new("s.csv"), &ConsoleCsvScale::default()).unwrap();
        assert_eq!(s.packets.len(), 2);
        let p = &s.packets[1];
        assert!((p.time_s - 0.002).abs() < 1e-6);
        assert_eq!(p.seq, 20469);
        // 0.01 mm per count, x and z negated.
        assert!((p.delta_position_m[0].y - 2e-5).abs() < 1e-15);
        assert!((p.delta_position_m[1].x + 7e-5).abs() < 1e-15);
        assert!((p.delta_position_m[1].z + 7e-5).abs() < 1e-15);
        // 0.2° per unit; z stays z.
        assert!((p.delta_rotation_rad[0].z - 0.01 * STUDY_ROTATION_RAD_PER_UNIT).abs() < 1e-15);
        assert!((p.gripper_rad[1] - 0.604).abs() < 1e-12);
        assert!(s.packets[0].pedal_engaged && !p.pedal_engaged);
    }

    #[test]
    fn bad_rows_name_the_file_and_line() {
        let good = "1.0,1,0,0,0,0,0,0,0,0,0,0,0,0,0,0,1";
        let cases = [
            (format!("{HEADER}\n{good}\n1.1,2,0,0\n"), "s.csv:3", "fields"),
            (format!("{HEADER}\n{good}\n1.1,2,x,0,0,0,0,0,0,0,0,0,0,0,0,0,1\n"), "s.csv:3", "pos0_x"),
            (format!("{HEADER}\n{good}\n0.5,2,0,0,0,0,0,0,0,0,0,0,0,0,0,0,1\n"), "s.csv:3", "goes back"),
            (format!("{HEADER}\n{good}\n1.1,2,1e30,0,0,0,0,0,0,0,0,0,0,0,0,0,1\n"), "s.csv:3", "pos0_x"),
            ("time_stamp,sequence_number\n1,2\n".to_string(), "s.csv:1", "missing column"),
        ];
        for (text, at, what) in cases {
            let e = parse_console_csv(&text, Path::new("s.csv"), &ConsoleCsvScale::default()).unwrap_err().to_string();
            assert!(e.contains(at) && e.contains(what), "{e}");
        }
    }
}
