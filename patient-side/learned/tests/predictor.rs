//! The MP-conditioned predictor on a small SYNTHETIC data set: its targets invert exactly,
//! seeded training (noise and curriculum included) is bitwise reproducible, it learns, and a
//! saved model predicts as the one in memory.

use patient_learned::predictor::{Predictor, PredictorConfig, WindowInput};
use patient_learned::train::TrainConfig;
use patient_learned::train_predictor::{
    prediction_windows, train_predictor, validate_predictor, PredictionTrial, PredictorTrainConfig,
};
use teleop_data::dataset::Dataset;

fn trials(subjects: usize, seconds: f64) -> (tempfile::TempDir, Vec<PredictionTrial>) {
    let dir = tempfile::tempdir().unwrap();
    teleop_data::synthetic::generate_dataset(dir.path(), subjects, 1, 4).unwrap();
    let mut ds = Dataset::load(dir.path()).unwrap();
    ds.truncate_to_seconds(seconds);
    let t = ds.trials.iter().map(PredictionTrial::of).collect();
    (dir, t)
}

fn tiny(use_mp: bool) -> PredictorConfig {
    PredictorConfig { window: 10, horizon: 8, d_model: 8, heads: 2, layers: 1, ffn: 16, dropout: 0.1, use_mp }
}

#[test]
fn targets_and_poses_invert() {
    let (_dir, t) = trials(1, 10.0);
    let p = &t[0].poses;
    let cfg = tiny(true);
    let mut raw = vec![0f32; cfg.outputs()];
    Predictor::raw_targets(&p[20], &p[21..29], &mut raw);
    let norm = patient_learned::windows::Normalizer { mean: [0.0; 22], std: [1.0; 22] };
    let model = Predictor::new(cfg.clone(), norm, vec![1.0; cfg.outputs()], 30.0, 1).unwrap();
    let back = model.poses_from_outputs(&p[20], &raw);
    for (i, f) in back.iter().enumerate() {
        for a in 0..2 {
            assert!((f[a].position_m - p[21 + i][a].position_m).norm() < 1e-6, "frame {i} arm {a}");
            assert!(f[a].orientation.angle_to(&p[21 + i][a].orientation) < 1e-5);
        }
    }
}

#[test]
fn seeded_training_repeats_bit_for_bit_learns_and_round_trips() {
    let (_dir, t) = trials(4, 20.0);
    let base = TrainConfig { max_epochs: 8, batch: 32, stride: 3, seed: 7, ..TrainConfig::default() };
    let tc = PredictorTrainConfig { base, stage_epochs: 1, ..PredictorTrainConfig::default() };
    let run = |tc: &PredictorTrainConfig| train_predictor(&t[..3], &t[3..], &tiny(true), tc, &mut |_| {}).unwrap();
    let (a, ha) = run(&tc);
    let (b, hb) = run(&tc);
    let weights = |m: &Predictor| -> Vec<Vec<f32>> {
        m.params().tensors().values().map(|t| t.flatten_all().unwrap().to_vec1().unwrap()).collect()
    };
    assert_eq!(weights(&a), weights(&b), "same data, seed and threads: the same bits");
    assert_eq!(ha, hb);
    // The curriculum ran its stages (of four subjects S01 is a novice, S02–S03 intermediates,
    // S04 an expert and the validation split), then all.
    let stages: Vec<&str> = ha.iter().map(|e| e.stage.as_str()).collect();
    assert_eq!(stages.first(), Some(&"novice"), "{stages:?}");
    assert!(stages.contains(&"all"), "{stages:?}");
    assert!(ha.last().unwrap().train_loss < ha[0].train_loss, "the loss falls: {ha:?}");
    // Saved and loaded, it predicts the same poses.
    let dir = tempfile::tempdir().unwrap();
    let stem = dir.path().join("p");
    a.save(&stem, serde_json::json!({"note": "test"})).unwrap();
    let (loaded, header) = Predictor::load(&stem).unwrap();
    assert_eq!(header.frame_rate_hz, 30.0);
    let tr = &t[3];
    let w = WindowInput { poses: &tr.poses[0..10], mp: tr.mp.as_ref().map(|m| &m[0..10]) };
    assert_eq!(a.predict(&w).unwrap(), loaded.predict(&w).unwrap());
    let index = prediction_windows(&t[3..], &loaded.cfg, 5);
    let (_, rmse_mm) = validate_predictor(&loaded, &t[3..], &index).unwrap();
    assert!(rmse_mm.is_finite() && rmse_mm > 0.0);
    // A corrupt file is an error that names it.
    std::fs::write(stem.with_extension("safetensors"), b"junk").unwrap();
    assert!(Predictor::load(&stem).err().unwrap().to_string().contains("p.safetensors"));
}

/// The shipped fold and live predictors (trained on the default SYNTHETIC set) load from the
/// binary, say they were trained on that set, and the fold models beat holding the last velocity open loop on a trial
/// their fold never saw.
#[test]
fn the_shipped_predictors_load_and_beat_constant_velocity_on_a_held_out_trial() {
    use patient_learned::shipped::{fold_predictor, training_matches};
    use patient_learned::train_predictor::constant_velocity_rmse_mm;
    let data = tempfile::tempdir().unwrap();
    teleop_data::synthetic::generate_dataset(data.path(), 8, 6, 1).unwrap();
    let ds = Dataset::load(data.path()).unwrap();
    for (prefix, use_mp) in [("predictor", true), ("predictor_no_mp", false)] {
        for k in 1..=6 {
            let (model, header) = fold_predictor(prefix, k).unwrap().unwrap();
            assert!(training_matches(&header.training, &ds), "{prefix} fold {k}");
            assert_eq!(header.training["fold"], k.to_string());
            assert_eq!(model.cfg.use_mp, use_mp, "{prefix} fold {k}");
        }
        assert!(fold_predictor(prefix, 7).is_none());
    }
    assert!(fold_predictor("recognizer", 1).is_none());
    for (prefix, use_mp) in [("predictor", true), ("predictor_no_mp", false)] {
        let (name, loaded) = patient_learned::shipped::live_predictor(prefix).unwrap();
        let (model, header) = loaded.unwrap();
        assert!(name.contains(&format!("{prefix}_all")), "{name}");
        assert!(training_matches(&header.training, &ds), "{name}");
        assert_eq!((header.training["fold"].as_str(), model.cfg.use_mp), (Some("all"), use_mp), "{name}");
    }
    assert!(patient_learned::shipped::live_predictor("predictor_no_noise").is_none());
    let (model, _) = fold_predictor("predictor", 1).unwrap().unwrap();
    let trial = ds.trials.iter().find(|t| t.subject == "S03" && t.trial == 1).unwrap();
    let test = vec![PredictionTrial::of(trial)];
    let index = prediction_windows(&test, &model.cfg, 3);
    let (_, rmse_mm) = validate_predictor(&model, &test, &index).unwrap();
    let cv_mm = constant_velocity_rmse_mm(&test, &model.cfg, &index);
    assert!(rmse_mm < 0.7 * cv_mm, "horizon RMSE {rmse_mm:.2} mm against constant velocity {cv_mm:.2} mm");
}
