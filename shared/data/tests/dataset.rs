//! A data set on disk in the COMPASS layout: LOSO folds, per-MP segments, command maxima,
//! manifest skills, and errors. The kinematics are written by the test (synthetic); the
//! labels are the real `Peg_Transfer_S01_T02.txt`.

use std::path::Path;

use teleop_data::dataset::{resample, Dataset, Skill};
use teleop_data::interpolation::Interpolation;
use teleop_protocol::task::MotionPrimitive as Mp;

const REAL_LABELS: &str =
    concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/motion_primitives/Peg_Transfer_S01_T02.txt");

/// 3400 frames: PSM1 moves 0.1 mm per frame along x, PSM2 0.2 mm along y (synthetic).
fn write_kinematics(path: &Path, frames: usize) {
    let mut s = String::from("PSM1_position_x\tPSM1_position_y\tPSM1_position_z\tPSM1_orientation_x\tPSM1_orientation_y\tPSM1_orientation_z\tPSM1_orientation_w\tPSM1_gripper_angle\tPSM2_position_x\tPSM2_position_y\tPSM2_position_z\tPSM2_orientation_x\tPSM2_orientation_y\tPSM2_orientation_z\tPSM2_orientation_w\tPSM2_gripper_angle\n");
    for k in 0..frames {
        let x = k as f64 * 1e-4;
        let y = k as f64 * 2e-4;
        s.push_str(&format!("{x}\t0\t0\t0\t0\t0\t1\t0.5\t0\t{y}\t0\t0\t0\t0\t1\t0.5\n"));
    }
    std::fs::write(path, s).unwrap();
}

fn make(root: &Path, frames: usize) {
    std::fs::create_dir_all(root.join("kinematics")).unwrap();
    std::fs::create_dir_all(root.join("motion_primitives")).unwrap();
    for s in ["S01", "S02"] {
        for t in 1..=3 {
            let name = format!("Peg_Transfer_{s}_T0{t}");
            write_kinematics(&root.join("kinematics").join(format!("{name}.csv")), frames);
            std::fs::copy(REAL_LABELS, root.join("motion_primitives").join(format!("{name}.txt"))).unwrap();
        }
    }
    std::fs::write(root.join("manifest.json"), r#"{"synthetic": true, "skills": {"S01": "novice", "S02": "expert"}}"#)
        .unwrap();
}

#[test]
fn folds_segments_maxima_and_skills() {
    let dir = tempfile::tempdir().unwrap();
    make(dir.path(), 3400);
    let ds = Dataset::load(dir.path()).unwrap();
    assert_eq!(ds.trials.len(), 6);
    assert_eq!(ds.subjects(), vec!["S01".to_string(), "S02".to_string()]);
    assert!(ds.manifest.synthetic);
    assert_eq!(ds.trials[0].skill, Some(Skill::Novice));
    assert_eq!(ds.trials[5].skill, Some(Skill::Expert));

    let folds = ds.loso_folds();
    assert_eq!(folds.len(), 3);
    for f in &folds {
        assert_eq!(f.test.len(), 2, "one trial per subject held out");
        assert_eq!(f.train.len(), 4);
        assert!(f.test.iter().all(|i| ds.trials[*i].trial == f.held_out_trial));
        assert!(f.train.iter().all(|i| !f.test.contains(i)));
    }

    // The real label file has 3 left (PSM2) and 4 right (PSM1) grasps.
    let grasps = ds.segments(Mp::GraspGrasperPeg);
    assert_eq!(grasps.len(), 6 * 7);
    assert_eq!(grasps.iter().filter(|s| s.arm == 1).count(), 6 * 3);
    let first = grasps.iter().find(|s| s.trial == 0 && s.arm == 1).unwrap();
    assert_eq!((first.start, first.stop), (970, 1049));
    let poses = ds.segment_poses(first);
    assert_eq!(poses.len(), 80);
    assert_eq!(resample(&poses, 40).len(), 40);

    // K11: p, q, g, v; PSM1 moves 0.1 mm a frame along x = 3 mm/s at 30 Hz.
    let k11 = teleop_data::dataset::k11_features(&ds.trials[0].kinematics);
    assert_eq!(k11.len(), 3400);
    assert!((k11[100][0][8] - 0.003).abs() < 1e-9, "v_x {}", k11[100][0][8]);
    assert!((k11[100][1][9] - 0.006).abs() < 1e-9, "v_y {}", k11[100][1][9]);
    assert!((k11[0][0][8] - 0.003).abs() < 1e-9, "one-sided at the start");
    let qn: f64 = k11[5][0][3..7].iter().map(|c| c * c).sum::<f64>().sqrt();
    assert!((qn - 1.0).abs() < 1e-12);
    assert_eq!(k11[5][0][7], 0.5);

    // At 300 Hz a packet carries a tenth of a 30 Hz frame's motion.
    let streams: Vec<_> = folds[0]
        .train
        .iter()
        .map(|&t| teleop_data::dataset::command_stream(&ds.trials[t].kinematics, 300.0, Interpolation::Linear))
        .collect();
    let m = teleop_data::dataset::command_axis_maxima(streams.iter().flat_map(|s| &s.1));
    assert!((m[0][0] - 1e-5).abs() < 1e-12, "PSM1 Δx max {}", m[0][0]);
    assert!((m[1][1] - 2e-5).abs() < 1e-12, "PSM2 Δy max {}", m[1][1]);
    assert!(m[0][1] < 1e-15 && m[0][6] < 1e-15);
    let (poses, _) = teleop_data::dataset::command_stream(&ds.trials[0].kinematics, 300.0, Interpolation::Cubic);
    assert_eq!(poses.len(), 3399 * 10 + 1, "one pose per packet to the last frame");
}

#[test]
fn labels_past_the_kinematics_name_the_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    make(dir.path(), 1000); // the labels run to frame 3399
    let e = Dataset::load(dir.path()).unwrap_err().to_string();
    assert!(e.contains("Peg_Transfer_S01_T01.txt") && e.contains("run past"), "{e}");
    let empty = tempfile::tempdir().unwrap();
    assert!(Dataset::load(empty.path()).is_err());
}
