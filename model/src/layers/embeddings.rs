//! Input embeddings: patchify + patch embedding, the timestep embedders
//! (sinusoid → MLP → per-token modulation projection) and the text projection.

use candle_core::{Device, Result as CResult, Tensor};

use super::linear::Linear;
use crate::error::Result;
use crate::params::{Init, ParamBuilder};

/// Std of the normal init of the text and time embedders (Wan `init_weights`).
pub const EMBEDDER_INIT_STD: f64 = 0.02;

/// `b c (f p1) (h p2) (w p3) -> b (f h w) (c p1 p2 p3)`: `(B, C, F, H, W)` to
/// `(B, F·H/ph·W/pw, C·ph·pw)` (temporal patch 1).
pub fn patchify(x: &Tensor, ph: usize, pw: usize) -> CResult<Tensor> {
    let (b, c, f, h, w) = x.dims5()?;
    let (hh, ww) = (h / ph, w / pw);
    x.reshape(vec![b, c, f, hh, ph, ww, pw])? // (B, C, F, h, ph, w, pw)
        .permute(vec![0, 2, 3, 5, 1, 4, 6])? // (B, F, h, w, C, ph, pw)
        .reshape((b, f * hh * ww, c * ph * pw)) // (B, F·h·w, C·ph·pw)
}

/// Inverse of [`patchify`]: `(B, F·h·w, C·ph·pw)` to `(B, C, F, h·ph, w·pw)`.
pub fn unpatchify(x: &Tensor, c: usize, f: usize, h: usize, w: usize, ph: usize, pw: usize) -> CResult<Tensor> {
    let b = x.dims()[0];
    let (hh, ww) = (h / ph, w / pw);
    x.reshape(vec![b, f, hh, ww, c, ph, pw])? // (B, F, h, w, C, ph, pw)
        .permute(vec![0, 4, 1, 2, 5, 3, 6])? // (B, C, F, h, ph, w, pw)
        .reshape((b, c, f, h, w))
}

/// Sinusoidal features of timesteps `t` (floats, `1000·σ̃`):
/// `[cos(t·ω_i) | sin(t·ω_i)]`, `ω_i = exp(−ln(10⁴)·i/half)`. Returns `(N, dim)` f32.
pub fn sinusoidal(t: &[f64], dim: usize, device: &Device) -> CResult<Tensor> {
    let half = dim / 2;
    let mut v = Vec::with_capacity(t.len() * dim);
    for &ti in t {
        let arg: Vec<f64> = (0..half).map(|i| ti * (-(1e4f64).ln() * i as f64 / half as f64).exp()).collect();
        v.extend(arg.iter().map(|a| a.cos() as f32));
        v.extend(arg.iter().map(|a| a.sin() as f32));
    }
    Tensor::from_vec(v, (t.len(), dim), device)
}

/// `TimestepEmbedding`: Linear(freq_dim → D) – SiLU – Linear(D → D).
#[derive(Clone, Debug)]
pub struct TimeEmbedding {
    pub linear_1: Linear,
    pub linear_2: Linear,
}

impl TimeEmbedding {
    pub fn new(freq_dim: usize, dim: usize, vb: &ParamBuilder) -> Result<Self> {
        let init = Init::Normal(EMBEDDER_INIT_STD);
        Ok(Self {
            linear_1: Linear::with_init(freq_dim, dim, init, &vb.pp("linear_1"))?,
            linear_2: Linear::with_init(dim, dim, init, &vb.pp("linear_2"))?,
        })
    }

    pub fn forward(&self, sin_features: &Tensor) -> CResult<Tensor> {
        self.linear_2.forward(&self.linear_1.forward(sin_features)?.silu()?)
    }
}

/// Text projection (PixArt-α): Linear(text_dim → D) – GELU(tanh) – Linear(D → D).
#[derive(Clone, Debug)]
pub struct TextProjection {
    pub linear_1: Linear,
    pub linear_2: Linear,
}

impl TextProjection {
    pub fn new(text_dim: usize, dim: usize, vb: &ParamBuilder) -> Result<Self> {
        let init = Init::Normal(EMBEDDER_INIT_STD);
        Ok(Self {
            linear_1: Linear::with_init(text_dim, dim, init, &vb.pp("linear_1"))?,
            linear_2: Linear::with_init(dim, dim, init, &vb.pp("linear_2"))?,
        })
    }

