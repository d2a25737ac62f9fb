//! The MP-conditioned short-term predictor: a small Transformer encoder over both arms' K11
//! features in a window of `window` frames (1 s at the kinematic frame rate), with the MP of
//! each arm per frame as a one-hot input, that predicts the next `horizon` frames (1 s) of
//! both arms' poses and grippers.
//!
//! ```text
//! (B, W, 22 + 14) ─ embed ─> (B, W, d) + position ─ [pre-norm encoder layer] × L ─ norm ─ last frame
//!   ─> head ─> (B, H, 2 arms, 7): Δp (m), rotation vector of q_{t+i}·q_t⁻¹ (rad), Δg (rad),
//!      each relative to the window's last frame, standardised by the training targets' spread
//! ```
//!
//! The unlabelled variant (`use_mp = false`, `transformer_no_mp`) has no MP input. Features
//! come from the window alone (`windows::window_features`): the last frame's velocity is a
//! backward difference, so no future frame leaks into the input.

use std::path::Path;

use candle_core::{Device, Tensor};
use nalgebra::{UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use teleop_protocol::pose::ArmPose;
use teleop_protocol::task::MotionPrimitive;
use teleop_protocol::wire::ARM_COUNT;

use crate::encoder::{EncoderLayer, LayerNorm, Linear, Mode};
use crate::model_file::{self, model_error};
use crate::seeded::{Init, Params};
use crate::windows::{class_of, vocabulary, window_features, Normalizer, CLASSES, FEATURES};
use crate::{LearnedError, Result};

/// Outputs per predicted frame and arm: Δp x y z, rotation vector x y z, Δg.
pub const OUTPUTS_PER_ARM: usize = 7;

/// The predictor's shape and regularisation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PredictorConfig {
    /// Observed frames (30 = 1 s at 30 Hz).
    pub window: usize,
    /// Predicted frames.
    pub horizon: usize,
    pub d_model: usize,
    pub heads: usize,
    pub layers: usize,
    pub ffn: usize,
    pub dropout: f64,
    /// The MP of each arm per frame is an input (false: `transformer_no_mp`).
    pub use_mp: bool,
}

impl Default for PredictorConfig {
    fn default() -> Self {
        Self { window: 30, horizon: 30, d_model: 32, heads: 2, layers: 2, ffn: 64, dropout: 0.1, use_mp: true }
    }
}

impl PredictorConfig {
    /// Inputs per frame: K11 of both arms, and each arm's MP one-hot when `use_mp`.
    pub fn inputs(&self) -> usize {
        FEATURES + if self.use_mp { ARM_COUNT * CLASSES } else { 0 }
    }

    /// Outputs of one window: `horizon × ARM_COUNT × OUTPUTS_PER_ARM`.
    pub fn outputs(&self) -> usize {
        self.horizon * ARM_COUNT * OUTPUTS_PER_ARM
    }
}

/// The network (module docs).
struct Net {
    embed: Linear,
    position: Tensor,
    layers: Vec<EncoderLayer>,
    norm: LayerNorm,
    head: Linear,
}

impl Net {
    fn new(p: &mut Params, cfg: &PredictorConfig) -> Result<Self> {
        if cfg.window < 2 || cfg.horizon == 0 || cfg.heads == 0 || !cfg.d_model.is_multiple_of(cfg.heads) {
            return Err(LearnedError::Data(format!(
                "predictor: window ≥ 2, horizon and heads ≥ 1, d_model a multiple of heads: {cfg:?}"
            )));
        }
        let d = cfg.d_model;
        Ok(Self {
            embed: Linear::new(p, "embed", cfg.inputs(), d)?,
            position: p.get("position", &[cfg.window, d], Init::Uniform { bound: 0.1 })?,
            layers: (0..cfg.layers)
                .map(|l| EncoderLayer::new(p, &format!("layer{l}"), d, cfg.heads, cfg.ffn))
                .collect::<Result<_>>()?,
            norm: LayerNorm::new(p, "norm", d)?,
            head: Linear::new(p, "head", d, cfg.outputs())?,
        })
    }

    /// `(B, W, inputs)` → `(B, outputs)` standardised targets.
    fn forward(&self, x: &Tensor, mode: &mut Mode) -> Result<Tensor> {
        let (_, t, _) = x.dims3()?;
        let mut h = mode.drop(&self.embed.forward(x)?.broadcast_add(&self.position)?)?;
        for layer in &self.layers {
            h = layer.forward(&h, mode)?;
        }
        let last = self.norm.forward(&h)?.narrow(1, t - 1, 1)?.squeeze(1)?;
        self.head.forward(&last)
    }
}

