//! Wan attention: q/k/v/o projections with bias, RMSNorm on q and k over the
//! full width, 3D RoPE on q and k (self-attention only).
//!
//! One path for training and inference: tensors stay `(B, L, H, Dh)` (no
//! layout copies), the primitives are `ops`' fused-first ones (the flash
//! kernel and fused RMSNorm+RoPE on CUDA), and a self-attention may also see
//! cached keys/values placed before its own (a KV-cached rollout).

use candle_core::{Result as CResult, Tensor};

use super::linear::Linear;
use super::rope3d::RopeTable;
use crate::error::Result;
use crate::mask::AttnMask;
use crate::ops;
use crate::params::{Init, ParamBuilder};

/// Keys and values of a sequence, `(B, L, H, Dh)` each in the model's dtype,
/// keys RMS-normed and (self-attention) rotated: what a KV cache keeps.
///
/// A *staged* cache ([`KeyValue::staged`]) has `slot` more tokens at its end,
/// where each pass of a trajectory writes its own keys/values in place: the
/// self-attention then reads one buffer instead of concatenating the whole
/// cache with the pass's tokens in every pass (rollouts only: the write is
/// not differentiable).
#[derive(Clone, Debug)]
pub struct KeyValue {
    pub k: Tensor,
    pub v: Tensor,
    /// Trailing tokens reserved for a pass's own keys/values (0: a plain cache).
    slot: usize,
}

impl KeyValue {
    pub fn new(k: Tensor, v: Tensor) -> Self {
        Self { k, v, slot: 0 }
    }

    /// This cache followed by room for `n` tokens (zeros until a pass writes
    /// them): a copy made once per trajectory.
    pub fn staged(&self, n: usize) -> CResult<Self> {
        let room = |t: &Tensor| -> CResult<Tensor> {
            let (b, _, h, d) = t.dims4()?;
            Tensor::cat(&[t, &Tensor::zeros((b, n, h, d), t.dtype(), t.device())?], 1)
        };
        Ok(Self { k: room(&self.k)?, v: room(&self.v)?, slot: n })
    }

    /// A staged cache's cached tokens, without the slot: a view of the
    /// same buffers (a plain cache: itself).
    pub fn front(&self) -> CResult<Self> {
        let l = self.len() - self.slot;
        Ok(Self::new(self.k.narrow(1, 0, l)?, self.v.narrow(1, 0, l)?))
    }

