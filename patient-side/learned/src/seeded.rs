//! Parameters with our own seeded initialisation, and seeded dropout.
//!
//! candle's CPU backend draws its random tensors from a generator it does not let us seed, so
//! every random number of a model here comes from a ChaCha8 stream seeded by the caller:
//! initial weights (uniform in ±1/√fan_in, as PyTorch's `Linear`), dropout masks and the
//! batch order ([`crate::train`]). Parameters are kept by name in a `BTreeMap`, so they are
//! created, listed, saved and handed to the optimiser in one fixed order.

use std::collections::BTreeMap;

use candle_core::{DType, Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::Result;

/// How a parameter starts.
#[derive(Clone, Copy, Debug)]
pub enum Init {
    /// Uniform in ±`bound`.
    Uniform { bound: f64 },
    /// Every element `value` (biases, layer-norm gains).
    Constant(f64),
}

/// Named trainable parameters, created from a seeded stream.
pub struct Params {
    rng: ChaCha8Rng,
    vars: BTreeMap<String, Var>,
    device: Device,
}

impl Params {
    pub fn new(seed: u64) -> Self {
        Self { rng: ChaCha8Rng::seed_from_u64(seed), vars: BTreeMap::new(), device: Device::Cpu }
    }

    /// Parameters loaded from named tensors (a saved model); no random draws.
    pub fn from_tensors(tensors: BTreeMap<String, Tensor>) -> Result<Self> {
        let mut vars = BTreeMap::new();
        for (name, t) in tensors {
            vars.insert(name, Var::from_tensor(&t.to_dtype(DType::F32)?)?);
        }
        Ok(Self { rng: ChaCha8Rng::seed_from_u64(0), vars, device: Device::Cpu })
    }

    /// The parameter `name`: the loaded one if present (its shape must be `shape`), else a
    /// new one drawn from `init`.
    pub fn get(&mut self, name: &str, shape: &[usize], init: Init) -> Result<Tensor> {
        if let Some(v) = self.vars.get(name) {
            if v.as_tensor().dims() != shape {
                return Err(crate::LearnedError::Model {
                    path: name.into(),
                    message: format!("has shape {:?}, the model needs {shape:?}", v.as_tensor().dims()),
                });
            }
            return Ok(v.as_tensor().clone());
        }
        let n: usize = shape.iter().product();
        let values: Vec<f32> = match init {
            Init::Uniform { bound } => (0..n).map(|_| self.rng.random_range(-bound..bound) as f32).collect(),
            Init::Constant(c) => vec![c as f32; n],
        };
        let var = Var::from_tensor(&Tensor::from_vec(values, shape, &self.device)?)?;
        let t = var.as_tensor().clone();
        self.vars.insert(name.to_string(), var);
        Ok(t)
    }

    /// Every parameter, in name order (for the optimiser).
    pub fn vars(&self) -> Vec<Var> {
        self.vars.values().cloned().collect()
    }

    /// Every parameter's current value, by name (for saving).
    pub fn tensors(&self) -> BTreeMap<String, Tensor> {
        self.vars.iter().map(|(k, v)| (k.clone(), v.as_tensor().clone())).collect()
    }

    /// Number of scalar parameters.
    pub fn count(&self) -> usize {
        self.vars.values().map(|v| v.as_tensor().elem_count()).sum()
    }

    /// Overwrites every parameter with `values` (restoring the best epoch's weights).
    pub fn assign(&self, values: &BTreeMap<String, Tensor>) -> Result<()> {
        for (name, v) in &self.vars {
            if let Some(t) = values.get(name) {
                v.set(t)?;
            }
        }
        Ok(())
    }
}

/// Seeded inverted dropout: each element is kept with probability `1 − p` and scaled by
/// `1 / (1 − p)`; the mask comes from `rng`. `p = 0` returns `x` unchanged.
pub fn dropout(x: &Tensor, p: f64, rng: &mut ChaCha8Rng) -> Result<Tensor> {
    if p <= 0.0 {
        return Ok(x.clone());
    }
    let keep = (1.0 / (1.0 - p)) as f32;
    let mask: Vec<f32> = (0..x.elem_count()).map(|_| if rng.random::<f64>() < p { 0.0 } else { keep }).collect();
    Ok(x.mul(&Tensor::from_vec(mask, x.dims(), x.device())?)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_same_seed_draws_the_same_parameters() {
        let draw = |seed| {
            let mut p = Params::new(seed);
            p.get("a.w", &[3, 4], Init::Uniform { bound: 0.5 })
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        assert_eq!(draw(7), draw(7));
        assert_ne!(draw(7), draw(8));
        assert!(draw(7).iter().all(|v| v.abs() <= 0.5));
    }

    #[test]
    fn a_loaded_parameter_of_the_wrong_shape_is_an_error() {
        let t = Tensor::zeros((2, 2), DType::F32, &Device::Cpu).unwrap();
        let mut p = Params::from_tensors(BTreeMap::from([("w".to_string(), t)])).unwrap();
        let e = p.get("w", &[3, 2], Init::Constant(0.0)).unwrap_err();
        assert!(e.to_string().contains("[2, 2]"), "{e}");
    }

    #[test]
    fn dropout_keeps_the_mean_and_is_seeded() {
        let x = Tensor::ones(10_000, DType::F32, &Device::Cpu).unwrap();
        let mut a = ChaCha8Rng::seed_from_u64(1);
        let mut b = ChaCha8Rng::seed_from_u64(1);
        let da = dropout(&x, 0.2, &mut a).unwrap().to_vec1::<f32>().unwrap();
        let db = dropout(&x, 0.2, &mut b).unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(da, db);
        let mean = da.iter().sum::<f32>() / da.len() as f32;
        assert!((mean - 1.0).abs() < 0.03, "{mean}");
        assert!(da.iter().filter(|v| **v == 0.0).count() > 1500);
    }
}
