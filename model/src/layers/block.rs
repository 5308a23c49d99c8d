//! The Wan transformer block with per-token adaLN modulation (DESIGN §3,
//! "Block"):
//!
//! ```text
//! e = scale_shift_table + m            m: per-token time projection (B, L, 6, D)
//! x += gate   · SelfAttn(LN(x)·(1+scale)+shift)        (RoPE, block mask)
//! x += CrossAttn(LN_affine(x), text)                   (no gate, no mask)
//! x += c_gate · FFN(LN(x)·(1+c_scale)+c_shift)         (Linear–GELU(tanh)–Linear)
//! ```

use candle_core::{DType, Result as CResult, Tensor};

use super::attention::{Attention, KeyValue};
use super::linear::Linear;
use super::rope3d::RopeTable;
use crate::error::Result;
use crate::ops;
use crate::params::{Init, ParamBuilder};

/// The six modulation vectors of a block, each `(B, L, D)` in f32.
#[derive(Clone, Debug)]
pub struct Modulation {
    pub shift: Tensor,
    pub scale: Tensor,
    pub gate: Tensor,
    pub c_shift: Tensor,
    pub c_scale: Tensor,
    pub c_gate: Tensor,
}

/// `FeedForward` (diffusers names: `net.0.proj`, `net.2`).
#[derive(Clone, Debug)]
pub struct FeedForward {
    pub proj_in: Linear,
    pub proj_out: Linear,
}

impl FeedForward {
    pub fn new(dim: usize, ffn_dim: usize, vb: &ParamBuilder) -> Result<Self> {
        let net = vb.pp("net");
        Ok(Self {
            proj_in: Linear::new(dim, ffn_dim, &net.pp(0).pp("proj"))?,
            proj_out: Linear::new(ffn_dim, dim, &net.pp(2))?,
        })
    }

    pub fn forward(&self, x: &Tensor) -> CResult<Tensor> {
        self.proj_out.forward(&ops::gelu_tanh(&self.proj_in.forward(x)?)?)
    }
}

/// Affine LayerNorm of the cross-attention (`norm2`).
#[derive(Clone, Debug)]
pub struct AffineNorm {
    pub weight: Tensor,
    pub bias: Tensor,
}

/// What a block's cross-attention reads: the projected text, or the text's
/// keys/values for this block computed once ([`WanBlock::text_keys_values`]).
#[derive(Clone, Copy, Debug)]
pub enum CrossText<'a> {
    Raw(&'a Tensor),
    Cached(&'a KeyValue),
}

/// The text of a cached stack of blocks (inference): none, or one
/// [`CrossText::Cached`] per block (in block order).
#[derive(Clone, Copy, Debug)]
pub enum BlocksText<'a> {
    None,
    PerBlock(&'a [KeyValue]),
}

impl<'a> BlocksText<'a> {
    /// What block `i` reads.
    pub fn block(&self, i: usize) -> Option<CrossText<'a>> {
        match *self {
            Self::None => None,
            Self::PerBlock(kv) => kv.get(i).map(CrossText::Cached),
        }
    }
}

#[derive(Clone, Debug)]
pub struct WanBlock {
    pub attn1: Attention,
    /// Cross-attention to text (absent in a model without text).
    pub attn2: Option<Attention>,
    pub norm2: Option<AffineNorm>,
    pub ffn: FeedForward,
    pub scale_shift_table: Tensor, // (1, 6, D)
    eps: f64,
}

impl WanBlock {
    pub fn new(dim: usize, ffn_dim: usize, heads: usize, eps: f64, text: bool, vb: &ParamBuilder) -> Result<Self> {
        let (attn2, norm2) = if text {
            let n = vb.pp("norm2");
            (
                Some(Attention::new(dim, dim, heads, eps, &vb.pp("attn2"))?),
                Some(AffineNorm {
                    weight: n.get(&[dim], "weight", Init::Ones)?,
                    bias: n.get(&[dim], "bias", Init::Zeros)?,
                }),
            )
        } else {
            (None, None)
        };
        Ok(Self {
            attn1: Attention::new(dim, dim, heads, eps, &vb.pp("attn1"))?,
            attn2,
            norm2,
            ffn: FeedForward::new(dim, ffn_dim, &vb.pp("ffn"))?,
            // Wan: randn(1, 6, dim) / dim**0.5
            scale_shift_table: vb.get(&[1, 6, dim], "scale_shift_table", Init::Normal(1.0 / (dim as f64).sqrt()))?,
            eps,
        })
    }

