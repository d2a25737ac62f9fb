//! The four real COMPASS label files parse to the right MP sequences.

use std::path::PathBuf;

use teleop_data::labels::{load_labels, Actor, GrasperArms};
use teleop_protocol::task::{Grasper, MotionPrimitive as Mp};

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/motion_primitives")).join(name)
}

#[test]
fn s01_t02_sequence_matches_the_file() {
    let f = load_labels(&fixture("Peg_Transfer_S01_T02.txt")).unwrap();
    assert_eq!(f.segments.len(), 26);
    assert_eq!(f.frame_count(), 3400);
    let seq: Vec<(Mp, Actor)> = f.sequence().iter().map(|l| (l.mp, l.actor)).collect();
    use Actor::*;
    let (l, r) = (Grasper(self::Grasper::Left), Grasper(self::Grasper::Right));
    // The first transfer, line by line (line 7 carries two labels).
    assert_eq!(
        seq[..8],
        [
            (Mp::TouchGrasperPeg, l),
            (Mp::GraspGrasperPeg, l),
            (Mp::UntouchPegPole, Object),
            (Mp::TouchGrasperPeg, r),
            (Mp::GraspGrasperPeg, r),
            (Mp::ReleaseGrasperPeg, l),
            (Mp::ReleaseGrasperPeg, r),
            (Mp::TouchPegPole, Object),
        ]
    );
    let frames = f.per_frame(3400, GrasperArms::default()).unwrap();
    assert_eq!(frames[0].arm[1], Mp::TouchGrasperPeg, "frame 0: L (PSM2) touches");
    assert_eq!(frames[1075].arm[1], Mp::UntouchPegPole, "L lifts the peg it grasped");
    assert_eq!(frames[1300].arm[0], Mp::TouchPegPole, "R carries the peg to the pole");
}

#[test]
fn irregular_sequences_of_s04_t01() {
    let f = load_labels(&fixture("Peg_Transfer_S04_T01.txt")).unwrap();
    let mps: Vec<Mp> = f.sequence().iter().map(|l| l.mp).collect();
    // An interrupted Touch: Touch, Untouch, Touch again before the Grasp.
    assert_eq!(mps[..4], [Mp::TouchGrasperPeg, Mp::UntouchGrasperPeg, Mp::TouchGrasperPeg, Mp::GraspGrasperPeg]);
    // A Release followed by a new Grasp (re-grasp) at lines 14–15.
    let i = f.segments.iter().position(|s| s.start == 1920).unwrap();
    assert_eq!(f.segments[i].labels[0].mp, Mp::ReleaseGrasperPeg);
    assert_eq!(f.segments[i + 1].labels[0].mp, Mp::GraspGrasperPeg);
}

#[test]
fn all_four_files_parse_and_cover_three_transfers() {
    for name in
        ["Peg_Transfer_S01_T02.txt", "Peg_Transfer_S04_T01.txt", "Peg_Transfer_S06_T01.txt", "Peg_Transfer_S08_T01.txt"]
    {
        let f = load_labels(&fixture(name)).unwrap_or_else(|e| panic!("{e}"));
        let frames = f.per_frame(f.frame_count() as usize, GrasperArms::default()).unwrap();
        let lifts = f.sequence().iter().filter(|l| l.mp == Mp::UntouchPegPole).count();
        assert!(lifts >= 2, "{name}: {lifts} lifts");
        // Every MP of the grammar is labelled somewhere in each trial.
        for mp in [Mp::TouchGrasperPeg, Mp::GraspGrasperPeg, Mp::ReleaseGrasperPeg, Mp::TouchPegPole] {
            assert!(frames.iter().any(|fr| fr.arm.contains(&mp)), "{name}: no {mp:?}");
        }
    }
}
