//! Training the recognizer, and running it over whole trials.
//!
//! Seeded end to end: the weights ([`crate::seeded`]), the dropout masks and the order of the
//! batches all come from ChaCha8 streams of the one seed, and candle's matrix products split
//! their work by output block, so the same data, seed and thread count give bitwise-identical
//! weights (a test checks it on a tiny model). AdamW, cross-entropy summed over both arms'
//! heads, early stopping on the validation trials' loss with the best epoch's weights kept.

use candle_core::{Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use teleop_protocol::wire::ARM_COUNT;

use crate::metrics::{edit_score, Confusion};
use crate::recognizer::{Mode, Recognizer, RecognizerConfig};
use crate::windows::{window_index, Normalizer, TrialFeatures, CLASSES, FEATURES};
use crate::{LearnedError, Result};

/// How to train.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub seed: u64,
    pub max_epochs: usize,
    /// Stop after this many epochs without a lower validation loss.
    pub patience: usize,
    pub batch: usize,
    pub learning_rate: f64,
    pub weight_decay: f64,
    /// Every `stride`-th window of a training trial is used per epoch.
    pub stride: usize,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self { seed: 1, max_epochs: 20, patience: 3, batch: 128, learning_rate: 2e-3, weight_decay: 1e-4, stride: 4 }
    }
}

/// One epoch's losses.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EpochRecord {
    pub epoch: usize,
    pub train_loss: f64,
    pub validation_loss: f64,
    pub validation_accuracy: f64,
}

/// Where training is, for a progress bar.
#[derive(Clone, Copy, Debug)]
pub struct Progress {
    pub epoch: usize,
    pub max_epochs: usize,
    pub batch: usize,
    pub batches: usize,
    pub train_loss: f64,
}

/// Standardised windows `(B, W, FEATURES)` and their targets `(B · ARM_COUNT)`.
fn batch(
    trials: &[TrialFeatures],
    norm: &Normalizer,
    index: &[(usize, usize)],
    window: usize,
) -> Result<(Tensor, Tensor)> {
    let mut x = vec![0f32; index.len() * window * FEATURES];
    let mut y = Vec::with_capacity(index.len() * ARM_COUNT);
    for (i, &(t, end)) in index.iter().enumerate() {
        let trial = &trials[t];
        for (j, f) in trial.frames[end + 1 - window..=end].iter().enumerate() {
            let at = (i * window + j) * FEATURES;
            norm.apply(f, &mut x[at..at + FEATURES]);
        }
        let labels =
            trial.labels.as_ref().ok_or_else(|| LearnedError::Data(format!("{} has no labels", trial.name)))?;
        y.extend_from_slice(&labels[end]);
    }
    Ok((
        Tensor::from_vec(x, (index.len(), window, FEATURES), &Device::Cpu)?,
        Tensor::from_vec(y, index.len() * ARM_COUNT, &Device::Cpu)?,
    ))
}

/// Mean cross-entropy of `index`'s windows and their frame accuracy.
fn validate(
    model: &Recognizer,
    trials: &[TrialFeatures],
    index: &[(usize, usize)],
    batch_size: usize,
) -> Result<(f64, f64)> {
    let (mut loss, mut right, mut n) = (0.0, 0usize, 0usize);
    for chunk in index.chunks(batch_size.max(1)) {
        let (x, y) = batch(trials, &model.norm, chunk, model.cfg.window)?;
        let logits =
            model.logits(&x, &mut Mode { dropout: 0.0, rng: None })?.reshape((chunk.len() * ARM_COUNT, CLASSES))?;
        loss += candle_nn::loss::cross_entropy(&logits, &y)?.to_scalar::<f32>()? as f64 * chunk.len() as f64;
        let predicted: Vec<u32> = logits.argmax(1)?.to_vec1()?;
        let truth: Vec<u32> = y.to_vec1()?;
        right += predicted.iter().zip(&truth).filter(|(p, t)| p == t).count();
        n += chunk.len();
    }
    Ok((loss / n.max(1) as f64, right as f64 / (n * ARM_COUNT).max(1) as f64))
}

