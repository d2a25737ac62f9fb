//! What every saved model shares: the identity check of its header (model name, feature
//! count, MP vocabulary), its safetensors with the input normalisation, and errors that name
//! the file. A missing, corrupt or mismatched file is an error at load, never a panic.

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::{Device, Tensor};

use crate::seeded::Params;
use crate::windows::{vocabulary, Normalizer, FEATURES};
use crate::{LearnedError, Result};

pub fn model_error(path: &Path, message: String) -> LearnedError {
    LearnedError::Model { path: path.display().to_string(), message }
}

/// Refuses a header whose model, feature count or MP vocabulary is not this build's.
pub fn check_identity(json_path: &Path, expected: &str, model: &str, features: usize, vocab: &[String]) -> Result<()> {
    if model == expected && features == FEATURES && vocab == vocabulary().as_slice() {
        return Ok(());
    }
    Err(model_error(
        json_path,
        format!(
            "model `{model}` with {features} features and MPs {vocab:?}; this build reads `{expected}` with {FEATURES} and {:?}",
            vocabulary()
        ),
    ))
}

/// The tensors of a safetensors buffer.
pub fn load_tensors(weights: &[u8], st_path: &Path) -> Result<BTreeMap<String, Tensor>> {
    Ok(candle_core::safetensors::load_buffer(weights, &Device::Cpu)
        .map_err(|e| model_error(st_path, e.to_string()))?
        .into_iter()
        .collect())
}

/// Removes and returns the 1-D tensor `name`.
pub fn take_vec(tensors: &mut BTreeMap<String, Tensor>, name: &str, st_path: &Path) -> Result<Vec<f32>> {
    let t = tensors.remove(name).ok_or_else(|| model_error(st_path, format!("no `{name}`")))?;
    t.to_vec1().map_err(|e| model_error(st_path, format!("`{name}`: {e}")))
}

/// Removes and returns the input normalisation (`norm.mean`, `norm.std`).
pub fn take_normalizer(tensors: &mut BTreeMap<String, Tensor>, st_path: &Path) -> Result<Normalizer> {
    let mut features = |name: &str| -> Result<[f32; FEATURES]> {
        take_vec(tensors, name, st_path)?
            .try_into()
            .map_err(|_| model_error(st_path, format!("`{name}` is not {FEATURES} values")))
    };
    Ok(Normalizer { mean: features("norm.mean")?, std: features("norm.std")? })
}

/// The normalisation as saved beside the weights.
pub fn normalizer_tensors(norm: &Normalizer) -> Result<[(String, Tensor); 2]> {
    Ok([
        ("norm.mean".into(), Tensor::from_slice(&norm.mean, FEATURES, &Device::Cpu)?),
        ("norm.std".into(), Tensor::from_slice(&norm.std, FEATURES, &Device::Cpu)?),
    ])
}

/// The parameters `tensors` hold, refused if one that `expected` names is missing.
pub fn params_from(tensors: BTreeMap<String, Tensor>, expected: &Params, st_path: &Path) -> Result<Params> {
    if let Some(missing) = expected.tensors().keys().find(|k| !tensors.contains_key(*k)) {
        return Err(model_error(st_path, format!("no tensor `{missing}`")));
    }
    Params::from_tensors(tensors)
}

/// Reads `<stem>.json` and `<stem>.safetensors`: (header text, weights, json path, st path).
pub fn read_files(stem: &Path) -> Result<(String, Vec<u8>, std::path::PathBuf, std::path::PathBuf)> {
    let json_path = stem.with_extension("json");
    let st_path = stem.with_extension("safetensors");
    let text = std::fs::read_to_string(&json_path).map_err(|e| model_error(&json_path, e.to_string()))?;
    let weights = std::fs::read(&st_path).map_err(|e| model_error(&st_path, e.to_string()))?;
    Ok((text, weights, json_path, st_path))
}

/// Writes `<stem>.safetensors` (`tensors` and the normalisation) and `<stem>.json` (`header`).
pub fn write_files(
    stem: &Path,
    mut tensors: std::collections::HashMap<String, Tensor>,
    norm: &Normalizer,
    header: &impl serde::Serialize,
) -> Result<()> {
    tensors.extend(normalizer_tensors(norm)?);
    candle_core::safetensors::save(&tensors, stem.with_extension("safetensors"))?;
    let json = serde_json::to_string_pretty(header).map_err(|e| LearnedError::Data(e.to_string()))?;
    let path = stem.with_extension("json");
    std::fs::write(&path, json).map_err(|e| model_error(&path, e.to_string()))
}
