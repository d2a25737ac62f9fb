//! The motion-primitive recognizer: a small Transformer encoder in the spirit of MTRSAP over
//! both arms' K11 features in a window of [`RecognizerConfig::window`] frames (1 s at the
//! kinematic frame rate), with one classification head per arm for the MP of the window's
//! last frame.
//!
//! ```text
//! (B, W, 22) ─ embed ─> (B, W, d) + position ─ [pre-norm encoder layer] × L ─ norm ─ last frame
//!   ─> head ─> (B, 2 arms, 7 MPs) logits; softmax gives the MP per arm and its confidence
//! ```
//!
//! Each encoder layer is multi-head self-attention and a ReLU feed-forward block, each with a
//! residual connection and dropout (our seeded [`crate::seeded::dropout`]) in training.

use std::path::Path;

use candle_core::{Tensor, D};
use serde::{Deserialize, Serialize};
use teleop_protocol::task::MotionPrimitive;
use teleop_protocol::wire::ARM_COUNT;

pub use crate::encoder::Mode;
use crate::encoder::{EncoderLayer, LayerNorm, Linear};
use crate::model_file::{self, model_error};
use crate::seeded::{Init, Params};
use crate::windows::{mp_of, vocabulary, Normalizer, CLASSES, FEATURES};
use crate::{LearnedError, Result};

/// The recognizer's shape and regularisation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RecognizerConfig {
    /// Frames in the input window (30 = 1 s at 30 Hz).
    pub window: usize,
    pub d_model: usize,
    pub heads: usize,
    pub layers: usize,
    /// Width of the feed-forward block.
    pub ffn: usize,
    /// Dropout probability in training.
    pub dropout: f64,
}

impl Default for RecognizerConfig {
    fn default() -> Self {
        Self { window: 30, d_model: 32, heads: 2, layers: 1, ffn: 64, dropout: 0.1 }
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
    fn new(p: &mut Params, cfg: &RecognizerConfig) -> Result<Self> {
        if cfg.window == 0 || cfg.heads == 0 || !cfg.d_model.is_multiple_of(cfg.heads) || cfg.layers == 0 {
            return Err(LearnedError::Data(format!(
                "recognizer: window, heads and layers must be ≥ 1 and d_model a multiple of heads: {cfg:?}"
            )));
        }
        let d = cfg.d_model;
        Ok(Self {
            embed: Linear::new(p, "embed", FEATURES, d)?,
            position: p.get("position", &[cfg.window, d], Init::Uniform { bound: 0.1 })?,
            layers: (0..cfg.layers)
                .map(|l| EncoderLayer::new(p, &format!("layer{l}"), d, cfg.heads, cfg.ffn))
                .collect::<Result<_>>()?,
            norm: LayerNorm::new(p, "norm", d)?,
            head: Linear::new(p, "head", d, ARM_COUNT * CLASSES)?,
        })
    }

    /// `(B, W, FEATURES)` standardised features → `(B, ARM_COUNT, CLASSES)` logits.
    fn forward(&self, x: &Tensor, mode: &mut Mode) -> Result<Tensor> {
        let (b, t, _) = x.dims3()?;
        let mut h = self.embed.forward(x)?.broadcast_add(&self.position)?;
        h = mode.drop(&h)?;
        for layer in &self.layers {
            h = layer.forward(&h, mode)?;
        }
        let last = self.norm.forward(&h)?.narrow(1, t - 1, 1)?.squeeze(1)?;
        Ok(self.head.forward(&last)?.reshape((b, ARM_COUNT, CLASSES))?)
    }
}

/// One arm's recognized MP.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Recognized {
    pub mp: MotionPrimitive,
    /// The softmax probability of `mp`.
    pub confidence: f32,
}

/// A recognizer: its configuration, normalisation and weights.
pub struct Recognizer {
    pub cfg: RecognizerConfig,
    pub norm: Normalizer,
    /// The training data's frame rate, Hz, saved in the header.
    pub frame_rate_hz: Option<f64>,
    params: Params,
    net: Net,
}

