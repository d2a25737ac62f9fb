//! Loader for COMPASS / DESK peg-transfer kinematics (tab-separated, 16 columns, 30 Hz).
//!
//! Columns, per arm (PSM1 then PSM2): position x y z (m), orientation x y z w (unit
//! quaternion), gripper angle (rad). A header line is recognised by non-numeric fields.
//! Quaternion signs are made continuous across frames (q ≡ −q), so frame-to-frame deltas are
//! the short rotation. Errors name the file and the 1-based line. A row with an empty field,
//! a position beyond [`MAX_POSITION_M`] or a quaternion whose norm is off 1 by more than
//! [`QUATERNION_NORM_TOLERANCE`] is refused, not repaired: such a file is not what it claims.

use std::path::{Path, PathBuf};

use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use thiserror::Error;

use teleop_protocol::pose::{align_quaternion_sign, ArmPose};
use teleop_protocol::wire::ARM_COUNT;

/// Frame rate of the COMPASS/DESK kinematics.
pub const COMPASS_RATE_HZ: f64 = 30.0;
/// Columns per kinematics row.
pub const COMPASS_COLUMNS: usize = 16;
/// Largest |position| per axis a kinematics row may hold, metres. A PSM reaches about
/// 0.25 m from its remote centre of motion; 1 m leaves room for any base frame but refuses
/// files in millimetres.
pub const MAX_POSITION_M: f64 = 1.0;
/// How far a recorded quaternion's norm may be from 1 (rounding of 4–7 printed decimals is
/// below 1e-4); beyond it the row is refused rather than renormalised.
pub const QUATERNION_NORM_TOLERANCE: f64 = 0.01;

#[derive(Debug, Error)]
pub enum DataError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}:{line}: {message}")]
    Parse { path: PathBuf, line: usize, message: String },
    #[error("{path}: no kinematics rows")]
    Empty { path: PathBuf },
    #[error(
        "{path}: no trial file in this directory (*.csv kinematics or console sessions, *.bin or *.lz4 packet logs)"
    )]
    NoTrial { path: PathBuf },
    #[error("console-CSV units: {0}")]
    Scale(String),
    /// A record of a binary packet log; `offset` is its first byte in the decompressed stream.
    #[error("{path}: record {record} (byte {offset}): {message}")]
    Record { path: PathBuf, record: u64, offset: u64, message: String },
}

/// One trial's kinematics: a pose per arm per frame.
#[derive(Clone, Debug)]
pub struct KinematicsTrial {
    pub name: String,
    pub rate_hz: f64,
    pub frames: Vec<[ArmPose; ARM_COUNT]>,
}

impl KinematicsTrial {
    pub fn duration_s(&self) -> f64 {
        self.frames.len().saturating_sub(1) as f64 / self.rate_hz
    }
}

/// Resolves `path` to a kinematics file: the file itself, or the first `*.csv` (sorted) in a
/// directory or its `kinematics/` sub-directory.
pub fn resolve_trial(path: &Path) -> Result<PathBuf, DataError> {
    if path.is_file() {
        return Ok(path.to_path_buf());
    }
    for dir in [path.join("kinematics"), path.to_path_buf()] {
        if let Ok(rd) = std::fs::read_dir(&dir) {
            let mut csvs: Vec<PathBuf> = rd
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|x| x == "csv"))
                .collect();
            csvs.sort();
            if let Some(first) = csvs.into_iter().next() {
                return Ok(first);
            }
        }
    }
    if !path.exists() {
        return Err(DataError::Io {
            path: path.to_path_buf(),
            source: std::io::Error::new(std::io::ErrorKind::NotFound, "no such file or directory"),
        });
    }
    Err(DataError::NoTrial { path: path.to_path_buf() })
}

/// Loads a kinematics file (see the module docs for the format).
pub fn load_kinematics(path: &Path) -> Result<KinematicsTrial, DataError> {
    let text = std::fs::read_to_string(path).map_err(|source| DataError::Io { path: path.into(), source })?;
    parse_kinematics(&text, path)
}

