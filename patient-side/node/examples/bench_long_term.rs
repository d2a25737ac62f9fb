//! Bench: long-term recovery's planner on this machine: a full plan from the current state
//! (`start`: the grammar, the goals, the reachability checks, the first step's speed check)
//! and every 1 kHz `step` of the plan's execution, beside decelerate-to-stop (the baseline)
//! in the same run. The shipped DMP library; the task state a left grasper reaching for
//! source pole 2 leaves (a Touch under way: the longest plan, a whole transfer).
//!
//! `cargo run --release -p patient-side --example bench_long_term [-- --plans N]`
//!
//! Prints JSON: microseconds, p50 / p90 / p99 / max.

use std::time::Instant;

use nalgebra::Vector3;
use patient_core::context::{ArmActivity, MotionContext};
use patient_core::predictor::{DecelerateToStop, LongTermPlanner, PlannerStart};
use patient_primitives::task_state::{grasp_point, Pole};
use patient_stack::config::PatientConfig;
use patient_stack::long_term::{library, planner_with_library, Site};
use teleop_protocol::pose::ArmPose;
use teleop_protocol::task::{GrasperArms, MotionPrimitive, StepTarget};
use teleop_protocol::wire::ARM_COUNT;

const MS: u64 = 1_000_000;

/// p50, p90, p99, max and n of `v` (teleop_stats::quantile).
fn percentiles(v: Vec<f64>) -> serde_json::Value {
    serde_json::json!(teleop_stats::quantile::Summary::of(v))
}

/// The history before the outage: both tools at rest, then the left one reaching for source
/// pole 2 for 300 ms with its jaw opening; returns the poses and the time.
fn history(planner: &mut dyn LongTermPlanner, cfg: &PatientConfig, ctx: &MotionContext) -> ([ArmPose; ARM_COUNT], u64) {
    let board = &cfg.task.board;
    let arms = GrasperArms::default();
    let mut poses: [ArmPose; ARM_COUNT] = std::array::from_fn(|a| {
        let rest = teleop_data::synthetic::rest_pose(a);
        ArmPose {
            position_m: board.position(StepTarget::Rest, arms.grasper(a), 0, 0).unwrap_or(rest.position_m),
            ..rest
        }
    });
    let target: Vector3<f64> = grasp_point(board, Pole::Source(2));
    let mut t = 0;
    for _ in 0..300 {
        t += MS;
        poses[1].position_m += (target - poses[1].position_m) * 0.004;
        poses[1].gripper_rad = 0.9;
        planner.observe_executed(t, &poses, Some(ctx));
    }
    (poses, t)
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let plans: usize =
        args.iter().position(|a| a == "--plans").and_then(|i| args.get(i + 1)?.parse().ok()).unwrap_or(50);
    let cfg = PatientConfig::default();
    let lib = library("shipped")?;
    let site = Site::of_home_joints(&cfg);
    let act = |mp| ArmActivity { mp, confidence: 0.9 };
    let ctx =
        MotionContext { time_ns: 300 * MS, arms: [act(MotionPrimitive::Idle), act(MotionPrimitive::TouchGrasperPeg)] };

    let mut plan_us = Vec::new();
    let mut step_us = Vec::new();
    let mut steps_per_plan = 0;
    let mut reported = None;
    for k in 0..plans {
        let mut planner = planner_with_library(&cfg, &site, lib.clone());
        let (mut poses, mut t) = history(&mut planner, &cfg, &ctx);
        let start = PlannerStart { now_ns: t, velocity_m_s: [Vector3::zeros(); ARM_COUNT], context: Some(ctx) };
        let t0 = Instant::now();
        planner.start(&start).map_err(|e| anyhow::anyhow!("{e}"))?;
        plan_us.push(t0.elapsed().as_secs_f64() * 1e6);
        if k > 0 {
            continue;
        }
        loop {
            t += MS;
            let t0 = Instant::now();
            let s = planner.step(t).map_err(|e| anyhow::anyhow!("{e}"))?;
            step_us.push(t0.elapsed().as_secs_f64() * 1e6);
            for (pose, d) in poses.iter_mut().zip(&s.delta.arms) {
                *pose = pose.apply(d);
            }
            planner.observe_executed(t, &poses, Some(&MotionContext { time_ns: t, ..ctx }));
            steps_per_plan += 1;
            if s.safe_state_reached || steps_per_plan > 120_000 {
                break;
            }
        }
        reported = planner.report();
    }
    let mut stop = DecelerateToStop::new(cfg.predictor.long_term_stop_ms);
    let start = PlannerStart { now_ns: 0, velocity_m_s: [Vector3::new(0.01, 0.0, 0.0); ARM_COUNT], context: None };
    let t0 = Instant::now();
    stop.start(&start).map_err(|e| anyhow::anyhow!("{e}"))?;
    let stop_start_us = t0.elapsed().as_secs_f64() * 1e6;
    let mut stop_us = Vec::new();
    for k in 1..=steps_per_plan as u64 {
        let t0 = Instant::now();
        std::hint::black_box(stop.step(k * MS).map_err(|e| anyhow::anyhow!("{e}"))?);
        stop_us.push(t0.elapsed().as_secs_f64() * 1e6);
    }
    let steps: Vec<&str> = reported.as_ref().map(|r| r.steps.iter().map(|s| s.mp).collect()).unwrap_or_default();
    println!(
        "{}",
        serde_json::to_string_pretty(&serde_json::json!({
            "plan_us": percentiles(plan_us),
            "step_us": percentiles(step_us),
            "steps_per_plan": steps_per_plan,
            "plan": steps,
            "baseline_decelerate_to_stop": {"start_us": stop_start_us, "step_us": percentiles(stop_us)},
        }))?
    );
    Ok(())
}