/// A predictor: configuration, input normalisation, target scale and weights.
pub struct Predictor {
    pub cfg: PredictorConfig,
    pub norm: Normalizer,
    /// Standard deviation of each output over the training targets.
    pub target_std: Vec<f32>,
    /// The training data's frame rate, Hz.
    pub frame_rate_hz: f64,
    params: Params,
    net: Net,
}

/// What a saved predictor says about itself (`<name>.json` beside `<name>.safetensors`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PredictorHeader {
    pub model: String,
    pub config: PredictorConfig,
    pub features: usize,
    pub vocabulary: Vec<String>,
    pub frame_rate_hz: f64,
    /// Everything else the trainer records (data set, seed, fold, revision, metrics).
    #[serde(default)]
    pub training: serde_json::Value,
}

/// The `model` of a predictor's header.
pub const PREDICTOR_NAME: &str = "teleop-mp-predictor";

/// One window's input: both arms' poses per frame, oldest first, and (for the labelled
/// variant) each arm's MP per frame.
pub struct WindowInput<'a> {
    pub poses: &'a [[ArmPose; ARM_COUNT]],
    pub mp: Option<&'a [[MotionPrimitive; ARM_COUNT]]>,
}

impl Predictor {
    /// A fresh predictor with weights drawn from `seed`.
    pub fn new(
        cfg: PredictorConfig,
        norm: Normalizer,
        target_std: Vec<f32>,
        frame_rate_hz: f64,
        seed: u64,
    ) -> Result<Self> {
        if target_std.len() != cfg.outputs() {
            return Err(LearnedError::Data(format!(
                "{} target scales for {} outputs",
                target_std.len(),
                cfg.outputs()
            )));
        }
        let mut params = Params::new(seed);
        let net = Net::new(&mut params, &cfg)?;
        Ok(Self { cfg, norm, target_std, frame_rate_hz, params, net })
    }

    pub fn params(&self) -> &Params {
        &self.params
    }

    /// Standardised targets `(B, outputs)` of standardised inputs `(B, W, inputs)`.
    pub fn forward(&self, x: &Tensor, mode: &mut Mode) -> Result<Tensor> {
        self.net.forward(x, mode)
    }

    /// One window's standardised input row (`window × inputs` values) into `out`; returns how
    /// many feature values were clamped or replaced.
    pub fn encode_window(&self, w: &WindowInput, out: &mut [f32]) -> Result<usize> {
        self.encode_window_with_noise(w, None, out)
    }

    /// [`Predictor::encode_window`] with `noise` (`window × FEATURES` values, training only)
    /// added to the raw K11 features before standardisation.
    pub fn encode_window_with_noise(&self, w: &WindowInput, noise: Option<&[f32]>, out: &mut [f32]) -> Result<usize> {
        let (n, inputs) = (self.cfg.window, self.cfg.inputs());
        if w.poses.len() != n || out.len() != n * inputs || w.mp.is_some_and(|m| m.len() != n) {
            return Err(LearnedError::Data(format!("a predictor window is {n} frames")));
        }
        let mut fixed = 0;
        for (k, f) in window_features(w.poses, self.frame_rate_hz, &self.norm).iter().enumerate() {
            let row = &mut out[k * inputs..(k + 1) * inputs];
            let mut f = *f;
            if let Some(noise) = noise {
                for (v, e) in f.iter_mut().zip(&noise[k * FEATURES..(k + 1) * FEATURES]) {
                    *v += e;
                }
            }
            fixed += self.norm.apply(&f, &mut row[..FEATURES]);
            if self.cfg.use_mp {
                row[FEATURES..].fill(0.0);
                let mp = w.mp.map_or([MotionPrimitive::Idle; ARM_COUNT], |m| m[k]);
                for (a, m) in mp.iter().enumerate() {
                    row[FEATURES + a * CLASSES + class_of(*m) as usize] = 1.0;
                }
            }
        }
        Ok(fixed)
    }

    /// The next `horizon` frames of both arms after the window's last one.
    pub fn predict(&self, w: &WindowInput) -> Result<Vec<[ArmPose; ARM_COUNT]>> {
        let mut x = vec![0f32; self.cfg.window * self.cfg.inputs()];
        self.encode_window(w, &mut x)?;
        let x = Tensor::from_vec(x, (1, self.cfg.window, self.cfg.inputs()), &Device::Cpu)?;
        let y: Vec<f32> = self.forward(&x, &mut Mode { dropout: 0.0, rng: None })?.flatten_all()?.to_vec1()?;
        let last = w.poses[self.cfg.window - 1];
        Ok(self.poses_from_outputs(&last, &y))
    }

