//! Streaming a COMPASS-format trial: frame-to-frame deltas at the send rate add up to the
//! recorded motion, and quaternion sign flips do not turn into half-turns.

#![allow(clippy::needless_range_loop)] // per-arm parallel arrays

use master_console::source::{open_source, SourceOptions};
use teleop_protocol::wire::ARM_COUNT;

#[test]
fn deltas_at_500_hz_sum_to_the_trial_motion() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/Synthetic_S00_T01.csv");
    let mut src = open_source(&format!("compass:{path}"), &SourceOptions::default()).expect("fixture loads");
    assert!((src.duration_s().unwrap() - 1.0).abs() < 1e-9);
    let rate = 500.0;
    let first = src.sample(0.0).unwrap();
    let mut prev = first;
    let mut sum_dp = [nalgebra::Vector3::zeros(); ARM_COUNT];
    let mut total_rotation = 0.0;
    let mut max_step_rad: f64 = 0.0;
    let mut k = 1;
    while let Some(cur) = src.sample(k as f64 / rate) {
        for a in 0..ARM_COUNT {
            let d = prev.poses[a].delta_to(&cur.poses[a]);
            sum_dp[a] += d.delta_position_m;
            if a == 0 {
                total_rotation += d.rotation_angle_rad();
                max_step_rad = max_step_rad.max(d.rotation_angle_rad());
            }
        }
        prev = cur;
        k += 1;
    }
    assert_eq!(k, 501, "1 s at 500 Hz");
    assert!((sum_dp[0].x - 0.01).abs() < 1e-9, "{:?}", sum_dp[0]);
    assert!((sum_dp[1].z + 0.005).abs() < 1e-9, "{:?}", sum_dp[1]);
    assert!((total_rotation - 0.3).abs() < 1e-6, "rotation {total_rotation}");
    assert!(max_step_rad < 0.01, "a sign flip became a jump: {max_step_rad}");
}
