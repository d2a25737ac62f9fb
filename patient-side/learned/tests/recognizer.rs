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
