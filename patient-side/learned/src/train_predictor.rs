//! Training the MP-conditioned predictor, and scoring its horizons open loop.
//!
//! As the recognizer's training (`crate::train`), seeded end to end: weights, dropout, batch
//! order and the input noise all come from ChaCha8 streams of the one seed. AdamW on the mean
//! squared error of the standardised targets, early stopping on the validation trials with
//! the best epoch's weights kept. Two things are the paper's:
//!
//! - **Noise.** A random walk, per window and feature, with steps N(0, σ_v) (σ_v = 0.0003 as
//!   the paper after [41]), is added to the raw K11 input before standardisation, so the
//!   model learns to predict from a slightly wrong past, as it will when it rolls out on its
//!   own predictions.
//! - **Curriculum.** With skills known, the first `stage_epochs` epochs train on the novices'
//!   trials only, the next on the intermediates', the next on the experts', then on all
//!   (where early stopping applies). A stage without trials is skipped.

use candle_core::{Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use teleop_data::dataset::{Skill, Trial};
use teleop_protocol::pose::ArmPose;
use teleop_protocol::task::MotionPrimitive;
use teleop_protocol::wire::ARM_COUNT;

use crate::encoder::Mode;
use crate::predictor::{Predictor, PredictorConfig, WindowInput};
use crate::train::{BestWeights, Progress, TrainConfig};
use crate::windows::{trial_features, Normalizer, FEATURES};
use crate::{LearnedError, Result};

/// One trial as the predictor trains on it.
#[derive(Clone, Debug)]
pub struct PredictionTrial {
    pub name: String,
    pub subject: String,
    pub trial: u32,
    pub skill: Option<Skill>,
    pub rate_hz: f64,
    pub poses: Vec<[ArmPose; ARM_COUNT]>,
    /// Per frame, each arm's MP (`None` for an unlabelled trial).
    pub mp: Option<Vec<[MotionPrimitive; ARM_COUNT]>>,
}

impl PredictionTrial {
    pub fn of(t: &Trial) -> Self {
        Self {
            name: format!("{}_T{:02}", t.subject, t.trial),
            subject: t.subject.clone(),
            trial: t.trial,
            skill: t.skill,
            rate_hz: t.kinematics.rate_hz,
            poses: t.kinematics.frames.clone(),
            mp: t.labels.as_ref().map(|l| l.iter().map(|f| f.arm).collect()),
        }
    }
}

/// How to train the predictor: the recognizer's settings (`base`, shown flat in the saved
/// header) and the predictor's own.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PredictorTrainConfig {
    #[serde(flatten)]
    pub base: TrainConfig,
    /// σ_v of the random-walk input noise; 0 turns it off.
    pub noise_sigma: f64,
    /// Novices, intermediates, experts, then all (module docs); false trains on all from the start.
    pub curriculum: bool,
    /// Epochs of each curriculum stage before the last.
    pub stage_epochs: usize,
}

impl Default for PredictorTrainConfig {
    fn default() -> Self {
        Self {
            // Every 8th window (0.27 s apart at 30 Hz): at 4, fold T01 took 304 s for 20 epochs
            // on this machine (BENCHMARKS.md, the MP-conditioned predictor).
            base: TrainConfig { stride: 8, ..TrainConfig::default() },
            noise_sigma: 0.0003,
            curriculum: true,
            stage_epochs: 2,
        }
    }
}

/// One epoch: losses (standardised MSE) and the validation horizon's position RMSE.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PredictorEpoch {
    pub epoch: usize,
    /// Which trials trained: "novice", "intermediate", "expert" or "all".
    pub stage: String,
    pub train_loss: f64,
    pub validation_loss: f64,
    pub validation_position_rmse_mm: f64,
}

/// `(trial, end frame)` of every `stride`-th window with a full horizon after it.
pub fn prediction_windows(trials: &[PredictionTrial], cfg: &PredictorConfig, stride: usize) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    for (t, trial) in trials.iter().enumerate() {
        let n = trial.poses.len();
        if n >= cfg.window + cfg.horizon {
            out.extend((cfg.window - 1..n - cfg.horizon).step_by(stride.max(1)).map(|end| (t, end)));
        }
    }
    out
}

