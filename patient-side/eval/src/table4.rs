//! Table IV (paper V-D): the end-to-end framework against its halves, on the interruptions of
//! [`crate::interruptions`] (the same points: `--per-mp` per MP, the same seed), each run to
//! the checked safe state.
//!
//! - `end_to_end`: the Transformer (the fold's predictor through [`crate::horizon_feed`],
//!   the Kalman filter behind it; its MPs from the fold's recognizer on the executed poses
//!   where `eval table4` has one, else the data set's labels) for `T_max`, then the
//!   primitives planner with the fold's library, each MP running its validation-chosen model
//!   ("the best combination"). The planner's MP under way is still the data set's label
//!   ([`crate::interruptions`]);
//! - `dmp_only`: the same planner from the moment the outage is detected (`T_max` of
//!   [`DMP_ONLY_T_MAX_MS`]: no short-term phase);
//! - `transformer_only`: the Transformer until the demonstration's transfer ends, no
//!   Long-Term Recovery.
//!
//! Errors: the executed path of both arms from the outage to the end against the demonstrated
//! rest of the transfer, after DTW (the paper's metric: `position_rmse_mm`,
//! `orientation_rmse_rad`) and resampled to the same length (`_resampled`, the course only,
//! as `eval interruptions` reports), pooled per MP of the outage.
//!
//! Fig. 10 ([`fig10`]): one `end_to_end` run whose outage falls in a `Touch(Grasper, Peg)`,
//! both arms axis by axis against the demonstration, and the same run as an MCAP file that
//! opens in Foxglove: executed and intended tool poses, `/tf`, mode events, and the planned
//! (the plan's step goals) and executed paths as `foxglove.PosesInFrame`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use patient_stack::config::PatientConfig;
use patient_stack::frames::{world_from_base, ARM_FRAMES, TOOL_FRAMES};
use patient_stack::registry;
use teleop_data::dataset::Dataset;
use teleop_protocol::pose::ArmPose;
use teleop_protocol::task::MotionPrimitive;
use teleop_protocol::wire::ARM_COUNT;
use teleop_record::records::{EXECUTED_PATH, INTENDED_POSE, PLANNED_PATH, TF, TOOL_POSE};
use teleop_record::{frame_transform, pose_in_frame, poses_in_frame, Recorder};

use crate::figures::{plot_axes, Series};
use crate::interruptions::{
    choose, evaluate_methods, run_one, FoldInputs, InterruptionPlan, InterruptionResults, LongTerm, Method, RunInputs,
};
use crate::report::{ReportError, PALETTE};

/// `dmp_only`'s `T_max`, ms: Long-Term Recovery starts at the detection.
pub const DMP_ONLY_T_MAX_MS: f64 = 1e-3;

/// The methods, in report order (module docs).
pub const METHODS: [Method; 3] = [
    Method { name: "end_to_end", short_term: &registry::TRANSFORMER, t_max_ms: None, long_term: LongTerm::Primitives },
    Method {
        name: "dmp_only",
        short_term: &registry::KALMAN,
        t_max_ms: Some(DMP_ONLY_T_MAX_MS),
        long_term: LongTerm::Primitives,
    },
    Method { name: "transformer_only", short_term: &registry::TRANSFORMER, t_max_ms: None, long_term: LongTerm::Never },
];

