//! Conditional neural movement primitives (Seker et al. 2019, the paper's [45]), one per MP,
//! in the channels of `patient_primitives::shape`.
//!
//! **Model.** An observation is a phase and the channels there, `(t, c(t))`. The encoder (an
//! MLP, [`CnmpConfig::hidden`] wide) maps each observation to a latent vector; the latents of
//! a set of observations are averaged, so any number of them conditions the model; the query
//! decoder maps the mean latent and a query phase to a Gaussian over the channels there (mean
//! and standard deviation, softplus). Channels are standardised by the training frames' mean
//! and deviation. The phase enters both networks as Fourier features ([`phase_features`]:
//! `t`, `sin kπt`, `cos kπt` for k = 1…4), so that a few thousand steps on two cores learn a
//! smooth shape that a raw phase input needs far more steps for.
//!
//! **Training** maximises the likelihood (NLL loss, AdamW) of random query frames of random
//! demonstrations given observations of the same demonstration: always its first and last
//! frame (the start and the goal, as the planner conditions it: "we use the DMP target poses
//! to condition the generated trajectory") and up to [`CnmpConfig::max_extra_observations`]
//! random others. Every random draw (initial weights, demonstrations, frames) comes from a
//! ChaCha8 stream of [`CnmpConfig::seed`], so the same data, seed and revision give the same
//! weights.
//!
//! **Generation** conditions on the start's and the goal's channels and returns the decoded
//! mean at every frame's phase.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::{Device, Tensor, D};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use teleop_protocol::pose::ArmPose;
use teleop_protocol::task::MotionPrimitive;

use patient_primitives::shape::{Channels, ModelKind, PathModel, References, ShapeData, ShapeFrame, CHANNELS};

use crate::encoder::Linear;
use crate::model_file::{load_tensors, model_error};
use crate::seeded::Params;
use crate::{LearnedError, Result};

/// Fourier harmonics of the phase input.
const HARMONICS: usize = 4;
/// Numbers per phase input.
const PHASE_FEATURES: usize = 1 + 2 * HARMONICS;

/// The phase as the networks see it (module docs).
pub fn phase_features(t: f64) -> [f32; PHASE_FEATURES] {
    let mut out = [0f32; PHASE_FEATURES];
    out[0] = t as f32;
    for k in 1..=HARMONICS {
        let a = std::f64::consts::PI * k as f64 * t;
        out[2 * k - 1] = a.sin() as f32;
        out[2 * k] = a.cos() as f32;
    }
    out
}

/// The format a CNMP set's header names.
pub const CNMP_FORMAT: &str = "teleop-cnmp/1";

/// A CNMP's size and training (module docs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CnmpConfig {
    pub hidden: usize,
    pub latent: usize,
    /// Random observations beside the first and last frame, at most.
    pub max_extra_observations: usize,
    /// Query frames per demonstration per step.
    pub queries: usize,
    /// Demonstrations per step.
    pub batch: usize,
    pub steps: usize,
    pub learning_rate: f64,
    pub seed: u64,
}

impl Default for CnmpConfig {
    fn default() -> Self {
        Self {
            hidden: 64,
            latent: 48,
            max_extra_observations: 3,
            queries: 16,
            batch: 32,
            steps: 3000,
            learning_rate: 2e-3,
            seed: 1,
        }
    }
}

/// One MP's CNMP: what its set file says of it ([`CnmpEntry`]) and its network.
pub struct Cnmp {
    pub mp: MotionPrimitive,
    pub entry: CnmpEntry,
    params: Params,
    layers: Layers,
}

struct Layers {
    encoder: [Linear; 3],
    decoder: [Linear; 3],
}

impl Layers {
    fn new(p: &mut Params, cfg: &CnmpConfig) -> Result<Self> {
        let (h, l) = (cfg.hidden, cfg.latent);
        Ok(Self {
            encoder: [
                Linear::new(p, "enc0", CHANNELS + PHASE_FEATURES, h)?,
                Linear::new(p, "enc1", h, h)?,
                Linear::new(p, "enc2", h, l)?,
            ],
            decoder: [
                Linear::new(p, "dec0", l + PHASE_FEATURES, h)?,
                Linear::new(p, "dec1", h, h)?,
                Linear::new(p, "dec2", h, 2 * CHANNELS)?,
            ],
        })
    }

