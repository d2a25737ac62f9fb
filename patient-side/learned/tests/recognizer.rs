//! The recognizer on a small SYNTHETIC data set: seeded training is bitwise reproducible,
//! the loss falls in a few steps, and a saved model loads back or fails with its file named.

use patient_learned::recognizer::{Recognizer, RecognizerConfig};
use patient_learned::train::{recognize_trial, train_recognizer, TrainConfig};
use patient_learned::windows::{trial_features, TrialFeatures};
use teleop_data::dataset::Dataset;

/// Features of a synthetic set of `subjects × trials`, each cut to `seconds`.
fn features(subjects: usize, trials: u32, seconds: f64) -> (tempfile::TempDir, Vec<TrialFeatures>) {
    let dir = tempfile::tempdir().unwrap();
    teleop_data::synthetic::generate_dataset(dir.path(), subjects, trials, 3).unwrap();
    let mut ds = Dataset::load(dir.path()).unwrap();
    ds.truncate_to_seconds(seconds);
    let f = ds.trials.iter().map(trial_features).collect();
    (dir, f)
}

fn tiny() -> RecognizerConfig {
    RecognizerConfig { window: 10, d_model: 8, heads: 2, layers: 1, ffn: 16, dropout: 0.1 }
}

#[test]
fn the_same_seed_gives_bitwise_identical_weights() {
    let (_dir, f) = features(2, 1, 20.0);
    let tc = TrainConfig { max_epochs: 2, batch: 32, stride: 5, seed: 9, ..TrainConfig::default() };
    let run = |tc: &TrainConfig| {
        let (m, h) = train_recognizer(&f[..1], &f[1..], &tiny(), tc, &mut |_| {}).unwrap();
        let w: Vec<(String, Vec<f32>)> = m
            .params()
            .tensors()
            .into_iter()
            .map(|(k, t)| (k, t.flatten_all().unwrap().to_vec1::<f32>().unwrap()))
            .collect();
        (w, h)
    };
    let (a, ha) = run(&tc);
    let (b, hb) = run(&tc);
    assert_eq!(a, b, "same data, seed and threads: the same bits");
    assert_eq!(ha, hb);
    let (c, _) = run(&TrainConfig { seed: 10, ..tc });
    assert_ne!(a, c, "another seed, other weights");
}

#[test]
fn the_loss_falls_in_a_few_steps_and_the_model_round_trips() {
    let (dir, f) = features(2, 1, 30.0);
    let tc =
        TrainConfig { max_epochs: 4, patience: 4, batch: 32, stride: 2, learning_rate: 5e-3, ..TrainConfig::default() };
    let mut losses = Vec::new();
    let (m, history) = train_recognizer(&f[..1], &f[1..], &tiny(), &tc, &mut |p| losses.push(p.train_loss)).unwrap();
    assert!(history.len() >= 2);
    let (first, last) = (losses[0], *losses.last().unwrap());
    assert!(last < 0.8 * first, "the running training loss falls: {first} → {last}");
    assert!(history.last().unwrap().train_loss < history[0].train_loss, "{history:?}");

    let stem = dir.path().join("recognizer");
    m.save(&stem, serde_json::json!({"test": true})).unwrap();
    let (loaded, header) = Recognizer::load(&stem).unwrap();
    assert_eq!(header.config, tiny());
    let a = recognize_trial(&m, &f[1], 64).unwrap();
    let b = recognize_trial(&loaded, &f[1], 64).unwrap();
    assert_eq!(a.predicted, b.predicted, "the loaded model labels as the saved one");
    assert_eq!(a.predicted[0].len(), f[1].frames.len() - 9, "from the first full window on");

    // A corrupt weights file and a header of another vocabulary are errors naming the file.
    std::fs::write(stem.with_extension("safetensors"), b"not a tensor file").unwrap();
    let e = Recognizer::load(&stem).err().unwrap().to_string();
    assert!(e.contains("recognizer.safetensors"), "{e}");
    let json = std::fs::read_to_string(stem.with_extension("json")).unwrap().replace("Touch(Grasper, Peg)", "Reach");
    std::fs::write(stem.with_extension("json"), json).unwrap();
    let e = Recognizer::load(&stem).err().unwrap().to_string();
    assert!(e.contains("recognizer.json") && e.contains("Reach"), "{e}");
    assert!(Recognizer::load(&dir.path().join("missing")).is_err());
}

