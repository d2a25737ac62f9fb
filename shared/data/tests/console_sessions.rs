//! Recorded console sessions as a data set: units, axes, the clutch, and the loader's inverse.
//! The sessions here are SYNTHETIC (written by `write_console_csv` from a smooth path).

use nalgebra::{UnitQuaternion, Vector3};
use teleop_data::console_csv::{parse_console_csv, write_console_csv, ConsoleCsvScale};
use teleop_data::dataset::{console_manifest_path, ConsoleFormat, Dataset};
use teleop_data::netfi_log::{netfi_records_from_csv, write_netfi_log};
use teleop_protocol::pose::ArmPose;
use teleop_protocol::wire::ARM_COUNT;

/// 20 s of a smooth two-arm path at ~493 Hz with timing jitter; the clutch is released for
/// [8 s, 9 s).
fn session() -> (Vec<f64>, Vec<[ArmPose; ARM_COUNT]>, Vec<bool>) {
    let mut rng = 7u64;
    let mut jitter = move || {
        rng = rng.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((rng >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 4e-4
    };
    let n = 20 * 493;
    let times: Vec<f64> = (0..n).map(|k| (k as f64 / 493.0 + jitter()).max(0.0)).collect();
    let mut times = times;
    for k in 1..n {
        times[k] = times[k].max(times[k - 1]);
    }
    let poses = times
        .iter()
        .map(|&t| {
            std::array::from_fn(|a| ArmPose {
                position_m: Vector3::new(0.02 * (0.5 * t).sin(), 0.01 * (0.3 * t + a as f64).cos(), 0.005 * t.sin()),
                orientation: UnitQuaternion::from_euler_angles(
                    0.2 * (0.2 * t).sin(),
                    0.1 * t.cos(),
                    0.3 * (0.1 * t).sin(),
                ),
                gripper_rad: 0.3 + 0.2 * (0.7 * t).sin(),
            })
        })
        .collect();
    let pedal = times.iter().map(|&t| !(8.0..9.0).contains(&t)).collect();
    (times, poses, pedal)
}

#[test]
fn the_study_units_round_trip_and_the_clutch_is_not_followed() {
    let (times, poses, pedal) = session();
    let scale = ConsoleCsvScale::default();
    let text = write_console_csv(&times, &poses, &pedal, &scale, 1_779_134_372.0);
    // Device units as the study logs them: small integer counts per packet.
    let second_row: Vec<f64> = text.lines().nth(2).unwrap().split(',').skip(2).map(|v| v.parse().unwrap()).collect();
    assert!(second_row[..12].iter().all(|v| v.fract() == 0.0 && v.abs() <= 20.0), "{second_row:?}");

    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("synthetic-console-session.csv");
    std::fs::write(&path, &text).unwrap();
    let ds = Dataset::load_console_sessions(&path, ConsoleFormat::Csv, &scale).unwrap();
    assert_eq!(ds.trials.len(), 1);
    let t = &ds.trials[0];
    assert!(t.labels.is_none() && t.send_times_s.as_ref().is_some_and(|s| s.len() == times.len()));
    assert!((t.kinematics.rate_hz - 493.0).abs() < 1.0, "{}", t.kinematics.rate_hz);
    // Before the clutch the robot path is the console path (within a count: 0.01 mm).
    let f = &t.kinematics.frames;
    let k8 = times.iter().position(|&x| x >= 8.0).unwrap();
    for k in [100, 2000, k8 - 1] {
        for a in 0..ARM_COUNT {
            let want = poses[k][a].position_m - poses[0][a].position_m;
            assert!((f[k][a].position_m - want).norm() < 2e-5, "frame {k} arm {a}");
            let rot = f[k][a].orientation.angle_to(&(poses[k][a].orientation * poses[0][a].orientation.inverse()));
            assert!(rot < 0.01, "frame {k} arm {a}: {rot} rad");
        }
    }
    // While the clutch is released the robot path stands still; afterwards it moves again,
    // offset by what the console moved meanwhile.
    let k9 = times.iter().position(|&x| x >= 9.0).unwrap();
    assert_eq!(f[k8 + 10][0].position_m, f[k9 - 1][0].position_m);
    assert!((f[k9 + 500][0].position_m - f[k9][0].position_m).norm() > 1e-4);
}

#[test]
fn a_session_is_synthetic_when_the_manifest_beside_it_says_so() {
    let (times, poses, pedal) = session();
    let scale = ConsoleCsvScale::default();
    let text = write_console_csv(&times[..500], &poses[..500], &pedal[..500], &scale, 0.0);
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a.csv"), dir.path().join("b.csv"));
    std::fs::write(&a, &text).unwrap();
    std::fs::write(&b, &text).unwrap();
    // No manifest: nothing says synthetic (a real recording).
    assert!(!Dataset::load_console_sessions(dir.path(), ConsoleFormat::Csv, &scale).unwrap().manifest.synthetic);
    // One synthetic session makes the set synthetic.
    let m = teleop_data::dataset::Manifest { synthetic: true, seed: Some(3), ..Default::default() };
    std::fs::write(console_manifest_path(&b), serde_json::to_string(&m).unwrap()).unwrap();
    assert_eq!(console_manifest_path(&b), dir.path().join("b.manifest.json"));
    let ds = Dataset::load_console_sessions(dir.path(), ConsoleFormat::Csv, &scale).unwrap();
    assert!(ds.manifest.synthetic && ds.manifest.seed == Some(3));
    assert!(Dataset::load_console_sessions(&a, ConsoleFormat::Csv, &scale).is_ok_and(|d| !d.manifest.synthetic));
    // A malformed manifest is an error that names it.
    std::fs::write(console_manifest_path(&b), "{ not json").unwrap();
    let err = Dataset::load_console_sessions(dir.path(), ConsoleFormat::Csv, &scale).unwrap_err().to_string();
    assert!(err.contains("b.manifest.json"), "{err}");
}

#[test]
fn the_axes_follow_the_scale() {
    let header = "time_stamp,sequence_number,pos0_x,pos0_y,pos0_z,rot0_x,rot0_y,rot0_z,pos1_x,pos1_y,pos1_z,rot1_x,rot1_y,rot1_z,grasper0,grasper1,pedal";
    let text = format!("{header}\n0.0,1,0,0,0,0,0,0,0,0,0,0,0,0,0,0,1\n0.002,2,3,0,0,5,0,0,0,0,0,0,0,0,0,0,1\n");
    let p = &parse_console_csv(&text, std::path::Path::new("a.csv"), &ConsoleCsvScale::default()).unwrap().packets[1];
    // x negated, 0.01 mm per count; logged rot x becomes our y, 0.2° per unit.
    assert!((p.delta_position_m[0].x + 3e-5).abs() < 1e-15);
    assert!((p.delta_rotation_rad[0].y - 1.0f64.to_radians()).abs() < 1e-12 && p.delta_rotation_rad[0].x == 0.0);
}

#[test]
fn a_session_logged_as_csv_and_as_a_packet_log_loads_to_the_same_motion() {
    let (times, poses, pedal) = session();
    let scale = ConsoleCsvScale::default();
    let csv = write_console_csv(&times, &poses, &pedal, &scale, 1_779_134_372.0);
    let dir = tempfile::tempdir().unwrap();
    let (csv_path, log_path) = (dir.path().join("s.csv"), dir.path().join("s.bin"));
    std::fs::write(&csv_path, &csv).unwrap();
    std::fs::write(&log_path, write_netfi_log(&netfi_records_from_csv(&csv, &csv_path).unwrap()).unwrap()).unwrap();
    let a = Dataset::load_console_sessions(&csv_path, ConsoleFormat::Csv, &scale).unwrap();
    let b = Dataset::load_console_sessions(dir.path(), ConsoleFormat::NetfiLog, &scale).unwrap();
    assert_eq!((b.trials.len(), b.load_notes.len()), (1, 0), "{:?}", b.load_notes);
    let (fa, fb) = (&a.trials[0].kinematics.frames, &b.trials[0].kinematics.frames);
    assert_eq!(fa.len(), fb.len());
    for (x, y) in fa.iter().zip(fb) {
        for arm in 0..ARM_COUNT {
            assert!((x[arm].position_m - y[arm].position_m).norm() < 1e-12);
            assert!(x[arm].orientation.angle_to(&y[arm].orientation) < 1e-9);
            assert_eq!(x[arm].gripper_rad, y[arm].gripper_rad);
        }
    }
    // Receive times to the nanosecond against the CSV's 0.1 µs.
    let (ta, tb) = (a.trials[0].send_times_s.as_ref().unwrap(), b.trials[0].send_times_s.as_ref().unwrap());
    assert!(ta.iter().zip(tb).all(|(x, y)| (x - y).abs() < 1e-6));
    // The clutch is the surgeon_mode field: released for [8 s, 9 s) as in the CSV.
    let k8 = times.iter().position(|&x| x >= 8.0).unwrap();
    assert_eq!(fb[k8 + 10][0].position_m, fb[k8 + 100][0].position_m);
}