    /// Observations `(B, n, PHASE_FEATURES + CHANNELS)` and query phases `(B, m,
    /// PHASE_FEATURES)` to the standardised
    /// mean and standard deviation `(B, m, CHANNELS)` each.
    fn forward(&self, obs: &Tensor, query: &Tensor) -> Result<(Tensor, Tensor)> {
        let [e0, e1, e2] = &self.encoder;
        let latent = e2.forward(&e1.forward(&e0.forward(obs)?.relu()?)?.relu()?)?.mean_keepdim(1)?;
        let m = query.dim(1)?;
        let latent = latent.broadcast_as((query.dim(0)?, m, latent.dim(2)?))?;
        let x = Tensor::cat(&[&latent, query], 2)?;
        let [d0, d1, d2] = &self.decoder;
        let out = d2.forward(&d1.forward(&d0.forward(&x)?.relu()?)?.relu()?)?;
        let mean = out.narrow(D::Minus1, 0, CHANNELS)?;
        let raw = out.narrow(D::Minus1, CHANNELS, CHANNELS)?;
        // softplus, floored: σ ≥ 0.01 standard deviations.
        let std = ((raw.exp()? + 1.0)?.log()? + 0.01)?;
        Ok((mean, std))
    }
}

/// Gaussian negative log-likelihood (up to a constant), averaged.
fn nll(mean: &Tensor, std: &Tensor, target: &Tensor) -> Result<Tensor> {
    let z = ((target - mean)? / std)?;
    Ok(((z.sqr()? * 0.5)? + std.log()?)?.mean_all()?)
}

impl Cnmp {
    fn standardise(&self, c: &Channels) -> [f32; CHANNELS] {
        std::array::from_fn(|i| ((c[i] - self.entry.channel_mean[i]) / self.entry.channel_std[i]) as f32)
    }

    /// The decoded mean channels at `frames` phases, conditioned on `observations`.
    pub fn generate(&self, observations: &[(f64, Channels)], frames: usize) -> Result<Vec<Channels>> {
        let frames = frames.max(2);
        let mut obs = Vec::with_capacity(observations.len() * (CHANNELS + PHASE_FEATURES));
        for (t, c) in observations {
            obs.extend(phase_features(*t));
            obs.extend(self.standardise(c));
        }
        let obs = Tensor::from_vec(obs, (1, observations.len(), CHANNELS + PHASE_FEATURES), &Device::Cpu)?;
        let q: Vec<f32> = (0..frames).flat_map(|k| phase_features(ShapeData::phase(k, frames))).collect();
        let query = Tensor::from_vec(q, (1, frames, PHASE_FEATURES), &Device::Cpu)?;
        let (mean, _) = self.layers.forward(&obs, &query)?;
        let rows: Vec<Vec<f32>> = mean.squeeze(0)?.to_vec2()?;
        Ok(rows
            .iter()
            .map(|r| std::array::from_fn(|i| r[i] as f64 * self.entry.channel_std[i] + self.entry.channel_mean[i]))
            .collect())
    }
}

impl PathModel for Cnmp {
    fn kind(&self) -> ModelKind {
        ModelKind::Cnmp
    }

    /// Conditioned on the start and the goal; a failed inference returns the straight line
    /// (the planner's executor then runs that) and is not expected: the shapes are fixed.
    fn path(&self, start: &ArmPose, goal: &ArmPose, frames: usize) -> Vec<ArmPose> {
        let (frame, a, z) = ShapeFrame::with_endpoints(start, goal, &self.entry.refs);
        match self.generate(&[(0.0, a), (1.0, z)], frames) {
            Ok(c) => c.iter().map(|c| frame.pose(c)).collect(),
            Err(_) => (0..frames.max(2)).map(|k| start.interpolate(goal, ShapeData::phase(k, frames.max(2)))).collect(),
        }
    }
}

/// Trains one MP's CNMP on `data` (module docs); `progress(step, loss)` every hundred steps.
pub fn train_cnmp(
    mp: MotionPrimitive,
    data: &ShapeData,
    cfg: &CnmpConfig,
    progress: &mut dyn FnMut(usize, f64),
) -> Result<Cnmp> {
    let frames = data.frames;
    if data.demos.is_empty() || frames < 2 {
        return Err(LearnedError::Data(format!("{}: no demonstrations to train a CNMP on", mp.label())));
    }
    let all: Vec<&Channels> = data.demos.iter().flatten().collect();
    let n = all.len() as f64;
    let channel_mean: Channels = std::array::from_fn(|i| all.iter().map(|c| c[i]).sum::<f64>() / n);
    let channel_std: Channels = std::array::from_fn(|i| {
        let var = all.iter().map(|c| (c[i] - channel_mean[i]).powi(2)).sum::<f64>() / n;
        var.sqrt().max(1e-4)
    });
    let mut params = Params::new(cfg.seed);
    let layers = Layers::new(&mut params, cfg)?;
    let entry = CnmpEntry {
        mp: mp.label().to_string(),
        cfg: cfg.clone(),
        duration_s: data.duration_s,
        refs: data.refs,
        channel_mean,
        channel_std,
        demonstrations: data.demos.len(),
        loss_curve: Vec::new(),
    };
    let mut model = Cnmp { mp, entry, params, layers };
    let mut opt = AdamW::new(
        model.params.vars(),
        ParamsAdamW { lr: cfg.learning_rate, weight_decay: 0.0, ..Default::default() },
    )?;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0xc4e9_0001);
    let mut sum = 0.0;
    for step in 1..=cfg.steps {
        let (obs, query, target) = batch(&model, data, &mut rng)?;
        let (mean, std) = model.layers.forward(&obs, &query)?;
        let loss = nll(&mean, &std, &target)?;
        opt.backward_step(&loss)?;
        sum += loss.to_scalar::<f32>()? as f64;
        if step % 100 == 0 {
            model.entry.loss_curve.push(sum / 100.0);
            progress(step, sum / 100.0);
            sum = 0.0;
        }
    }
    Ok(model)
}