    /// Standardised outputs of one window → absolute poses after `last`.
    pub fn poses_from_outputs(&self, last: &[ArmPose; ARM_COUNT], y: &[f32]) -> Vec<[ArmPose; ARM_COUNT]> {
        (0..self.cfg.horizon)
            .map(|i| {
                std::array::from_fn(|a| {
                    let o = (i * ARM_COUNT + a) * OUTPUTS_PER_ARM;
                    let v = |j: usize| (y[o + j] * self.target_std[o + j]) as f64;
                    let rotation = UnitQuaternion::from_scaled_axis(Vector3::new(v(3), v(4), v(5)));
                    ArmPose {
                        position_m: last[a].position_m + Vector3::new(v(0), v(1), v(2)),
                        orientation: rotation * last[a].orientation,
                        gripper_rad: last[a].gripper_rad + v(6),
                    }
                })
            })
            .collect()
    }

    /// The raw targets of predicting `future` after `last` (inverse of
    /// [`Predictor::poses_from_outputs`], before standardisation).
    pub fn raw_targets(last: &[ArmPose; ARM_COUNT], future: &[[ArmPose; ARM_COUNT]], out: &mut [f32]) {
        for (i, f) in future.iter().enumerate() {
            for a in 0..ARM_COUNT {
                let o = (i * ARM_COUNT + a) * OUTPUTS_PER_ARM;
                let dp = f[a].position_m - last[a].position_m;
                let r = (f[a].orientation * last[a].orientation.inverse()).scaled_axis();
                let vals = [dp.x, dp.y, dp.z, r.x, r.y, r.z, f[a].gripper_rad - last[a].gripper_rad];
                for (j, v) in vals.iter().enumerate() {
                    out[o + j] = *v as f32;
                }
            }
        }
    }

    /// Writes `<stem>.safetensors` (weights, normalisation, target scale) and `<stem>.json`.
    pub fn save(&self, stem: &Path, training: serde_json::Value) -> Result<()> {
        let mut tensors: std::collections::HashMap<String, Tensor> = self.params.tensors().into_iter().collect();
        tensors.insert("target.std".into(), Tensor::from_slice(&self.target_std, self.cfg.outputs(), &Device::Cpu)?);
        let header = PredictorHeader {
            model: PREDICTOR_NAME.into(),
            config: self.cfg.clone(),
            features: FEATURES,
            vocabulary: vocabulary(),
            frame_rate_hz: self.frame_rate_hz,
            training,
        };
        model_file::write_files(stem, tensors, &self.norm, &header)
    }

    /// Reads a predictor [`Predictor::save`] wrote; a missing, corrupt or mismatched file is an
    /// error that names it.
    pub fn load(stem: &Path) -> Result<(Self, PredictorHeader)> {
        let (text, weights, json_path, st_path) = model_file::read_files(stem)?;
        Self::from_bytes(&text, &weights, &json_path, &st_path)
    }

    /// A predictor from its header text and safetensors bytes; the paths name them in errors.
    pub fn from_bytes(text: &str, weights: &[u8], json_path: &Path, st_path: &Path) -> Result<(Self, PredictorHeader)> {
        let header: PredictorHeader =
            serde_json::from_str(text).map_err(|e| model_error(json_path, format!("not a predictor header: {e}")))?;
        model_file::check_identity(json_path, PREDICTOR_NAME, &header.model, header.features, &header.vocabulary)?;
        let mut tensors = model_file::load_tensors(weights, st_path)?;
        let norm = model_file::take_normalizer(&mut tensors, st_path)?;
        let target_std = model_file::take_vec(&mut tensors, "target.std", st_path)?;
        let (cfg, rate) = (header.config.clone(), header.frame_rate_hz);
        let expected = Predictor::new(cfg.clone(), norm.clone(), target_std.clone(), rate, 0)
            .map_err(|e| model_error(st_path, e.to_string()))?;
        let mut params = model_file::params_from(tensors, &expected.params, st_path)?;
        let net = Net::new(&mut params, &cfg).map_err(|e| model_error(st_path, e.to_string()))?;
        Ok((Self { cfg, norm, target_std, frame_rate_hz: rate, params, net }, header))
    }
}