    /// `(B, L_text, text_dim)` → `(B, L_text, D)`.
    pub fn forward(&self, text: &Tensor) -> CResult<Tensor> {
        self.linear_2.forward(&crate::ops::gelu_tanh(&self.linear_1.forward(text)?)?)
    }
}

/// One stream's time conditioning (`condition_embedder[_action]`): the
/// embedding `temb` (used by the head) and its `SiLU–Linear(D → 6D)`
/// projection (the per-token block modulation). The video stream's embedder
/// also holds the text projection, as LingBot-VA's does.
#[derive(Clone, Debug)]
pub struct ConditionEmbedder {
    pub time_embedder: TimeEmbedding,
    pub time_proj: Linear,
    pub text_embedder: Option<TextProjection>,
    freq_dim: usize,
}

/// Time conditioning of a set of timesteps: `temb (N, D)`, `proj (N, 6, D)`.
#[derive(Clone, Debug)]
pub struct TimeCond {
    pub temb: Tensor,
    pub proj: Tensor,
}

impl ConditionEmbedder {
    pub fn new(freq_dim: usize, dim: usize, text_dim: Option<usize>, vb: &ParamBuilder) -> Result<Self> {
        Ok(Self {
            time_embedder: TimeEmbedding::new(freq_dim, dim, &vb.pp("time_embedder"))?,
            time_proj: Linear::new(dim, 6 * dim, &vb.pp("time_proj"))?,
            text_embedder: match text_dim {
                Some(td) => Some(TextProjection::new(td, dim, &vb.pp("text_embedder"))?),
                None => None,
            },
            freq_dim,
        })
    }

    /// Conditioning for timesteps `t` (one per frame, `1000·σ̃`): `temb (N, D)`
    /// and `proj (N, 6, D)`, in the parameters' dtype.
    pub fn time(&self, t: &[f64]) -> CResult<TimeCond> {
        let w = &self.time_embedder.linear_1.weight;
        let feats = sinusoidal(t, self.freq_dim, w.device())?.to_dtype(w.dtype())?;
        let temb = self.time_embedder.forward(&feats)?; // (N, D)
        let d = temb.dims()[1];
        let proj = self.time_proj.forward(&temb.silu()?)?.reshape((t.len(), 6, d))?; // (N, 6, D)
        Ok(TimeCond { temb, proj })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn patchify_round_trips_and_orders_like_einops() {
        let (b, c, f, h, w) = (2, 3, 2, 4, 6);
        let n = b * c * f * h * w;
        let x = Tensor::arange(0f32, n as f32, &Device::Cpu).unwrap().reshape((b, c, f, h, w)).unwrap();
        let p = patchify(&x, 2, 2).unwrap();
        assert_eq!(p.dims(), &[b, f * 2 * 3, c * 4]);
        // token 0 of sample 0 holds x[0, c, 0, 0..2, 0..2] in (c, p2, p3) order.
        let tok = p.get(0).unwrap().get(0).unwrap().to_vec1::<f32>().unwrap();
        let xv = |cc: usize, i: usize, j: usize| ((cc * f * h * w) + i * w + j) as f32;
        assert_eq!(&tok[..4], &[xv(0, 0, 0), xv(0, 0, 1), xv(0, 1, 0), xv(0, 1, 1)]);
        assert_eq!(tok[4], xv(1, 0, 0));
        let back = unpatchify(&p, c, f, h, w, 2, 2).unwrap();
        let d = (back - &x).unwrap().abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
        assert_eq!(d, 0.0);
    }

    #[test]
    fn sinusoid_is_cos_then_sin() {
        let s = sinusoidal(&[0.0, 500.0], 8, &Device::Cpu).unwrap().to_vec2::<f32>().unwrap();
        assert_eq!(&s[0][..4], &[1.0; 4]);
        assert_eq!(&s[0][4..], &[0.0; 4]);
        assert!((s[1][0] - 500f64.cos() as f32).abs() < 1e-6);
        assert!((s[1][4] - 500f64.sin() as f32).abs() < 1e-6);
    }
}