/// Parses kinematics text; `path` is only used in error messages and the trial name.
pub fn parse_kinematics(text: &str, path: &Path) -> Result<KinematicsTrial, DataError> {
    let mut frames: Vec<[ArmPose; ARM_COUNT]> = Vec::new();
    for (idx, line) in text.lines().enumerate() {
        let line_no = idx + 1;
        // Blank lines are skipped; a line of separators only is a row of empty fields.
        let trimmed = line.trim_matches(|c| c == ' ' || c == '\r');
        if trimmed.is_empty() {
            continue;
        }
        let parse_err = |message: String| DataError::Parse { path: path.into(), line: line_no, message };
        // Tab- or comma-separated (an empty field between separators is an error); otherwise
        // runs of spaces.
        let fields: Vec<&str> = match [('\t'), (',')].into_iter().find(|d| trimmed.contains(*d)) {
            // One trailing separator (common in exported TSV) ends the row; it is not a field.
            Some(d) => trimmed.strip_suffix(d).unwrap_or(trimmed).split(d).map(|f| f.trim_matches(' ')).collect(),
            None => trimmed.split_whitespace().collect(),
        };
        if let Some(i) = fields.iter().position(|f| f.is_empty()) {
            return Err(parse_err(format!("field {} is empty", i + 1)));
        }
        let numbers: Result<Vec<f64>, _> = fields.iter().map(|f| f.parse::<f64>()).collect();
        let numbers = match numbers {
            Ok(n) => n,
            Err(_) if frames.is_empty() && idx == 0 => continue, // header line
            Err(e) => return Err(parse_err(format!("not a number: {e}"))),
        };
        if numbers.len() != COMPASS_COLUMNS {
            return Err(parse_err(format!("expected {COMPASS_COLUMNS} columns, found {}", numbers.len())));
        }
        if let Some(i) = numbers.iter().position(|v| !v.is_finite()) {
            return Err(parse_err(format!("column {} is not finite", i + 1)));
        }
        let mut arms = [ArmPose::identity(); ARM_COUNT];
        for (a, arm) in arms.iter_mut().enumerate() {
            let c = &numbers[a * 8..a * 8 + 8];
            let q = Quaternion::new(c[6], c[3], c[4], c[5]);
            let norm = q.norm();
            if norm.is_nan() || norm <= 1e-6 {
                return Err(parse_err(format!("PSM{} orientation has zero norm", a + 1)));
            }
            if (norm - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
                return Err(parse_err(format!(
                    "PSM{} orientation has norm {norm:.4}, not a unit quaternion (tolerance {QUATERNION_NORM_TOLERANCE})",
                    a + 1
                )));
            }
            if let Some(i) = c[..3].iter().position(|p| p.abs() > MAX_POSITION_M) {
                return Err(parse_err(format!(
                    "PSM{} position {} = {} m is beyond {MAX_POSITION_M} m (millimetres?)",
                    a + 1,
                    ["x", "y", "z"][i],
                    c[i]
                )));
            }
            let mut uq = UnitQuaternion::from_quaternion(q);
            if let Some(prev) = frames.last() {
                uq = align_quaternion_sign(uq, &prev[a].orientation);
            }
            *arm = ArmPose { position_m: Vector3::new(c[0], c[1], c[2]), orientation: uq, gripper_rad: c[7] };
        }
        frames.push(arms);
    }
    if frames.is_empty() {
        return Err(DataError::Empty { path: path.into() });
    }
    let name = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    Ok(KinematicsTrial { name, rate_hz: COMPASS_RATE_HZ, frames })
}

#[cfg(test)]
mod tests {
    use super::*;

