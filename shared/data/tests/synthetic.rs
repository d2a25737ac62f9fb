//! Invariants of the synthetic generator, checked through the same loaders as real data.

use std::collections::BTreeMap;

use teleop_data::dataset::{Dataset, Skill};
use teleop_data::labels::load_labels;
use teleop_data::synthetic::{generate_dataset, table1};
use teleop_protocol::task::MotionPrimitive as Mp;

fn generated() -> (tempfile::TempDir, Dataset) {
    let dir = tempfile::tempdir().unwrap();
    let m = generate_dataset(dir.path(), 8, 6, 42).unwrap();
    assert!(m.synthetic);
    let ds = Dataset::load(dir.path()).unwrap();
    (dir, ds)
}

#[test]
fn a_full_set_loads_with_labels_skills_and_the_synthetic_flag() {
    let (_dir, ds) = generated();
    assert_eq!(ds.trials.len(), 48);
    assert!(ds.manifest.synthetic);
    assert_eq!(ds.subjects().len(), 8);
    assert!(ds.trials.iter().all(|t| t.labels.is_some() && t.skill.is_some()));
    assert_eq!(ds.loso_folds().len(), 6);
}

#[test]
fn quaternions_are_unit_and_poses_stay_in_the_workspace() {
    let (dir, ds) = generated();
    for t in &ds.trials {
        let name = format!("Peg_Transfer_{}_T{:02}.csv", t.subject, t.trial);
        let text = std::fs::read_to_string(dir.path().join("kinematics").join(&name)).unwrap();
        for line in text.lines().skip(1) {
            let v: Vec<f64> = line.split('\t').map(|x| x.parse().unwrap()).collect();
            for a in 0..2 {
                let q = &v[a * 8 + 3..a * 8 + 7];
                let n = q.iter().map(|c| c * c).sum::<f64>().sqrt();
                assert!((n - 1.0).abs() < 1e-6, "{name}: |q| = {n}");
            }
        }
        let first = t.kinematics.frames[0];
        for f in &t.kinematics.frames {
            for a in 0..2 {
                let d = f[a].position_m - first[a].position_m;
                assert!(d.x.abs() < 0.08 && d.y.abs() < 0.08 && d.z.abs() < 0.06, "{name}: excursion {d:?}");
                assert!((0.0..=1.5).contains(&f[a].gripper_rad));
            }
        }
    }
}

#[test]
fn the_grammar_is_respected() {
    let (dir, ds) = generated();
    use Mp::*;
    // Allowed successors in the label sequence (irregular paths included).
    let allowed = |a: Mp, b: Mp| {
        matches!(
            (a, b),
            (TouchGrasperPeg, GraspGrasperPeg)
                | (TouchGrasperPeg, UntouchGrasperPeg)
                | (UntouchGrasperPeg, TouchGrasperPeg)
                | (GraspGrasperPeg, ReleaseGrasperPeg)
                | (ReleaseGrasperPeg, GraspGrasperPeg)
                | (GraspGrasperPeg, UntouchPegPole)
                | (UntouchPegPole, TouchGrasperPeg)
                | (UntouchGrasperPeg, TouchPegPole)
                | (TouchPegPole, ReleaseGrasperPeg)
                | (ReleaseGrasperPeg, TouchGrasperPeg)
                | (ReleaseGrasperPeg, UntouchGrasperPeg)
        )
    };
    let mut irregular = 0;
    for t in &ds.trials {
        let f = load_labels(
            &dir.path().join("motion_primitives").join(format!("Peg_Transfer_{}_T{:02}.txt", t.subject, t.trial)),
        )
        .unwrap();
        let seq: Vec<Mp> = f.sequence().iter().map(|l| l.mp).collect();
        for w in seq.windows(2) {
            assert!(allowed(w[0], w[1]), "{}_{}: {:?} → {:?}", t.subject, t.trial, w[0], w[1]);
        }
        assert_eq!(seq.iter().filter(|m| **m == TouchPegPole).count(), 3, "three transfers");
        irregular += seq
            .windows(2)
            .filter(|w| {
                matches!((w[0], w[1]), (TouchGrasperPeg, UntouchGrasperPeg) | (GraspGrasperPeg, ReleaseGrasperPeg))
            })
            .count();
    }
    assert!(irregular > 5, "irregularities occur: {irregular}");
    let failed: usize = std::fs::read_dir(dir.path().join("outcomes"))
        .unwrap()
        .map(|e| std::fs::read_to_string(e.unwrap().path()).unwrap().lines().filter(|l| l.ends_with(",false")).count())
        .sum();
    assert!(failed > 5, "failed MPs are marked: {failed}");
}