/// One training batch: observations, query phases and targets (module docs).
fn batch(model: &Cnmp, data: &ShapeData, rng: &mut ChaCha8Rng) -> Result<(Tensor, Tensor, Tensor)> {
    let cfg = &model.entry.cfg;
    let f = data.frames;
    let extra = rng.random_range(0..=cfg.max_extra_observations);
    let n_obs = 2 + extra;
    let (b, m) = (cfg.batch, cfg.queries);
    let mut obs = Vec::with_capacity(b * n_obs * (CHANNELS + PHASE_FEATURES));
    let mut query = Vec::with_capacity(b * m * PHASE_FEATURES);
    let mut target = Vec::with_capacity(b * m * CHANNELS);
    for _ in 0..b {
        let demo = &data.demos[rng.random_range(0..data.demos.len())];
        let frames = [0, f - 1].into_iter().chain((0..extra).map(|_| rng.random_range(0..f)));
        for k in frames {
            obs.extend(phase_features(ShapeData::phase(k, f)));
            obs.extend(model.standardise(&demo[k]));
        }
        for _ in 0..m {
            let k = rng.random_range(0..f);
            query.extend(phase_features(ShapeData::phase(k, f)));
            target.extend(model.standardise(&demo[k]));
        }
    }
    Ok((
        Tensor::from_vec(obs, (b, n_obs, CHANNELS + PHASE_FEATURES), &Device::Cpu)?,
        Tensor::from_vec(query, (b, m, PHASE_FEATURES), &Device::Cpu)?,
        Tensor::from_vec(target, (b, m, CHANNELS), &Device::Cpu)?,
    ))
}

/// What a CNMP set's header says of one MP's model (and a [`Cnmp`] keeps): the MP's label,
/// the configuration, the learned duration and references, the channel normalisation, the
/// demonstrations it learned from, its mean training NLL per hundred steps.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CnmpEntry {
    pub mp: String,
    pub cfg: CnmpConfig,
    pub duration_s: f64,
    pub refs: References,
    pub channel_mean: Channels,
    pub channel_std: Channels,
    pub demonstrations: usize,
    pub loss_curve: Vec<f64>,
}

/// A CNMP set's header (`<stem>.json`; the weights are `<stem>.safetensors`, each MP's under
/// the prefix `mp<k>.` in the header's order).
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CnmpHeader {
    pub format: String,
    pub made_from: BTreeMap<String, String>,
    pub models: Vec<CnmpEntry>,
}

/// Writes the CNMPs of `models` as one set.
pub fn save_set(stem: &Path, models: &[&Cnmp], made_from: BTreeMap<String, String>) -> Result<()> {
    let mut tensors: HashMap<String, Tensor> = HashMap::new();
    let mut entries = Vec::new();
    for (k, m) in models.iter().enumerate() {
        for (name, t) in m.params.tensors() {
            tensors.insert(format!("mp{k}.{name}"), t);
        }
        entries.push(m.entry.clone());
    }
    candle_core::safetensors::save(&tensors, stem.with_extension("safetensors"))?;
    let header = CnmpHeader { format: CNMP_FORMAT.into(), made_from, models: entries };
    let json = serde_json::to_string_pretty(&header).map_err(|e| LearnedError::Data(e.to_string()))?;
    let path = stem.with_extension("json");
    std::fs::write(&path, json + "\n").map_err(|e| model_error(&path, e.to_string()))
}