    const HEADER: &str = "PSM1_position_x\tPSM1_position_y\tPSM1_position_z\tPSM1_orientation_x\tPSM1_orientation_y\tPSM1_orientation_z\tPSM1_orientation_w\tPSM1_gripper_angle\tPSM2_position_x\tPSM2_position_y\tPSM2_position_z\tPSM2_orientation_x\tPSM2_orientation_y\tPSM2_orientation_z\tPSM2_orientation_w\tPSM2_gripper_angle";
    const ROW1: &str = "0.0909959\t-0.0478707\t0.0816966\t0.2208655\t-0.184743\t0.7276337\t0.6226055\t0.98496472\t-0.0340709\t-0.0472889\t0.0906154\t-0.2631081\t-0.2482106\t0.6702761\t-0.6479935\t0.57513446";
    // Same rotation as ROW1 for PSM2 but with the quaternion sign flipped, position moved 1 mm.
    const ROW2: &str = "0.0910959\t-0.0478707\t0.0816966\t0.2208655\t-0.184743\t0.7276337\t0.6226055\t0.98496472\t-0.0340709\t-0.0472889\t0.0906154\t0.2631081\t0.2482106\t-0.6702761\t0.6479935\t0.57513446";

    #[test]
    fn parses_real_first_row_and_fixes_sign_flips() {
        let text = format!("{HEADER}\n{ROW1}\n{ROW2}\n");
        let t = parse_kinematics(&text, Path::new("Peg_Transfer_S01_T01.csv")).unwrap();
        assert_eq!(t.frames.len(), 2);
        assert_eq!(t.name, "Peg_Transfer_S01_T01");
        assert!((t.frames[0][0].position_m.x - 0.0909959).abs() < 1e-12);
        assert!((t.frames[0][1].gripper_rad - 0.57513446).abs() < 1e-12);
        // The flipped quaternion was re-signed: the two frames' PSM2 quaternions agree.
        let d = t.frames[0][1].orientation.coords.dot(&t.frames[1][1].orientation.coords);
        assert!(d > 0.999, "sign not aligned: dot = {d}");
        let delta = t.frames[0][0].delta_to(&t.frames[1][0]);
        assert!((delta.delta_position_m.x - 1e-4).abs() < 1e-9);
    }

    #[test]
    fn errors_name_file_and_line() {
        let text = format!("{HEADER}\n{ROW1}\n0.1\t0.2\n");
        let e = parse_kinematics(&text, Path::new("t.csv")).unwrap_err();
        let msg = e.to_string();
        assert!(msg.contains("t.csv:3"), "{msg}");
        assert!(msg.contains("16 columns"), "{msg}");

        let zero_q = ROW1.replace("0.2208655\t-0.184743\t0.7276337\t0.6226055", "0\t0\t0\t0");
        let e = parse_kinematics(&format!("{HEADER}\n{zero_q}\n"), Path::new("z.csv")).unwrap_err();
        assert!(e.to_string().contains("zero norm"), "{e}");

        let nan = ROW1.replacen("0.0909959", "NaN", 1);
        let e = parse_kinematics(&format!("{HEADER}\n{nan}\n"), Path::new("n.csv")).unwrap_err();
        assert!(e.to_string().contains("not finite"), "{e}");

        assert!(matches!(parse_kinematics(HEADER, Path::new("e.csv")), Err(DataError::Empty { .. })));

        // An empty field, a row of separators only, a position in millimetres, a quaternion
        // far from unit norm: refused with the line.
        let empty = ROW1.replacen("-0.0478707", "", 1);
        let tabs = "\t".repeat(15);
        let trailing = format!("{ROW1}\t");
        assert_eq!(parse_kinematics(&format!("{HEADER}\n{trailing}\n"), Path::new("t.csv")).unwrap().frames.len(), 1);
        let mm = ROW1.replacen("0.0909959", "90.9959", 1);
        let long_q = ROW1.replacen("0.6226055", "0.9226055", 1);
        for (row, what) in [
            (empty.as_str(), "field 2 is empty"),
            (tabs.as_str(), "field 1 is empty"),
            (mm.as_str(), "beyond 1 m"),
            (long_q.as_str(), "not a unit quaternion"),
        ] {
            let e =
                parse_kinematics(&format!("{HEADER}\n{ROW1}\n{row}\n"), Path::new("g.csv")).unwrap_err().to_string();
            assert!(e.contains("g.csv:3") && e.contains(what), "{what}: {e}");
        }
    }
}
