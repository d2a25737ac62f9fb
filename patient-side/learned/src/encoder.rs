//! The Transformer building blocks the learned models share: a linear layer, layer
//! normalisation, a pre-norm encoder layer (multi-head self-attention and a ReLU feed-forward
//! block, each with a residual connection), and the training [`Mode`] with our seeded
//! dropout. Parameters are named by the caller's prefix, so a model's saved tensor names are
//! its own.

use candle_core::{Tensor, D};
use rand_chacha::ChaCha8Rng;

use crate::seeded::{dropout, Init, Params};
use crate::Result;

/// `y = x·Wᵀ + b`.
pub struct Linear {
    w: Tensor,
    b: Tensor,
}

impl Linear {
    pub fn new(p: &mut Params, name: &str, inputs: usize, outputs: usize) -> Result<Self> {
        let bound = 1.0 / (inputs as f64).sqrt();
        Ok(Self {
            w: p.get(&format!("{name}.weight"), &[outputs, inputs], Init::Uniform { bound })?,
            b: p.get(&format!("{name}.bias"), &[outputs], Init::Uniform { bound })?,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(x.broadcast_matmul(&self.w.t()?)?.broadcast_add(&self.b)?)
    }
}

/// Layer normalisation over the last axis.
pub struct LayerNorm {
    gain: Tensor,
    bias: Tensor,
}

impl LayerNorm {
    pub fn new(p: &mut Params, name: &str, d: usize) -> Result<Self> {
        Ok(Self {
            gain: p.get(&format!("{name}.weight"), &[d], Init::Constant(1.0))?,
            bias: p.get(&format!("{name}.bias"), &[d], Init::Constant(0.0))?,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mean = x.mean_keepdim(D::Minus1)?;
        let centred = x.broadcast_sub(&mean)?;
        let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
        let normed = centred.broadcast_div(&(var + 1e-5)?.sqrt()?)?;
        Ok(normed.broadcast_mul(&self.gain)?.broadcast_add(&self.bias)?)
    }
}

/// One pre-norm encoder layer.
pub struct EncoderLayer {
    norm1: LayerNorm,
    qkv: Linear,
    out: Linear,
    norm2: LayerNorm,
    ff1: Linear,
    ff2: Linear,
    heads: usize,
}

/// Dropout in training (with its stream), none in inference.
pub struct Mode<'a> {
    pub dropout: f64,
    pub rng: Option<&'a mut ChaCha8Rng>,
}

impl Mode<'_> {
    pub fn drop(&mut self, x: &Tensor) -> Result<Tensor> {
        match self.rng.as_deref_mut() {
            Some(rng) => dropout(x, self.dropout, rng),
            None => Ok(x.clone()),
        }
    }
}

impl EncoderLayer {
    /// A layer of width `d` with `heads` heads and a feed-forward block of width `ffn`.
    pub fn new(p: &mut Params, name: &str, d: usize, heads: usize, ffn: usize) -> Result<Self> {
        Ok(Self {
            norm1: LayerNorm::new(p, &format!("{name}.norm1"), d)?,
            qkv: Linear::new(p, &format!("{name}.qkv"), d, 3 * d)?,
            out: Linear::new(p, &format!("{name}.out"), d, d)?,
            norm2: LayerNorm::new(p, &format!("{name}.norm2"), d)?,
            ff1: Linear::new(p, &format!("{name}.ff1"), d, ffn)?,
            ff2: Linear::new(p, &format!("{name}.ff2"), ffn, d)?,
            heads,
        })
    }

    fn attention(&self, x: &Tensor, mode: &mut Mode) -> Result<Tensor> {
        let (b, t, d) = x.dims3()?;
        let dh = d / self.heads;
        let qkv = self.qkv.forward(x)?.reshape((b, t, 3, self.heads, dh))?.permute((2, 0, 3, 1, 4))?;
        let (q, k, v) = (qkv.get(0)?.contiguous()?, qkv.get(1)?.contiguous()?, qkv.get(2)?.contiguous()?);
        let scores = q.matmul(&k.t()?.contiguous()?)?.affine(1.0 / (dh as f64).sqrt(), 0.0)?;
        let weights = mode.drop(&candle_nn::ops::softmax(&scores, D::Minus1)?)?;
        let y = weights.matmul(&v)?.transpose(1, 2)?.reshape((b, t, d))?;
        self.out.forward(&y)
    }

    pub fn forward(&self, x: &Tensor, mode: &mut Mode) -> Result<Tensor> {
        let attended = self.attention(&self.norm1.forward(x)?, mode)?;
        let h = (x + mode.drop(&attended)?)?;
        let ff = self.ff2.forward(&self.ff1.forward(&self.norm2.forward(&h)?)?.relu()?)?;
        Ok((&h + mode.drop(&ff)?)?)
    }
}