/// Trains a recognizer on `train`, stopping early on `validation` (module docs).
pub fn train_recognizer(
    train: &[TrialFeatures],
    validation: &[TrialFeatures],
    cfg: &RecognizerConfig,
    tc: &TrainConfig,
    progress: &mut dyn FnMut(&Progress),
) -> Result<(Recognizer, Vec<EpochRecord>)> {
    let refs: Vec<&TrialFeatures> = train.iter().collect();
    let model = Recognizer::new(cfg.clone(), Normalizer::fit(&refs), tc.seed)?;
    let mut index = window_index(train, cfg.window, tc.stride);
    let val_index = window_index(validation, cfg.window, tc.stride);
    if index.is_empty() || val_index.is_empty() {
        return Err(LearnedError::Data(format!(
            "no labelled windows of {} frames to train ({}) or validate ({}) on",
            cfg.window,
            index.len(),
            val_index.len()
        )));
    }
    let mut opt = AdamW::new(
        model.params().vars(),
        ParamsAdamW { lr: tc.learning_rate, weight_decay: tc.weight_decay, ..Default::default() },
    )?;
    let mut order_rng = ChaCha8Rng::seed_from_u64(tc.seed ^ 0x0bad_cafe);
    let mut dropout_rng = ChaCha8Rng::seed_from_u64(tc.seed ^ 0xd50_0007);
    let (mut history, mut best) = (Vec::new(), BestWeights::default());
    let batches = index.len().div_ceil(tc.batch.max(1));
    for epoch in 1..=tc.max_epochs {
        index.shuffle(&mut order_rng);
        let mut sum = 0.0;
        for (bi, chunk) in index.chunks(tc.batch.max(1)).enumerate() {
            let (x, y) = batch(train, &model.norm, chunk, cfg.window)?;
            let mut mode = Mode { dropout: cfg.dropout, rng: Some(&mut dropout_rng) };
            let logits = model.logits(&x, &mut mode)?.reshape((chunk.len() * ARM_COUNT, CLASSES))?;
            let loss = candle_nn::loss::cross_entropy(&logits, &y)?;
            opt.backward_step(&loss)?;
            sum += loss.to_scalar::<f32>()? as f64;
            progress(&Progress {
                epoch,
                max_epochs: tc.max_epochs,
                batch: bi + 1,
                batches,
                train_loss: sum / (bi + 1) as f64,
            });
        }
        let (validation_loss, validation_accuracy) = validate(&model, validation, &val_index, tc.batch)?;
        history.push(EpochRecord { epoch, train_loss: sum / batches as f64, validation_loss, validation_accuracy });
        best.offer(epoch, validation_loss, model.params())?;
        if best.epochs_since(epoch) >= tc.patience {
            break;
        }
    }
    best.restore(model.params())?;
    Ok((model, history))
}

/// Early stopping's memory: the weights of the epoch with the lowest validation loss so far
/// (the first such epoch on a tie).
pub struct BestWeights {
    epoch: usize,
    loss: f64,
    weights: Option<std::collections::BTreeMap<String, Tensor>>,
}

impl Default for BestWeights {
    fn default() -> Self {
        Self { epoch: 0, loss: f64::INFINITY, weights: None }
    }
}

impl BestWeights {
    /// Keeps a copy of `params` if `loss` is lower than every loss before.
    pub fn offer(&mut self, epoch: usize, loss: f64, params: &crate::seeded::Params) -> Result<()> {
        if self.weights.is_none() || loss < self.loss {
            let copy = params.tensors().into_iter().map(|(k, t)| Ok((k, t.copy()?))).collect::<Result<_>>()?;
            (self.epoch, self.loss, self.weights) = (epoch, loss, Some(copy));
        }
        Ok(())
    }

    /// Epochs since the best one.
    pub fn epochs_since(&self, epoch: usize) -> usize {
        epoch.saturating_sub(self.epoch)
    }

    /// Puts the best weights back into `params`.
    pub fn restore(self, params: &crate::seeded::Params) -> Result<()> {
        match self.weights {
            Some(w) => params.assign(&w),
            None => Ok(()),
        }
    }
}

/// A recognizer's labels for one trial, per arm, from frame `window − 1` on (the window must
/// be full before the output is trusted), against the trial's own labels.
#[derive(Clone, Debug)]
pub struct TrialRecognition {
    pub name: String,
    pub predicted: [Vec<u32>; ARM_COUNT],
    pub truth: [Vec<u32>; ARM_COUNT],
}

impl TrialRecognition {
    pub fn confusion(&self) -> Confusion {
        let mut c = Confusion::new();
        for a in 0..ARM_COUNT {
            for (t, p) in self.truth[a].iter().zip(&self.predicted[a]) {
                c.add(*t, *p);
            }
        }
        c
    }

    /// Mean edit score of the two arms.
    pub fn edit_score(&self) -> f64 {
        (0..ARM_COUNT).map(|a| edit_score(&self.truth[a], &self.predicted[a])).sum::<f64>() / ARM_COUNT as f64
    }
}

/// Runs `model` over every full window of a labelled trial.
pub fn recognize_trial(model: &Recognizer, trial: &TrialFeatures, batch_size: usize) -> Result<TrialRecognition> {
    let index: Vec<(usize, usize)> = window_index(std::slice::from_ref(trial), model.cfg.window, 1);
    let mut predicted: [Vec<u32>; ARM_COUNT] = Default::default();
    let mut truth: [Vec<u32>; ARM_COUNT] = Default::default();
    for chunk in index.chunks(batch_size.max(1)) {
        let (x, y) = batch(std::slice::from_ref(trial), &model.norm, chunk, model.cfg.window)?;
        let p: Vec<Vec<u32>> = model.logits(&x, &mut Mode { dropout: 0.0, rng: None })?.argmax(2)?.to_vec2()?;
        let y: Vec<u32> = y.to_vec1()?;
        for (i, arms) in p.iter().enumerate() {
            for a in 0..ARM_COUNT {
                predicted[a].push(arms[a]);
                truth[a].push(y[i * ARM_COUNT + a]);
            }
        }
    }
    Ok(TrialRecognition { name: trial.name.clone(), predicted, truth })
}