/// Every interruption with the three methods.
pub fn evaluate(
    ds: &Dataset,
    base: &PatientConfig,
    plan: &InterruptionPlan,
    folds: &FoldInputs,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> InterruptionResults {
    evaluate_methods(ds, base, plan, &METHODS, folds, false, progress)
}

/// Per MP and pooled, end-to-end over each half (position, after DTW): the goals are
/// ≤ 0.65 against `dmp_only` and ≤ 0.35 against `transformer_only`, pooled.
pub fn ratios(res: &InterruptionResults, mp: Option<MotionPrimitive>) -> (f64, f64) {
    let pos = |m: &str| res.cell(m, mp).errors_dtw.position_rmse_mm();
    let e2e = pos("end_to_end");
    (e2e / pos("dmp_only"), e2e / pos("transformer_only"))
}

/// `table4.csv`: `method,mp,position_rmse_mm,orientation_rmse_rad,position_rmse_resampled_mm,
/// orientation_rmse_resampled_rad,safe_state_rate,envelope_violations,runs` (pooled row
/// `all MPs`).
pub fn csv(res: &InterruptionResults) -> String {
    let mut s = String::from(
        "method,mp,position_rmse_mm,orientation_rmse_rad,position_rmse_resampled_mm,orientation_rmse_resampled_rad,\
         safe_state_rate,envelope_violations,runs\n",
    );
    for m in METHODS {
        let rows = res.mps().into_iter().map(|mp| (mp.label(), res.cell(m.name, Some(mp))));
        for (label, c) in rows.chain([("all MPs", res.cell(m.name, None))]) {
            s.push_str(&format!(
                "{},\"{label}\",{:.4},{:.5},{:.4},{:.5},{:.4},{},{}\n",
                m.name,
                c.errors_dtw.position_rmse_mm(),
                c.errors_dtw.orientation_rmse_rad(),
                c.errors.position_rmse_mm(),
                c.errors.orientation_rmse_rad(),
                c.safe_state_rate(),
                c.envelope_clamps,
                c.runs
            ));
        }
    }
    s
}

/// The paper's Table IV (DESK), position mm / orientation rad, in its MP order.
const PAPER: [(&str, [(f64, f64); 6]); 3] = [
    ("transformer_only", [(9.67, 0.285), (6.77, 0.29), (5.625, 0.135), (3.635, 0.06), (3.16, 0.585), (2.53, 0.087)]),
    ("dmp_only", [(5.075, 0.195), (3.75, 0.30), (3.23, 0.075), (2.255, 0.0105), (2.05, 0.18), (1.64, 0.053)]),
    ("end_to_end", [(3.85, 0.15), (3.135, 0.245), (2.865, 0.06), (1.71, 0.058), (1.325, 0.165), (1.038, 0.039)]),
];

/// `table4.md`: ours beside the paper's, the goals, the safe states.
pub fn markdown(res: &InterruptionResults, synthetic: bool, t_max_ms: f64) -> String {
    let data = if synthetic { "SYNTHETIC data" } else { "real data" };
    let mut md = format!(
        "# Table IV: end-to-end recovery against its halves ({data})\n\n{} complete outages at random points of the \
         labelled MPs of every LOSO fold's test trials (the interruptions of `eval interruptions`); T_max = {t_max_ms:.0} \
         ms (module docs of `patient_eval::table4`). Position RMSE mm / orientation RMSE rad of the executed against \
         the demonstrated rest of the transfer after DTW (the paper's metric); in brackets the position RMSE resampled \
         (the course only); then the safe-state rate. Evaluated in {:.0} s.\n\n| MP | runs |",
        res.interruptions, res.wall_s
    );
    for m in METHODS {
        md.push_str(&format!(" {} |", m.name));
    }
    md.push_str(&format!("\n|---|---|{}\n", "---|".repeat(METHODS.len())));
    for mp in res.mps().into_iter().map(Some).chain([None]) {
        md.push_str(&format!("| {} | {} |", mp.map_or("all MPs", |m| m.label()), res.cell(METHODS[0].name, mp).runs));
        for m in METHODS {
            let c = res.cell(m.name, mp);
            md.push_str(&format!(
                " {:.2} / {:.3} ({:.2}) {:.0} % |",
                c.errors_dtw.position_rmse_mm(),
                c.errors_dtw.orientation_rmse_rad(),
                c.errors.position_rmse_mm(),
                100.0 * c.safe_state_rate()
            ));
        }
        md.push('\n');
    }
    let (to_dmp, to_transformer) = ratios(res, None);
    md.push_str(&format!(
        "\nGoals (issue 16), pooled position after DTW: end-to-end / dmp_only ≤ 0.65: **{to_dmp:.2}**; end-to-end / \
         transformer_only ≤ 0.35: **{to_transformer:.2}**.\n\nThe paper's Table IV (DESK, real surgeons), position mm / \
         orientation rad:\n\n"
    ));
    md.push_str(&crate::table3::paper_table(&PAPER));
    md
}

/// Fig. 10 (module docs): `out/fig10.png` and `out/fig10.mcap`; the files written.
pub fn fig10(
    ds: &Dataset,
    base: &PatientConfig,
    plan: &InterruptionPlan,
    folds: &FoldInputs,
    out: &Path,
) -> Result<Vec<PathBuf>, ReportError> {
    let picked = choose(ds, plan.per_mp, plan.seed).into_iter().find(|it| it.mp == MotionPrimitive::TouchGrasperPeg);
    let Some(it) = picked else { return Ok(Vec::new()) };
    let fold = ds.trials[it.trial].trial;
    let empty = std::sync::Arc::new(patient_primitives::library::DmpLibrary::default());
    let method = &METHODS[0];
    let inputs = RunInputs {
        library: folds.libraries.get(&fold).unwrap_or(&empty),
        horizon: folds.horizons.get(&fold),
        kalman: folds.kalman.get(&fold),
    };
    let run = run_one(ds, base, inputs, plan, &it, method);
    let trial = &ds.trials[it.trial];
    let rate = trial.kinematics.rate_hz;
    let before = (2.0 * rate) as usize;
    let first = it.frame.saturating_sub(before);
    let t_outage = it.frame as f64 / rate;
    let period_s = base.control_period_us as f64 * 1e-6;
    let lt_start_s = run.plan.as_ref().map(|p| p.started_ns as f64 / 1e9);
    let mut rows = Vec::new();
    for arm in 0..ARM_COUNT {
        let mm = |p: &ArmPose| -> [f64; 3] { (p.position_m * 1e3).into() };
        let demo: Vec<(f64, [f64; 3])> = (first..it.transfer_end_frame.min(trial.kinematics.frames.len()))
            .map(|k| (k as f64 / rate, mm(&trial.kinematics.frames[k][arm])))
            .collect();
        let (short, long): (Vec<_>, Vec<_>) = run
            .executed
            .iter()
            .enumerate()
            .step_by(10)
            .map(|(k, p)| (t_outage + k as f64 * period_s, mm(&p[arm])))
            .partition(|(t, _)| lt_start_s.is_none_or(|s| *t < s));
        let grasper = if arm == 0 { "right grasper (PSM1)" } else { "left grasper (PSM2)" };
        rows.push((
            grasper.to_string(),
            vec![
                Series {
                    name: "demonstration (intended)".into(),
                    color: plotters::style::BLACK,
                    dashed: false,
                    points: demo,
                },
                Series { name: "short-term (Transformer)".into(), color: PALETTE[3], dashed: false, points: short },
                Series { name: "long-term (primitives)".into(), color: PALETTE[0], dashed: true, points: long },
            ],
        ));
    }
    let mut marks = vec![(t_outage, "outage")];
    if let Some(s) = lt_start_s {
        marks.push((s, "long-term"));
    }
    let title = format!(
        "Fig. 10: an outage in {} of {} at frame {} ({}), {}",
        it.mp.label(),
        trial.kinematics.name,
        it.frame,
        if run.safe { "safe state reached" } else { "safe state NOT reached" },
        if ds.manifest.synthetic { "SYNTHETIC data" } else { "real data" }
    );
    let mut files = Vec::new();
    let png = out.join("fig10.png");
    if plot_axes(&png, &title, &rows, &marks)? {
        files.push(png);
    }
    let mcap = out.join("fig10.mcap");
    write_fig10_mcap(&mcap, ds, &it, &run, base, first)
        .map_err(|e| ReportError::Plot { path: mcap.clone(), message: e.to_string() })?;
    files.push(mcap);
    Ok(files)
}

/// Fig. 10's run as MCAP (module docs). Times are the trial's, from its first frame.
fn write_fig10_mcap(
    path: &Path,
    ds: &Dataset,
    it: &crate::interruptions::Interruption,
    run: &crate::interruptions::RunResult,
    base: &PatientConfig,
    first: usize,
) -> Result<(), teleop_record::RecordError> {
    let trial = &ds.trials[it.trial];
    let rate = trial.kinematics.rate_hz;
    let metadata = BTreeMap::from([
        ("figure".to_string(), "10".to_string()),
        ("trial".to_string(), trial.kinematics.name.clone()),
        ("outage_frame".to_string(), it.frame.to_string()),
        ("method".to_string(), run.method.to_string()),
        ("synthetic".to_string(), ds.manifest.synthetic.to_string()),
    ]);
    let mut rec = Recorder::create(path, 0, metadata)?;
    let mut topics = vec![TF.channel()];
    for a in 0..ARM_COUNT {
        topics.extend([
            TOOL_POSE[a].channel(),
            INTENDED_POSE[a].channel(),
            PLANNED_PATH[a].channel(),
            EXECUTED_PATH[a].channel(),
        ]);
    }
    rec.add_topics(&topics)?;
    for a in 0..ARM_COUNT {
        rec.record(&TF, 0, &frame_transform(0, "world", ARM_FRAMES[a], &world_from_base(a)))?;
    }
    let ns = |t_s: f64| (t_s * 1e9) as u64;
    let task_frame = base.task_frame.task_frame();
    let to_base = |a: usize, p: &ArmPose| task_frame.arms[a].to_base(p);
    for k in first..it.transfer_end_frame.min(trial.kinematics.frames.len()) {
        let t = ns(k as f64 / rate);
        for a in 0..ARM_COUNT {
            rec.record(
                &INTENDED_POSE[a],
                t,
                &pose_in_frame(t, ARM_FRAMES[a], &to_base(a, &trial.kinematics.frames[k][a])),
            )?;
        }
    }
    let t0 = it.frame as f64 / rate;
    let period_s = base.control_period_us as f64 * 1e-6;
    for (k, p) in run.executed.iter().enumerate().step_by(10) {
        let t = ns(t0 + k as f64 * period_s);
        for a in 0..ARM_COUNT {
            let pose = to_base(a, &p[a]);
            rec.record(&TOOL_POSE[a], t, &pose_in_frame(t, ARM_FRAMES[a], &pose))?;
            rec.record(&TF, t, &frame_transform(t, ARM_FRAMES[a], TOOL_FRAMES[a], &pose))?;
        }
    }
    let end = ns(t0 + run.executed.len() as f64 * period_s);
    for a in 0..ARM_COUNT {
        let executed: Vec<ArmPose> = run.executed.iter().step_by(33).map(|p| to_base(a, &p[a])).collect();
        rec.record(&EXECUTED_PATH[a], end, &poses_in_frame(end, ARM_FRAMES[a], &executed))?;
        if let Some(plan) = &run.plan {
            let mut goals = vec![run.executed.first().map_or(ArmPose::identity(), |p| to_base(a, &p[a]))];
            for s in plan.steps.iter().filter(|s| s.arm == a) {
                let mut g = *goals.last().unwrap_or(&ArmPose::identity());
                let task = ArmPose { position_m: nalgebra::Vector3::from(s.goal_m), ..ArmPose::identity() };
                g.position_m = to_base(a, &task).position_m;
                goals.push(g);
            }
            let t = ns(plan.started_ns as f64 / 1e9);
            rec.record(&PLANNED_PATH[a], t, &poses_in_frame(t, ARM_FRAMES[a], &goals))?;
        }
    }
    rec.finish()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::horizon_feed::HorizonSource;
    use crate::protocol::StreamSpec;
    use patient_learned::predictor::{Predictor, PredictorConfig};
    use patient_learned::windows::{Normalizer, FEATURES};
    use std::sync::Arc;
    use teleop_data::interpolation::Interpolation;

    /// On a small SYNTHETIC set with an untrained (random, SYNTHETIC) predictor: the three
    /// methods run on the same interruptions; `dmp_only` plans right at the detection,
    /// `end_to_end` after T_max, `transformer_only` never; the CSV has the names other tools
    /// read.
    #[test]
    fn the_three_methods_switch_where_they_should() {
        let dir = tempfile::tempdir().unwrap();
        teleop_data::synthetic::generate_dataset(dir.path(), 3, 3, 5).unwrap();
        let ds = Dataset::load(dir.path()).unwrap();
        let cfg = PredictorConfig {
            window: 30,
            horizon: 30,
            d_model: 8,
            heads: 2,
            layers: 1,
            ffn: 8,
            dropout: 0.0,
            use_mp: true,
        };
        let norm = Normalizer { mean: [0.0; FEATURES], std: [1.0; FEATURES] };
        let model = Arc::new(Predictor::new(cfg.clone(), norm, vec![1e-4; cfg.outputs()], 30.0, 3).unwrap());
        let mut folds = FoldInputs::default();
        for fold in ds.loso_folds() {
            let segs = crate::library_fit::segments_of(&ds, &fold.train);
            let lib = patient_primitives::library::DmpLibrary::learn(&Default::default(), &segs).unwrap();
            folds.libraries.insert(fold.held_out_trial, Arc::new(lib));
            folds.horizons.insert(
                fold.held_out_trial,
                HorizonSource { model: Arc::clone(&model), latency_ns: 1_000_000, recognizer: None },
            );
        }
        let plan = InterruptionPlan {
            per_mp: 1,
            seed: 3,
            stream: StreamSpec::live(500.0, Interpolation::Cubic),
            max_run_s: 60.0,
            threads: 2,
        };
        let base = PatientConfig::default();
        let res = evaluate(&ds, &base, &plan, &folds, &|_, _| {});
        assert_eq!(res.runs.len(), 3 * res.interruptions);
        for r in &res.runs {
            let rate = ds.trials[r.interruption.trial].kinematics.rate_hz;
            let outage_ns = (r.interruption.frame as f64 / rate * 1e9) as u64;
            let started = r.plan.as_ref().map(|p| p.started_ns.saturating_sub(outage_ns) as f64 / 1e6);
            match r.method {
                "dmp_only" => assert!(started.is_some_and(|ms| ms < 200.0), "{started:?}"),
                "end_to_end" => assert!(started.is_some_and(|ms| ms >= base.controller.t_max_ms - 50.0), "{started:?}"),
                _ => assert!(started.is_none(), "transformer_only plans nothing: {started:?}"),
            }
            assert!(r.errors_dtw.position_rmse_mm().is_finite());
        }
        let text = csv(&res);
        assert!(text.starts_with("method,mp,position_rmse_mm,orientation_rmse_rad,"), "{text}");
        for m in ["end_to_end", "dmp_only", "transformer_only"] {
            assert!(text.contains(&format!("{m},\"all MPs\"")), "{text}");
        }
        // Fig. 10's recording holds the planned and executed paths beside the poses.
        let out = tempfile::tempdir().unwrap();
        let files = fig10(&ds, &base, &plan, &folds, out.path()).unwrap();
        let mcap = files.iter().find(|f| f.extension().is_some_and(|e| e == "mcap")).expect("fig10.mcap");
        let rec = teleop_record::read_recording(mcap).unwrap();
        for topic in ["/psm1/planned_path", "/psm2/executed_path", "/psm1/tool_pose", "/psm2/intended_pose", "/tf"] {
            assert!(rec.on_topic(topic).next().is_some(), "no {topic} in {}", mcap.display());
        }
    }
}