/// The shipped weights (`models/recognizer/`, made by `patient-side eval recognition` on the
/// default SYNTHETIC set) load, say where they come from, and label a held-out trial of that
/// set as well as their header claims.
#[test]
fn the_shipped_weights_load_and_recognize_their_held_out_trial() {
    let dir = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../models/recognizer"));
    let (model, header) = Recognizer::load(&dir.join("recognizer_T01")).unwrap();
    let training = &header.training;
    assert_eq!(training["data_set"]["manifest"]["generator"], teleop_data::synthetic::GENERATOR);
    assert_eq!(training["data_set"]["manifest"]["seed"], 1);
    assert!(training["revision"].as_str().is_some_and(|r| r.len() >= 40 && !r.ends_with("-dirty")), "{training}");
    // Fold T01's model never saw trial number 1: label S03_T01 of the same set.
    let data = tempfile::tempdir().unwrap();
    teleop_data::synthetic::generate_dataset(data.path(), 8, 6, 1).unwrap();
    let ds = Dataset::load(data.path()).unwrap();
    let trial = ds.trials.iter().find(|t| t.subject == "S03" && t.trial == 1).unwrap();
    let r = recognize_trial(&model, &trial_features(trial), 256).unwrap();
    let accuracy = r.confusion().accuracy();
    assert!(accuracy > 0.85, "held-out accuracy {accuracy}");
    for fold in 1..=6 {
        assert!(Recognizer::load(&dir.join(format!("recognizer_T{fold:02}"))).is_ok(), "fold {fold}");
    }
    assert!(Recognizer::load(&dir.join("recognizer_all")).is_ok());
}

/// The online recognizer on a trial it never saw, as the live node feeds it: poses that went
/// through the arm's base frame and back (default registration), with the quaternion sign
/// flipped as forward kinematics may, one frame at a time. It recognizes nothing until its
/// window is full, again after a reset and after a NaN pose, and labels the frames about as
/// well as the offline pass.
#[test]
fn the_online_recognizer_labels_a_held_out_trial_frame_by_frame() {
    use nalgebra::UnitQuaternion;
    use patient_learned::live::OnlineRecognizer;
    use teleop_protocol::frame::{RegistrationConfig, TaskFrame};
    let dir = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../models/recognizer"));
    let (model, _) = Recognizer::load(&dir.join("recognizer_T01")).unwrap();
    let mut online = OnlineRecognizer::new(model).unwrap();
    assert_eq!(online.frame_period_ns(), 33_333_333);
    let data = tempfile::tempdir().unwrap();
    teleop_data::synthetic::generate_dataset(data.path(), 8, 6, 1).unwrap();
    let ds = Dataset::load(data.path()).unwrap();
    let trial = ds.trials.iter().find(|t| t.subject == "S03" && t.trial == 1).unwrap();
    let labels = trial.labels.as_ref().unwrap();
    let reg = RegistrationConfig {
        base_from_task_translation_m: [0.02, -0.01, -0.17],
        base_from_task_rpy_rad: [0.1, -0.2, 0.5],
        tool_correction_rpy_rad: [0.0, 0.0, -1.8],
    };
    let frame = TaskFrame::from_config(&[reg, reg]);
    let w = online.window_frames();
    let (mut right, mut scored) = (0usize, 0usize);
    for (k, poses) in trial.kinematics.frames.iter().enumerate() {
        let mut base = frame.to_base(poses);
        if k % 2 == 1 {
            base[0].orientation = UnitQuaternion::new_unchecked(-base[0].orientation.into_inner());
        }
        let out = online.push(k as u64 * 33_333_333, frame.to_task(&base)).unwrap();
        assert_eq!(out.is_some(), k + 1 >= w, "frame {k}");
        if let Some(o) = out {
            for a in 0..2 {
                scored += 1;
                right += usize::from(o.arms[a].mp == labels[k].arm[a]);
                assert!((0.0..=1.0).contains(&o.arms[a].confidence));
            }
        }
    }
    let accuracy = right as f64 / scored as f64;
    assert!(accuracy > 0.85, "online accuracy {accuracy}");
    let c = online.counters;
    assert_eq!(
        (c.window.warming_frames, c.recognitions),
        (w as u64 - 1, (trial.kinematics.frames.len() + 1 - w) as u64)
    );
    // A reset, then a NaN pose: each empties the window.
    let first = trial.kinematics.frames[0];
    online.reset();
    for k in 0..w - 1 {
        assert!(online.push(k as u64, first).unwrap().is_none());
    }
    let mut bad = first;
    bad[1].position_m.y = f64::NAN;
    assert!(online.push(0, bad).unwrap().is_none());
    assert!(online.push(1, first).unwrap().is_none(), "the NaN emptied the window");
    assert_eq!(online.counters.window.non_finite_frames, 1);
}

/// The model embedded in the binary is the shipped `recognizer_all` and says its frame rate.
#[test]
fn the_embedded_live_recognizer_is_the_shipped_one() {
    let (model, header) = patient_learned::shipped::live_recognizer().unwrap();
    assert_eq!(header.frame_rate_hz, Some(30.0));
    assert_eq!(header.training["fold"], "all");
    assert!(patient_learned::live::OnlineRecognizer::new(model).is_ok());
}