/// What a saved recognizer says about itself (`<name>.json` beside `<name>.safetensors`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ModelHeader {
    pub model: String,
    pub config: RecognizerConfig,
    pub features: usize,
    pub vocabulary: Vec<String>,
    /// The kinematic frame rate the model was trained at, Hz: live, the window is sampled at
    /// it. (Added to the shipped headers after their training; the weights did not change.)
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frame_rate_hz: Option<f64>,
    /// Everything else the trainer records (data set, seed, fold, revision, metrics).
    #[serde(default)]
    pub training: serde_json::Value,
}

/// The `model` of a recognizer's header.
pub const MODEL_NAME: &str = "teleop-mp-recognizer";

impl Recognizer {
    /// A fresh recognizer with weights drawn from `seed`.
    pub fn new(cfg: RecognizerConfig, norm: Normalizer, seed: u64) -> Result<Self> {
        let mut params = Params::new(seed);
        let net = Net::new(&mut params, &cfg)?;
        Ok(Self { cfg, norm, frame_rate_hz: None, params, net })
    }

    pub fn params(&self) -> &Params {
        &self.params
    }

    /// Logits `(B, ARM_COUNT, CLASSES)` of standardised windows `(B, W, FEATURES)`.
    pub fn logits(&self, x: &Tensor, mode: &mut Mode) -> Result<Tensor> {
        self.net.forward(x, mode)
    }

    /// The MP per arm of each window, with its confidence.
    pub fn recognize(&self, x: &Tensor) -> Result<Vec<[Recognized; ARM_COUNT]>> {
        let probs = candle_nn::ops::softmax(&self.logits(x, &mut Mode { dropout: 0.0, rng: None })?, D::Minus1)?;
        let probs: Vec<Vec<Vec<f32>>> = probs.to_vec3()?;
        Ok(probs
            .iter()
            .map(|arms| {
                std::array::from_fn(|a| {
                    let (class, p) =
                        arms[a]
                            .iter()
                            .enumerate()
                            .fold((0, f32::MIN), |best, (i, p)| if *p > best.1 { (i, *p) } else { best });
                    Recognized { mp: mp_of(class as u32), confidence: p }
                })
            })
            .collect())
    }

    /// Writes `<stem>.safetensors` (weights and normalisation) and `<stem>.json` (header).
    pub fn save(&self, stem: &Path, training: serde_json::Value) -> Result<()> {
        let tensors: std::collections::HashMap<String, Tensor> = self.params.tensors().into_iter().collect();
        let header = ModelHeader {
            model: MODEL_NAME.into(),
            config: self.cfg.clone(),
            features: FEATURES,
            vocabulary: vocabulary(),
            frame_rate_hz: self.frame_rate_hz,
            training,
        };
        model_file::write_files(stem, tensors, &self.norm, &header)
    }

    /// Reads a recognizer [`Recognizer::save`] wrote; a missing, corrupt or mismatched file
    /// (feature count, MP vocabulary, tensor shapes) is an error that names it.
    pub fn load(stem: &Path) -> Result<(Self, ModelHeader)> {
        let (text, weights, json_path, st_path) = model_file::read_files(stem)?;
        Self::from_bytes(&text, &weights, &json_path, &st_path)
    }

    /// A recognizer from its header text and safetensors bytes (a file's, or ones embedded in
    /// the binary); `json_path` and `st_path` name them in errors.
    pub fn from_bytes(
        header_text: &str,
        weights: &[u8],
        json_path: &Path,
        st_path: &Path,
    ) -> Result<(Self, ModelHeader)> {
        let header: ModelHeader = serde_json::from_str(header_text)
            .map_err(|e| model_error(json_path, format!("not a recognizer header: {e}")))?;
        model_file::check_identity(json_path, MODEL_NAME, &header.model, header.features, &header.vocabulary)?;
        let mut tensors = model_file::load_tensors(weights, st_path)?;
        let norm = model_file::take_normalizer(&mut tensors, st_path)?;
        let expected = Recognizer::new(header.config.clone(), norm.clone(), 0)?;
        let mut params = model_file::params_from(tensors, &expected.params, st_path)?;
        let net = Net::new(&mut params, &header.config).map_err(|e| model_error(st_path, e.to_string()))?;
        let frame_rate_hz = header.frame_rate_hz;
        Ok((Self { cfg: header.config.clone(), norm, frame_rate_hz, params, net }, header))
    }
}