/// A set's CNMPs from its header text and weights; `name` names it in errors.
pub fn load_set(text: &str, weights: &[u8], name: &Path) -> Result<Vec<Cnmp>> {
    let header: CnmpHeader = serde_json::from_str(text).map_err(|e| model_error(name, e.to_string()))?;
    if header.format != CNMP_FORMAT {
        return Err(model_error(name, format!("format `{}`, expected `{CNMP_FORMAT}`", header.format)));
    }
    let mut tensors = load_tensors(weights, name)?;
    let mut out = Vec::new();
    for (k, e) in header.models.into_iter().enumerate() {
        let mp =
            MotionPrimitive::from_label(&e.mp).ok_or_else(|| model_error(name, format!("unknown MP `{}`", e.mp)))?;
        let prefix = format!("mp{k}.");
        let own: BTreeMap<String, Tensor> = tensors
            .keys()
            .filter(|n| n.starts_with(&prefix))
            .cloned()
            .collect::<Vec<_>>()
            .into_iter()
            .filter_map(|n| tensors.remove(&n).map(|t| (n[prefix.len()..].to_string(), t)))
            .collect();
        let finite = e.channel_mean.iter().chain(&e.channel_std).all(|v| v.is_finite())
            && e.channel_std.iter().all(|s| *s > 0.0)
            && e.refs.is_finite();
        if !finite {
            return Err(model_error(name, format!("{}: non-finite or zero normalisation", e.mp)));
        }
        let mut expected = Params::new(0);
        Layers::new(&mut expected, &e.cfg)?;
        let mut params = crate::model_file::params_from(own, &expected, name)?;
        let layers = Layers::new(&mut params, &e.cfg)?;
        out.push(Cnmp { mp, entry: e, params, layers });
    }
    Ok(out)
}

/// Reads `<stem>.json` and `<stem>.safetensors`.
pub fn read_set(stem: &Path) -> Result<Vec<Cnmp>> {
    let (text, weights, json_path, _) = crate::model_file::read_files(stem)?;
    load_set(&text, &weights, &json_path)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{UnitQuaternion, Vector3};
    use patient_primitives::dmp::Demonstration;

    /// SYNTHETIC lifts over `length` along x, peaking 8 mm up.
    fn lifts() -> ShapeData {
        let demos: Vec<Vec<ArmPose>> = (0..8)
            .map(|i| {
                let length = 0.02 + 0.002 * i as f64;
                (0..25)
                    .map(|k| {
                        let s = teleop_protocol::pose::min_jerk(k as f64 / 24.0);
                        ArmPose {
                            position_m: Vector3::new(length * s, 0.0, 0.008 * (std::f64::consts::PI * s).sin()),
                            orientation: UnitQuaternion::identity(),
                            gripper_rad: 0.4,
                        }
                    })
                    .collect()
            })
            .collect();
        let d: Vec<(Demonstration, bool)> =
            demos.iter().map(|p| (Demonstration { poses: p, rate_hz: 30.0 }, true)).collect();
        ShapeData::new(&d).unwrap()
    }

    #[test]
    fn a_small_cnmp_learns_the_lift_and_its_set_file_round_trips() {
        let cfg = CnmpConfig { hidden: 32, latent: 16, steps: 800, batch: 16, ..Default::default() };
        let data = lifts();
        let mut curve = Vec::new();
        let m = train_cnmp(MotionPrimitive::UntouchPegPole, &data, &cfg, &mut |_, l| curve.push(l)).unwrap();
        assert!(curve.last().unwrap() < &(curve[0] - 0.5), "the NLL falls: {curve:?}");
        let start = ArmPose { gripper_rad: 0.4, ..ArmPose::identity() };
        let goal = ArmPose { position_m: Vector3::new(0.0, -0.03, 0.0), ..start };
        let path = m.path(&start, &goal, 25);
        let top = path.iter().map(|p| p.position_m.z).fold(f64::MIN, f64::max);
        assert!((top - 0.0089).abs() < 2e-3, "the lift (8 mm, scaled with the reach): {top}");
        assert!((path[24].position_m - goal.position_m).norm() < 4e-3, "{:?}", path[24].position_m);

        let dir = tempfile::tempdir().unwrap();
        let stem = dir.path().join("cnmp_test");
        save_set(&stem, &[&m], BTreeMap::new()).unwrap();
        let back = read_set(&stem).unwrap();
        assert_eq!(back.len(), 1);
        assert_eq!(back[0].path(&start, &goal, 25), path, "the loaded model generates the same path");
        let again = train_cnmp(MotionPrimitive::UntouchPegPole, &data, &cfg, &mut |_, _| {}).unwrap();
        assert_eq!(again.path(&start, &goal, 25), path, "seeded: the same data and seed give the same model");
    }
}
