//! The JIGSAWS loader on the real data beside the project (`../shared/data/real`, or
//! `TELEOP_REAL_DATA`), when it is there: the data stays out of the repository, so without it
//! this test says so and checks nothing. With it, the physics must hold: metres, a surgeon's
//! tool speeds, and the arm crossing (the hand COMPASS says grasps closes its own gripper).

use std::path::PathBuf;

use teleop_data::jigsaws::load_jigsaws;

fn real_root() -> Option<PathBuf> {
    let root = std::env::var_os("TELEOP_REAL_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared/data/real")));
    root.join("compass").is_dir().then_some(root)
}

#[test]
fn real_jigsaws_trials_load_in_metres_with_the_hands_uncrossed() {
    let Some(root) = real_root() else {
        eprintln!("no real data at ../shared/data/real (or TELEOP_REAL_DATA): nothing checked");
        return;
    };
    let set = load_jigsaws(&root, None).unwrap();
    eprintln!("{} trials, {} labels, {:?}", set.trials.len(), set.vocabulary.len(), set.counts);
    assert!(set.trials.len() >= 10, "{} trials", set.trials.len());
    assert!(set.vocabulary.iter().any(|l| l == "Grasp(Grasper, Needle)"), "{:?}", set.vocabulary);
    assert!(set.vocabulary.iter().any(|l| l == "Touch(Needle, Fabric/Tissue)"), "{:?}", set.vocabulary);
    let mut speeds_mm_s = Vec::new();
    let (mut own_closes, mut grasps) = (0, 0);
    let grasp: Vec<bool> = set.vocabulary.iter().map(|l| l.starts_with("Grasp(Grasper")).collect();
    for t in &set.trials {
        let f = &t.kinematics.frames;
        assert!(f.iter().flatten().all(|p| p.position_m.norm() < 1.0), "{}: positions in metres", t.name);
        for w in f.windows(2) {
            speeds_mm_s.push((w[1][0].position_m - w[0][0].position_m).norm() * 30.0 * 1e3);
        }
        // Each labelled Grasp on one arm: from its first to its last frame, does that arm's
        // gripper close more than the other's?
        let mut k = 0;
        while k < t.mp.len() {
            let arm = (0..2).find(|&a| t.mp[k][a].is_some_and(|i| grasp[i]));
            let Some(arm) = arm else {
                k += 1;
                continue;
            };
            let end = (k..t.mp.len()).take_while(|&j| t.mp[j][arm] == t.mp[k][arm]).last().unwrap_or(k);
            let closing = |a: usize| f[end][a].gripper_rad - f[k][a].gripper_rad;
            own_closes += usize::from(closing(arm) < closing(1 - arm));
            grasps += 1;
            k = end + 1;
        }
    }
    speeds_mm_s.sort_by(f64::total_cmp);
    let median = speeds_mm_s[speeds_mm_s.len() / 2];
    assert!((2.0..20.0).contains(&median), "median tool speed {median} mm/s (the README: 6)");
    assert!(grasps > 100 && own_closes * 4 > grasps * 3, "the grasping hand closed first in {own_closes} of {grasps}");
}