    /// The training-path block: compact per-group modulation, fused-first
    /// primitives, no cache. Same function as [`Self::forward`].
    pub fn forward_fused(
        &self,
        x: &Tensor,
        text: Option<&Tensor>,
        m: &super::TokenMod,
        rope: &RopeTable,
        mask: Option<&crate::mask::AttnMask>,
    ) -> CResult<Tensor> {
        let e = super::BlockMod::new(m, &self.scale_shift_table)?;
        // 1. self-attention
        let h = ops::ln_modulate_mod(x, &e, 0, 1, self.eps)?;
        let a = self.attn1.self_attention_fused(&h, rope, mask)?;
        let mut x = ops::gated_residual_mod(x, &a, &e, 2)?;
        // 2. cross-attention (ungated)
        if let (Some(attn2), Some(n), Some(text)) = (&self.attn2, &self.norm2, text) {
            let h = ops::layer_norm_affine(&x, &n.weight, &n.bias, self.eps)?;
            x = (x + attn2.cross_attention_fused(&h, text)?)?;
        }
        // 3. feed-forward
        let h = ops::ln_modulate_mod(&x, &e, 3, 4, self.eps)?;
        let y = self.ffn.forward(&h)?;
        ops::gated_residual_mod(&x, &y, &e, 5)
    }

    /// `e = table + m`, split into the six vectors. `m`: `(B, L, 6, D)`.
    pub fn modulation(&self, m: &Tensor) -> CResult<Modulation> {
        let (_, _, six, d) = m.dims4()?;
        let table = self.scale_shift_table.to_dtype(DType::F32)?.reshape((1, 1, six, d))?;
        let e = m.to_dtype(DType::F32)?.broadcast_add(&table)?; // (B, L, 6, D)
        let part = |i: usize| e.narrow(2, i, 1)?.squeeze(2); // (B, L, D)
        Ok(Modulation {
            shift: part(0)?,
            scale: part(1)?,
            gate: part(2)?,
            c_shift: part(3)?,
            c_scale: part(4)?,
            c_gate: part(5)?,
        })
    }

    /// The cross-attention keys/values of the projected `text (B, L_text, D)`
    /// (`None` for a block without text).
    pub fn text_keys_values(&self, text: &Tensor) -> CResult<Option<KeyValue>> {
        self.attn2.as_ref().map(|a| a.keys_values(text, None)).transpose()
    }

    /// One block over `x (B, L, D)`; `m (B, L, 6, D)` is the per-token time
    /// projection; `text (B, L_text, D)` the projected text (if the model has
    /// text). `past` are cached keys/values the self-attention also sees.
    /// Returns the new hidden states and this call's self-attention keys/values.
    pub fn forward(
        &self,
        x: &Tensor,
        text: Option<CrossText<'_>>,
        m: &Tensor,
        rope: &RopeTable,
        mask: Option<&Tensor>,
        past: Option<&KeyValue>,
    ) -> CResult<(Tensor, KeyValue)> {
        let e = self.modulation(m)?;
        // 1. self-attention
        let h = ops::ln_modulate(x, &e.shift, &e.scale, self.eps)?;
        let (a, kv) = self.attn1.self_attention(&h, rope, mask, past)?;
        let mut x = ops::gated_residual(x, &a, &e.gate)?;
        // 2. cross-attention (ungated)
        if let (Some(attn2), Some(n), Some(text)) = (&self.attn2, &self.norm2, text) {
            let h = ops::layer_norm_affine(&x, &n.weight, &n.bias, self.eps)?;
            let c = match text {
                CrossText::Raw(t) => attn2.cross_attention(&h, t)?,
                CrossText::Cached(kv) => attn2.cross_attention_cached(&h, kv)?,
            };
            x = (x + c)?;
        }
        // 3. feed-forward
        let h = ops::ln_modulate(&x, &e.c_shift, &e.c_scale, self.eps)?;
        let y = self.ffn.forward(&h)?;
        Ok((ops::gated_residual(&x, &y, &e.c_gate)?, kv))
    }
}
