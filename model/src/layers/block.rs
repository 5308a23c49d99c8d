//! The Wan transformer block with per-token adaLN modulation (DESIGN §3,
//! "Block"):
//!
//! ```text
//! e = scale_shift_table + m            m: per-token time projection (B, L, 6, D)
//! x += gate   · SelfAttn(LN(x)·(1+scale)+shift)        (RoPE, block mask)
//! x += CrossAttn(LN_affine(x), text)                   (no gate, no mask)
//! x += c_gate · FFN(LN(x)·(1+c_scale)+c_shift)         (Linear–GELU(tanh)–Linear)
//! ```

use candle_core::{Result as CResult, Tensor};

use super::attention::{Attention, CrossText, KeyValue};
use super::linear::Linear;
use super::modulation::{BlockMod, TokenMod};
use super::rope3d::RopeTable;
use crate::error::Result;
use crate::mask::AttnMask;
use crate::ops;
use crate::params::{Init, ParamBuilder};
use crate::recompute::RecomputeGrads;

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

/// The text a stack of blocks reads: none, the projected text (the same for
/// every block: training), or each block's cached text keys/values
/// (inference, in block order).
#[derive(Clone, Copy, Debug)]
pub enum BlocksText<'a> {
    None,
    Shared(&'a Tensor),
    PerBlock(&'a [KeyValue]),
}

impl<'a> BlocksText<'a> {
    /// What block `i` reads.
    pub fn block(&self, i: usize) -> Option<CrossText<'a>> {
        match *self {
            Self::None => None,
            Self::Shared(t) => Some(CrossText::Raw(t)),
            Self::PerBlock(kv) => kv.get(i).map(CrossText::Cached),
        }
    }
}

/// What a stack of blocks reads besides its hidden states: the text, the
/// compact time modulation of the sequence, its RoPE table and its mask;
/// in a rollout, each block's parameters packed once (`consts[i]` for block
/// i; training packs them in every forward, where they change and take
/// gradients).
#[derive(Clone, Copy, Debug)]
pub struct BlockInputs<'a> {
    pub text: BlocksText<'a>,
    pub m: &'a TokenMod,
    pub rope: &'a RopeTable,
    pub mask: Option<&'a AttnMask>,
    pub consts: Option<&'a [BlockConsts]>,
}

/// A block's parameters in the form its forward reads them, made once for a
/// rollout of `batch` rows: the modulation table in f32 and the
/// cross-attention norm packed for the fused kernel. Each pass of a rollout
/// otherwise casts and packs the same parameters again in every block (8
/// small kernels a block on CUDA). Detached: a rollout takes no gradients.
#[derive(Clone, Debug)]
pub struct BlockConsts {
    table: Tensor,
    norm2: Option<ops::AffinePacked>,
}

/// How a stack runs: keys/values cached before each block's own (`past[i]`
/// for block i), block outputs to collect (indices, in the order wanted),
/// per-block activation recomputation (training), and whether each block's
/// new keys/values are returned (inference).
#[derive(Clone, Copy, Debug, Default)]
pub struct StackRun<'a> {
    pub past: Option<&'a [KeyValue]>,
    pub collect: &'a [usize],
    pub recompute: Option<&'a RecomputeGrads>,
    pub keep_kv: bool,
}

/// The output of a stack: the final hidden states, each block's new
/// keys/values (with `keep_kv`) and the collected block outputs.
#[derive(Clone, Debug)]
pub struct StackOut {
    pub hidden: Tensor,
    pub kv: Vec<KeyValue>,
    pub collected: Vec<Tensor>,
}