    /// Tokens L (a staged cache's slot included).
    pub fn len(&self) -> usize {
        self.k.dims()[1]
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Concatenation along the tokens, in order.
    pub fn cat(parts: &[&KeyValue]) -> CResult<Self> {
        if parts.iter().any(|p| p.slot > 0) {
            candle_core::bail!("KeyValue::cat of a staged cache (its slot is a pass's scratch)");
        }
        let k: Vec<Tensor> = parts.iter().map(|p| p.k.clone()).collect();
        let v: Vec<Tensor> = parts.iter().map(|p| p.v.clone()).collect();
        Ok(Self::new(Tensor::cat(&k, 1)?, Tensor::cat(&v, 1)?))
    }

    /// The same values without their autograd graph (a cache must not keep
    /// every intermediate of the pass that made it alive).
    pub fn detach(&self) -> Self {
        Self { k: self.k.detach(), v: self.v.detach(), slot: self.slot }
    }

    /// Tokens `idx` (u32 indices, on the tensors' device), contiguous.
    pub fn select(&self, idx: &Tensor) -> CResult<Self> {
        Ok(Self::new(self.k.contiguous()?.index_select(idx, 1)?, self.v.contiguous()?.index_select(idx, 1)?))
    }

    /// `[self ; kv]` for a self-attention's keys: a plain cache concatenated,
    /// a staged one with `kv` written into its slot (the same values).
    pub(crate) fn with(&self, kv: &KeyValue) -> CResult<KeyValue> {
        if self.slot == 0 {
            return KeyValue::cat(&[self, kv]);
        }
        if self.slot != kv.len() {
            candle_core::bail!("a cache staged for {} tokens given {}", self.slot, kv.len());
        }
        let at = self.len() - self.slot;
        self.k.slice_set(&kv.k.contiguous()?, 1, at)?;
        self.v.slice_set(&kv.v.contiguous()?, 1, at)?;
        Ok(self.clone())
    }

    /// Bytes held by the keys and values.
    pub fn bytes(&self) -> usize {
        (self.k.elem_count() + self.v.elem_count()) * self.k.dtype().size_in_bytes()
    }
}

/// What a cross-attention reads: the projected text, or its keys/values
/// computed once ([`Attention::keys_values`] without RoPE; inference projects
/// the text once per rollout instead of in every pass).
#[derive(Clone, Copy, Debug)]
pub enum CrossText<'a> {
    Raw(&'a Tensor),
    Cached(&'a KeyValue),
}

#[derive(Clone, Debug)]
pub struct Attention {
    pub to_q: Linear,
    pub to_k: Linear,
    pub to_v: Linear,
    /// `to_out.0` in the checkpoint (diffusers' ModuleList [Linear, Dropout]).
    pub to_out: Linear,
    pub norm_q: Tensor, // (D,)
    pub norm_k: Tensor, // (D,)
    heads: usize,
    eps: f64,
}

impl Attention {
    /// The four projections' weights and biases, then the q/k norms' weights.
    pub fn tensors(&self) -> Vec<&Tensor> {
        let mut out = vec![];
        for l in [&self.to_q, &self.to_k, &self.to_v, &self.to_out] {
            out.extend(l.tensors());
        }
        out.extend([&self.norm_q, &self.norm_k]);
        out
    }

    /// `kv_dim`: width of the key/value input (D for self-attention and for
    /// cross-attention to the projected text).
    pub fn new(dim: usize, kv_dim: usize, heads: usize, eps: f64, vb: &ParamBuilder) -> Result<Self> {
        Ok(Self {
            to_q: Linear::new(dim, dim, &vb.pp("to_q"))?,
            to_k: Linear::new(kv_dim, dim, &vb.pp("to_k"))?,
            to_v: Linear::new(kv_dim, dim, &vb.pp("to_v"))?,
            to_out: Linear::new(dim, dim, &vb.pp("to_out").pp(0))?,
            norm_q: vb.pp("norm_q").get(&[dim], "weight", Init::Ones)?,
            norm_k: vb.pp("norm_k").get(&[dim], "weight", Init::Ones)?,
            heads,
            eps,
        })
    }

    /// Queries of `x (B, L, D)`: projected, RMS-normed, optionally rotated; `(B, L, H, Dh)`.
    fn queries(&self, x: &Tensor, rope: Option<&RopeTable>) -> CResult<Tensor> {
        ops::rms_norm_heads(&self.to_q.forward(x)?, &self.norm_q, self.eps, self.heads, rope)
    }

    /// Keys and values of `x (B, L, D)`; keys RMS-normed and optionally rotated.
    pub fn keys_values(&self, x: &Tensor, rope: Option<&RopeTable>) -> CResult<KeyValue> {
        let (b, l, d) = x.dims3()?;
        let k = ops::rms_norm_heads(&self.to_k.forward(x)?, &self.norm_k, self.eps, self.heads, rope)?;
        let v = self.to_v.forward(x)?.reshape((b, l, self.heads, d / self.heads))?; // (B, L, H, Dh)
        Ok(KeyValue::new(k, v))
    }

    /// `o (B, L, H, Dh)` → `(B, L, D)` → output projection.
    fn out(&self, o: &Tensor) -> CResult<Tensor> {
        let (b, l, h, dh) = o.dims4()?;
        self.to_out.forward(&o.reshape((b, l, h * dh))?)
    }

    /// Masked self-attention of `x (B, L, D)`. With `past`, the queries also
    /// attend to cached keys/values placed before this sequence's (the
    /// mask's keys are then `[past ; this sequence]`). Returns the output and
    /// this call's keys/values.
    pub fn self_attention(
        &self,
        x: &Tensor,
        rope: &RopeTable,
        mask: Option<&AttnMask>,
        past: Option<&KeyValue>,
    ) -> CResult<(Tensor, KeyValue)> {
        let q = self.queries(x, Some(rope))?;
        let kv = self.keys_values(x, Some(rope))?;
        let o = match past {
            Some(p) => {
                let all = p.with(&kv)?;
                ops::attention_blhd(&q, &all.k, &all.v, mask)?
            }
            None => ops::attention_blhd(&q, &kv.k, &kv.v, mask)?,
        };
        Ok((self.out(&o)?, kv))
    }

    /// Unmasked cross-attention of `x (B, L, D)` to the text, no RoPE.
    pub fn cross_attention(&self, x: &Tensor, text: CrossText<'_>) -> CResult<Tensor> {
        let q = self.queries(x, None)?;
        let o = match text {
            CrossText::Raw(t) => {
                let kv = self.keys_values(t, None)?;
                ops::attention_blhd(&q, &kv.k, &kv.v, None)?
            }
            CrossText::Cached(kv) => ops::attention_blhd(&q, &kv.k, &kv.v, None)?,
        };
        self.out(&o)
    }
}
