//! # patient-learned
//!
//! Learned models of the recovery framework, on candle's CPU backend, trained by our own code.
//!
//! - [`seeded`]: the parameter store with our own seeded initialisation and dropout (candle
//!   cannot seed its CPU random generator), so the same data, seed and revision give
//!   bitwise-identical weights;
//! - [`cnmp`]: the conditional neural movement primitive of each MP (long-term recovery's
//!   library), its training and its set file;
//! - [`encoder`]: the Transformer blocks the models share (linear, layer norm, encoder layer);
//! - [`windows`]: a data set's trials as K11 feature windows and per-arm MP labels;
//! - [`recognizer`]: the motion-primitive recognizer, a small Transformer encoder in the
//!   spirit of MTRSAP over both arms' K11 features in a 1 s window;
//! - [`train`]: training with early stopping on a validation split of the training subjects;
//! - [`predictor`]: the MP-conditioned short-term predictor, a small Transformer that predicts
//!   1 s of both arms' poses from 1 s of K11 and the MP labels;
//! - [`train_predictor`]: its training (random-walk input noise, skill curriculum) and its
//!   open-loop horizon error;
//! - [`model_file`]: what every saved model shares (header identity, normalisation, errors);
//! - [`metrics`]: frame accuracy, macro-F1 and the segmental edit score;
//! - [`experiment`]: the recognizer over the leave-one-super-trial-out folds;
//! - [`live`]: the recognizer online, over a sliding window of measured poses (sans-IO);
//! - [`shipped`]: the shipped live recognizer, embedded in the binary.
//!
//! The crate sits above the pure core: nothing in `patient-core` depends on candle
//! (`.ci/check-layers`).

pub mod cnmp;
pub mod encoder;
pub mod experiment;
pub mod live;
pub mod metrics;
pub mod model_file;
pub mod predictor;
pub mod recognizer;
pub mod seeded;
pub mod shipped;
pub mod train;
pub mod train_predictor;
pub mod windows;

/// Errors of the learned models.
#[derive(Debug, thiserror::Error)]
pub enum LearnedError {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error("{path}: {message}")]
    Model { path: String, message: String },
    #[error("{0}")]
    Data(String),
}

pub type Result<T> = std::result::Result<T, LearnedError>;