#[test]
fn durations_of_intermediates_are_near_table_i() {
    let (dir, ds) = generated();
    let mut by_label: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    for t in ds.trials.iter().filter(|t| t.skill == Some(Skill::Intermediate)) {
        let f = load_labels(
            &dir.path().join("motion_primitives").join(format!("Peg_Transfer_{}_T{:02}.txt", t.subject, t.trial)),
        )
        .unwrap();
        let text = std::fs::read_to_string(
            dir.path().join("motion_primitives").join(format!("Peg_Transfer_{}_T{:02}.txt", t.subject, t.trial)),
        )
        .unwrap();
        for (seg, line) in f.segments.iter().zip(text.lines().skip(1)) {
            let label = line.splitn(3, ' ').nth(2).unwrap().to_string();
            by_label.entry(label).or_default().push((seg.stop - seg.start + 1) as f64 / 30.0);
        }
    }
    let mean = |k: &str| {
        let v = &by_label[k];
        v.iter().sum::<f64>() / v.len() as f64
    };
    for (label, table) in [
        ("Grasp(R, Ball/Block/Sleeve)", table1::GRASP_R),
        ("Touch(R, Ball/Block/Sleeve)", table1::TOUCH_R_PEG),
        ("Untouch(Ball/Block/Sleeve, Pole)", table1::UNTOUCH_PEG_POLE),
        ("Touch(Ball/Block/Sleeve, Pole)", table1::TOUCH_PEG_POLE),
        ("Release(R, Ball/Block/Sleeve)", table1::RELEASE_R),
    ] {
        let m = mean(label);
        assert!((m - table).abs() / table < 0.25, "{label}: mean {m:.2} s vs Table I {table} s");
    }
}

#[test]
fn touch_durations_are_heavy_tailed_like_the_real_label_files() {
    // In the four real DESK label files Touch(grasper, peg) lasts 6.1 s at the median and
    // 23–30 s at the 90th percentile; the generator's 0.1 gave 1.75×.
    let (_dir, ds) = generated();
    let mut d: Vec<f64> = ds
        .segments(Mp::TouchGrasperPeg)
        .iter()
        .map(|s| (s.stop - s.start + 1) as f64 / teleop_data::synthetic::RATE_HZ)
        .collect();
    d.sort_by(|a, b| a.total_cmp(b));
    let q = |f: f64| d[((d.len() - 1) as f64 * f).round() as usize];
    let ratio = q(0.9) / q(0.5);
    assert!(ratio > 2.5 && ratio < 5.0, "Touch p90 / median = {ratio:.2} over {} segments", d.len());
}

#[test]
fn same_seed_same_bytes() {
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    generate_dataset(a.path(), 2, 2, 9).unwrap();
    generate_dataset(b.path(), 2, 2, 9).unwrap();
    for sub in ["kinematics", "motion_primitives", "outcomes"] {
        for e in std::fs::read_dir(a.path().join(sub)).unwrap() {
            let p = e.unwrap().path();
            let q = b.path().join(sub).join(p.file_name().unwrap());
            assert_eq!(std::fs::read(&p).unwrap(), std::fs::read(&q).unwrap(), "{}", p.display());
        }
    }
}

#[test]
fn the_progress_hook_sees_every_trial_once_in_order() {
    let dir = tempfile::tempdir().unwrap();
    let mut seen = Vec::new();
    teleop_data::synthetic::generate_dataset_with_progress(dir.path(), 3, 2, 4, |done, total| seen.push((done, total)))
        .unwrap();
    let expected: Vec<(u64, u64)> = (1..=6).map(|d| (d, 6)).collect();
    assert_eq!(seen, expected);
    let written = std::fs::read_dir(dir.path().join("kinematics")).unwrap().count();
    assert_eq!(written, 6, "one kinematics file per reported trial");
}