/// Runs `blocks` over `x (B, L, D)`: the one block loop of training (main
/// model and every MCP depth) and inference (commits and denoising passes).
pub fn run_blocks(blocks: &[WanBlock], x: &Tensor, inp: &BlockInputs<'_>, run: &StackRun<'_>) -> CResult<StackOut> {
    if run.recompute.is_some() && (run.keep_kv || run.past.is_some()) {
        candle_core::bail!("run_blocks: a recomputed (checkpointed) block neither reads nor returns a KV cache");
    }
    if let Some(p) = run.past {
        if p.len() != blocks.len() {
            candle_core::bail!("run_blocks: {} cached key/value entries for {} blocks", p.len(), blocks.len());
        }
    }
    if let Some(c) = inp.consts {
        if c.len() != blocks.len() || run.recompute.is_some() {
            candle_core::bail!(
                "run_blocks: {} packed blocks for {} blocks (none with recomputation)",
                c.len(),
                blocks.len()
            );
        }
    }
    if let Some(&l) = run.collect.iter().find(|&&l| l >= blocks.len()) {
        candle_core::bail!("run_blocks: block {l} to collect, but the stack has {} blocks", blocks.len());
    }
    let mut h = x.clone();
    let mut kv = Vec::with_capacity(if run.keep_kv { blocks.len() } else { 0 });
    let mut collected: Vec<Option<Tensor>> = vec![None; run.collect.len()];
    for (i, block) in blocks.iter().enumerate() {
        let text = inp.text.block(i);
        h = match run.recompute.filter(|g| g.recomputes(i)) {
            Some(g) => {
                let raw = match text {
                    Some(CrossText::Raw(t)) => Some(t),
                    None => None,
                    Some(CrossText::Cached(_)) => {
                        candle_core::bail!("run_blocks: a recomputed block reads the raw text, not cached keys/values")
                    }
                };
                // the neighbours a sharded block's gathers prefetch: the next
                // block's during this forward, the one before during its backward
                let ck = crate::recompute::Checkpoint {
                    grads: g,
                    next: blocks.get(i + 1).map(WanBlock::name),
                    prev: i.checked_sub(1).map(|j| blocks[j].name()),
                };
                crate::recompute::checkpointed_block(block, &h, raw, inp.m, inp.rope, inp.mask, ck)?
            }
            None => {
                let consts = inp.consts.map(|c| &c[i]);
                let (out, new) = block.forward(&h, text, inp.m, inp.rope, inp.mask, run.past.map(|p| &p[i]), consts)?;
                if run.keep_kv {
                    kv.push(new);
                }
                out
            }
        };
        if crate::memtrace_on() {
            crate::memtrace(h.device(), &format!("forward, after block {i}"));
        }
        for (slot, &l) in run.collect.iter().enumerate() {
            if l == i {
                collected[slot] = Some(h.clone());
            }
        }
    }
    let collected = collected.into_iter().map(|c| c.expect("every collected index is below the block count")).collect();
    Ok(StackOut { hidden: h, kv, collected })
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
    /// The parameters' name prefix (`blocks.3`, `mcp_blocks.0.1`): the unit
    /// a sharded trainer gathers ([`crate::recompute::BlockGather`]).
    name: String,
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
            name: vb.path(),
        })
    }

    /// The parameters' name prefix (`blocks.3`).
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Every parameter tensor of the block (for a checkpointed block, the
    /// variables its recomputed backward reads: `CustomOp3::hidden_vars`).
    pub fn tensors(&self) -> Vec<&Tensor> {
        let mut out = self.attn1.tensors();
        if let Some(a) = &self.attn2 {
            out.extend(a.tensors());
        }
        if let Some(n) = &self.norm2 {
            out.extend([&n.weight, &n.bias]);
        }
        out.extend(self.ffn.proj_in.tensors());
        out.extend(self.ffn.proj_out.tensors());
        out.push(&self.scale_shift_table);
        out
    }

    /// This block's parameters packed for a rollout of `batch` rows.
    pub fn consts(&self, batch: usize) -> CResult<BlockConsts> {
        let table = self.scale_shift_table.detach().to_dtype(candle_core::DType::F32)?.unsqueeze(0)?.contiguous()?;
        let norm2 = match &self.norm2 {
            Some(n) => Some(ops::AffinePacked::new(&n.weight.detach(), &n.bias.detach(), batch)?),
            None => None,
        };
        Ok(BlockConsts { table, norm2 })
    }

    /// The cross-attention keys/values of the projected `text (B, L_text, D)`
    /// (`None` for a block without text).
    pub fn text_keys_values(&self, text: &Tensor) -> CResult<Option<KeyValue>> {
        self.attn2.as_ref().map(|a| a.keys_values(text, None)).transpose()
    }

    /// One block over `x (B, L, D)` with the compact time modulation `m` of
    /// its sequence; `text` what its cross-attention reads (a model with
    /// text); `past` keys/values cached before this sequence, which its
    /// self-attention also sees (the mask's keys are `[past ; x]`). Returns
    /// the new hidden states and this call's self-attention keys/values.
    /// `consts`: this block's parameters packed once by a rollout
    /// ([`WanBlock::consts`]; the same values).
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        x: &Tensor,
        text: Option<CrossText<'_>>,
        m: &TokenMod,
        rope: &RopeTable,
        mask: Option<&AttnMask>,
        past: Option<&KeyValue>,
        consts: Option<&BlockConsts>,
    ) -> CResult<(Tensor, KeyValue)> {
        let e = BlockMod::new(m, consts.map_or(&self.scale_shift_table, |c| &c.table))?;
        // 1. self-attention
        let h = ops::ln_modulate_mod(x, &e, 0, 1, self.eps)?;
        let (a, kv) = self.attn1.self_attention(&h, rope, mask, past)?;
        let mut x = ops::gated_residual_mod(x, &a, &e, 2)?;
        // 2. cross-attention (ungated)
        if let (Some(attn2), Some(n), Some(text)) = (&self.attn2, &self.norm2, text) {
            let h = match consts.and_then(|c| c.norm2.as_ref()) {
                Some(p) => ops::layer_norm_affine_packed(&x, p, self.eps)?,
                None => ops::layer_norm_affine(&x, &n.weight, &n.bias, self.eps)?,
            };
            x = (x + attn2.cross_attention(&h, text)?)?;
        }
        // 3. feed-forward
        let h = ops::ln_modulate_mod(&x, &e, 3, 4, self.eps)?;
        let y = self.ffn.forward(&h)?;
        Ok((ops::gated_residual_mod(&x, &y, &e, 5)?, kv))
    }
}