fn window_of<'a>(trial: &'a PredictionTrial, cfg: &PredictorConfig, end: usize) -> WindowInput<'a> {
    let range = end + 1 - cfg.window..=end;
    WindowInput {
        poses: &trial.poses[range.clone()],
        mp: if cfg.use_mp { trial.mp.as_ref().map(|m| &m[range]) } else { None },
    }
}

/// Standard deviation of every raw target over `index` (1 where it does not vary).
fn fit_target_std(trials: &[PredictionTrial], cfg: &PredictorConfig, index: &[(usize, usize)]) -> Vec<f32> {
    let m = cfg.outputs();
    let (mut sq, mut row) = (vec![0f64; m], vec![0f32; m]);
    for &(t, end) in index {
        let p = &trials[t].poses;
        Predictor::raw_targets(&p[end], &p[end + 1..=end + cfg.horizon], &mut row);
        for (s, v) in sq.iter_mut().zip(&row) {
            *s += (*v as f64).powi(2);
        }
    }
    let n = index.len().max(1) as f64;
    sq.iter().map(|s| if *s / n > 1e-18 { (s / n).sqrt() as f32 } else { 1.0 }).collect()
}

/// A standard normal draw (Box–Muller) from `rng`.
fn normal(rng: &mut ChaCha8Rng) -> f32 {
    let (u, v): (f64, f64) = (rng.random_range(f64::EPSILON..1.0), rng.random());
    ((-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()) as f32
}

/// A random walk per feature over a window: `window × FEATURES` values.
fn random_walk(window: usize, sigma: f64, rng: &mut ChaCha8Rng) -> Vec<f32> {
    let mut out = vec![0f32; window * FEATURES];
    for k in 0..window {
        for i in 0..FEATURES {
            let prev = if k == 0 { 0.0 } else { out[(k - 1) * FEATURES + i] };
            out[k * FEATURES + i] = prev + sigma as f32 * normal(rng);
        }
    }
    out
}

/// Inputs `(B, W, inputs)` and standardised targets `(B, outputs)` of `index`'s windows.
fn batch(
    model: &Predictor,
    trials: &[PredictionTrial],
    index: &[(usize, usize)],
    mut noise: Option<(&mut ChaCha8Rng, f64)>,
) -> Result<(Tensor, Tensor)> {
    let cfg = &model.cfg;
    let (row_in, row_out) = (cfg.window * cfg.inputs(), cfg.outputs());
    let mut x = vec![0f32; index.len() * row_in];
    let mut y = vec![0f32; index.len() * row_out];
    for (i, &(t, end)) in index.iter().enumerate() {
        let trial = &trials[t];
        let walk = noise.as_mut().map(|(rng, sigma)| random_walk(cfg.window, *sigma, rng));
        model.encode_window_with_noise(
            &window_of(trial, cfg, end),
            walk.as_deref(),
            &mut x[i * row_in..(i + 1) * row_in],
        )?;
        let out = &mut y[i * row_out..(i + 1) * row_out];
        Predictor::raw_targets(&trial.poses[end], &trial.poses[end + 1..=end + cfg.horizon], out);
        for (v, s) in out.iter_mut().zip(&model.target_std) {
            *v /= s;
        }
    }
    Ok((
        Tensor::from_vec(x, (index.len(), cfg.window, cfg.inputs()), &Device::Cpu)?,
        Tensor::from_vec(y, (index.len(), row_out), &Device::Cpu)?,
    ))
}

/// Mean standardised MSE of `index`'s windows, and the position RMSE over every predicted
/// frame and arm, millimetres.
pub fn validate_predictor(
    model: &Predictor,
    trials: &[PredictionTrial],
    index: &[(usize, usize)],
) -> Result<(f64, f64)> {
    let (mut loss, mut sq, mut n, mut points) = (0.0, 0.0, 0usize, 0usize);
    for chunk in index.chunks(256) {
        let (x, y) = batch(model, trials, chunk, None)?;
        let out = model.forward(&x, &mut Mode { dropout: 0.0, rng: None })?;
        loss += (&out - &y)?.sqr()?.mean_all()?.to_scalar::<f32>()? as f64 * chunk.len() as f64;
        let out: Vec<Vec<f32>> = out.to_vec2()?;
        for (row, &(t, end)) in out.iter().zip(chunk) {
            let p = &trials[t].poses;
            for (i, f) in model.poses_from_outputs(&p[end], row).iter().enumerate() {
                for a in 0..ARM_COUNT {
                    sq += (f[a].position_m - p[end + 1 + i][a].position_m).norm_squared();
                    points += 1;
                }
            }
        }
        n += chunk.len();
    }
    Ok((loss / n.max(1) as f64, (sq / points.max(1) as f64).sqrt() * 1e3))
}

/// The curriculum's stage at `epoch` (1-based) and the training windows it uses.
fn stage(
    epoch: usize,
    tc: &PredictorTrainConfig,
    trials: &[PredictionTrial],
    all: &[(usize, usize)],
) -> (&'static str, Vec<(usize, usize)>) {
    const STAGES: [(&str, Skill); 3] =
        [("novice", Skill::Novice), ("intermediate", Skill::Intermediate), ("expert", Skill::Expert)];
    if tc.curriculum {
        let staged: Vec<(&str, Vec<(usize, usize)>)> = STAGES
            .iter()
            .map(|(name, skill)| {
                (*name, all.iter().copied().filter(|(t, _)| trials[*t].skill == Some(*skill)).collect())
            })
            .filter(|(_, w): &(&str, Vec<_>)| !w.is_empty())
            .collect();
        if let Some((name, w)) = staged.get((epoch - 1) / tc.stage_epochs.max(1)) {
            return (name, w.clone());
        }
    }
    ("all", all.to_vec())
}

/// Trains a predictor on `train`, stopping early on `validation` (module docs).
pub fn train_predictor(
    train: &[PredictionTrial],
    validation: &[PredictionTrial],
    cfg: &PredictorConfig,
    tc: &PredictorTrainConfig,
    progress: &mut dyn FnMut(&Progress),
) -> Result<(Predictor, Vec<PredictorEpoch>)> {
    let all = prediction_windows(train, cfg, tc.base.stride);
    let val_index = prediction_windows(validation, cfg, tc.base.stride);
    if all.is_empty() || val_index.is_empty() {
        return Err(LearnedError::Data(format!(
            "no windows of {} + {} frames to train ({}) or validate ({}) on",
            cfg.window,
            cfg.horizon,
            all.len(),
            val_index.len()
        )));
    }
    if cfg.use_mp && train.iter().chain(validation).any(|t| t.mp.is_none()) {
        return Err(LearnedError::Data(
            "the labelled predictor needs MP labels on every trial (or use_mp = false)".into(),
        ));
    }
    let model = new_model(train, cfg, tc, &all)?;
    let mut opt = AdamW::new(
        model.params().vars(),
        ParamsAdamW { lr: tc.base.learning_rate, weight_decay: tc.base.weight_decay, ..Default::default() },
    )?;
    let mut rngs = Rngs::new(tc.base.seed);
    let (mut history, mut best) = (Vec::new(), BestWeights::default());
    for epoch in 1..=tc.base.max_epochs {
        let (stage_name, mut index) = stage(epoch, tc, train, &all);
        index.shuffle(&mut rngs.order);
        let train_loss = run_epoch(&model, &mut opt, train, &index, (epoch, tc), &mut rngs, progress)?;
        let (validation_loss, rmse_mm) = validate_predictor(&model, validation, &val_index)?;
        history.push(PredictorEpoch {
            epoch,
            stage: stage_name.into(),
            train_loss,
            validation_loss,
            validation_position_rmse_mm: rmse_mm,
        });
        best.offer(epoch, validation_loss, model.params())?;
        if stage_name == "all" && best.epochs_since(epoch) >= tc.base.patience {
            break;
        }
    }
    best.restore(model.params())?;
    Ok((model, history))
}

/// The random streams of one training run.
struct Rngs {
    order: ChaCha8Rng,
    dropout: ChaCha8Rng,
    noise: ChaCha8Rng,
}

impl Rngs {
    fn new(seed: u64) -> Self {
        Self {
            order: ChaCha8Rng::seed_from_u64(seed ^ 0x0bad_cafe),
            dropout: ChaCha8Rng::seed_from_u64(seed ^ 0xd50_0007),
            noise: ChaCha8Rng::seed_from_u64(seed ^ 0x0015_e0a1),
        }
    }
}

/// A fresh model: input normalisation and target scale from the training windows.
fn new_model(
    train: &[PredictionTrial],
    cfg: &PredictorConfig,
    tc: &PredictorTrainConfig,
    all: &[(usize, usize)],
) -> Result<Predictor> {
    let features: Vec<_> = train
        .iter()
        .map(|t| {
            let trial = Trial {
                subject: t.subject.clone(),
                trial: t.trial,
                kinematics: teleop_data::compass::KinematicsTrial {
                    name: t.name.clone(),
                    rate_hz: t.rate_hz,
                    frames: t.poses.clone(),
                },
                labels: None,
                outcomes: None,
                skill: t.skill,
                send_times_s: None,
            };
            trial_features(&trial)
        })
        .collect();
    let norm = Normalizer::fit(&features.iter().collect::<Vec<_>>());
    let rate = train.first().map_or(30.0, |t| t.rate_hz);
    Predictor::new(cfg.clone(), norm, fit_target_std(train, cfg, all), rate, tc.base.seed)
}

/// One epoch over `index`; returns the mean training loss.
fn run_epoch(
    model: &Predictor,
    opt: &mut AdamW,
    train: &[PredictionTrial],
    index: &[(usize, usize)],
    (epoch, tc): (usize, &PredictorTrainConfig),
    rngs: &mut Rngs,
    progress: &mut dyn FnMut(&Progress),
) -> Result<f64> {
    let batches = index.len().div_ceil(tc.base.batch.max(1));
    let mut sum = 0.0;
    for (bi, chunk) in index.chunks(tc.base.batch.max(1)).enumerate() {
        let noise = (tc.noise_sigma > 0.0).then_some((&mut rngs.noise, tc.noise_sigma));
        let (x, y) = batch(model, train, chunk, noise)?;
        let mut mode = Mode { dropout: model.cfg.dropout, rng: Some(&mut rngs.dropout) };
        let loss = (model.forward(&x, &mut mode)? - &y)?.sqr()?.mean_all()?;
        opt.backward_step(&loss)?;
        sum += loss.to_scalar::<f32>()? as f64;
        progress(&Progress {
            epoch,
            max_epochs: tc.base.max_epochs,
            batch: bi + 1,
            batches,
            train_loss: sum / (bi + 1) as f64,
        });
    }
    Ok(sum / batches.max(1) as f64)
}

/// The open-loop baseline on the same windows: each arm's last velocity (backward difference
/// over the window's last frame) held for the whole horizon; position RMSE, millimetres.
pub fn constant_velocity_rmse_mm(trials: &[PredictionTrial], cfg: &PredictorConfig, index: &[(usize, usize)]) -> f64 {
    let (mut sq, mut points) = (0.0, 0usize);
    for &(t, end) in index {
        let p = &trials[t].poses;
        for (a, last) in p[end].iter().enumerate() {
            let v = last.position_m - p[end - 1][a].position_m;
            for i in 1..=cfg.horizon {
                let guess = last.position_m + v * i as f64;
                sq += (guess - p[end + i][a].position_m).norm_squared();
                points += 1;
            }
        }
    }
    (sq / points.max(1) as f64).sqrt() * 1e3
}
