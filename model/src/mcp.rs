//! Multi-chunk prediction (paper §3.2–3.3): the temporal chunk shift, the
//! multi-layer feature fusion, and the causal chain of MCP depths.
//!
//! Checkpoint names follow Next Forcing's `_build_mcp_modules`:
//! `mcp_hidden_fuser.{0,2}`, `mcp_input_projections.{k}`, `mcp_blocks.{k}.{j}`.

use candle_core::{Device, Result as CResult, Tensor};

use crate::config::ModelConfig;
use crate::error::Result;
use crate::layers::{run_blocks, BlockInputs, Linear, Positions, RopeTable, StackRun, TokenMod, WanBlock};
use crate::params::{Init, ParamBuilder};
use crate::recompute::RecomputeGrads;

/// Std of the normal init of the fusion MLP and the W_k (`_initialize_mcp_projection_weights`).
pub const MCP_PROJ_INIT_STD: f64 = 0.02;

/// Eq. 3: the target of depth k is the video shifted `k·M` latent frames into
/// the future, padded by repeating the last frame; padded frames are invalid.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ChunkShift {
    /// Depth k (1-based).
    pub depth: usize,
    /// Chunk size M.
    pub chunk_size: usize,
    /// Latent frames F.
    pub frames: usize,
}

impl ChunkShift {
    /// Frames shifted: k·M.
    pub fn shift(&self) -> usize {
        self.depth * self.chunk_size
    }

    /// Source frame of each target frame j: `min(j + k·M, F − 1)`.
    pub fn source_frames(&self) -> Vec<u32> {
        (0..self.frames).map(|j| (j + self.shift()).min(self.frames - 1) as u32).collect()
    }

    /// Whether target frame j is real (`j + k·M < F`) rather than padding.
    pub fn valid(&self) -> Vec<bool> {
        (0..self.frames).map(|j| j + self.shift() < self.frames).collect()
    }

    pub fn valid_frames(&self) -> usize {
        self.frames.saturating_sub(self.shift())
    }

    /// Shifted latents `(B, C, F, H, W)` → `(B, C, F, H, W)`.
    pub fn apply(&self, x0: &Tensor) -> CResult<Tensor> {
        let idx = Tensor::new(self.source_frames(), x0.device())?;
        x0.index_select(&idx, 2)
    }
}

/// Eq. 5: `h_fuse = MLP([h_l1; …; h_ln])`, Linear(n·D → D)–SiLU–Linear(D → D).
#[derive(Clone, Debug)]
pub struct FusionMlp {
    pub fc1: Linear, // mcp_hidden_fuser.0
    pub fc2: Linear, // mcp_hidden_fuser.2
}

impl FusionMlp {
    pub fn new(n_layers: usize, dim: usize, vb: &ParamBuilder) -> Result<Self> {
        let init = Init::Normal(MCP_PROJ_INIT_STD);
        Ok(Self {
            fc1: Linear::with_init(n_layers * dim, dim, init, &vb.pp(0))?,
            fc2: Linear::with_init(dim, dim, init, &vb.pp(2))?,
        })
    }

    /// `collected`: the fused layers' hidden states over the video positions,
    /// each `(B, N, D)`; returns `(B, N, D)`.
    pub fn forward(&self, collected: &[Tensor]) -> CResult<Tensor> {
        let x = Tensor::cat(collected, 2)?; // (B, N, n·D)
        self.fc2.forward(&self.fc1.forward(&x)?.silu()?)
    }
}

/// One MCP depth k: `W_k` and its transformer blocks.
#[derive(Clone, Debug)]
pub struct McpDepth {
    /// Eq. 6: `z^[k] = W_k [h_prev^[k−1] ; Embed(x_t^[k])]`, Linear(2D → D).
    pub w_k: Linear,
    pub blocks: Vec<WanBlock>,
}

impl McpDepth {
    /// Eq. 6 over `(B, N, D)` inputs.
    pub fn fuse_input(&self, h_prev: &Tensor, embedded: &Tensor) -> CResult<Tensor> {
        self.w_k.forward(&Tensor::cat(&[h_prev, embedded], 2)?)
    }

    /// The depth's input sequence: its future tokens `z = W_k[h_prev ;
    /// Embed(x_t^[k])]` (Eq. 6), then the context it attends (see
    /// [`McpChain::context`]). Training passes the context; inference has it
    /// in the depth's KV cache and passes none.
    pub fn sequence(&self, h_prev: &Tensor, embedded: &Tensor, context: Option<&Tensor>) -> CResult<Tensor> {
        let z = self.fuse_input(h_prev, embedded)?; // (B, N, D)
        match context {
            Some(c) => Tensor::cat(&[&z, c], 1),
            None => Ok(z),
        }
    }
}

/// RoPE of an MCP depth's future tokens: the video positions of `frames`
/// frames from `first_frame`, offset by `shift = k·M` frames (the depth
/// predicts frame j + k·M in the slot of frame j).
pub fn future_rope(
    cfg: &ModelConfig,
    frames: usize,
    grid: (usize, usize),
    first_frame: usize,
    shift: usize,
    device: &Device,
) -> CResult<RopeTable> {
    let pos = Positions::video(frames, grid.0, grid.1, (first_frame + shift) as f64);
    RopeTable::new(&pos, cfg.head_dim(), cfg.rope_theta, device)
}

/// What every depth of a training chain shares: the text, the context's
/// modulation and RoPE (after the future tokens), the mask and recomputation.
#[derive(Clone, Copy, Debug)]
pub struct ChainInputs<'a> {
    pub text: crate::layers::BlocksText<'a>,
    /// The context `(B, L_ctx, D)` ([`McpChain::context`]).
    pub context: &'a Tensor,
    pub m_context: &'a TokenMod,
    pub rope_context: &'a RopeTable,
    pub mask: Option<&'a crate::mask::AttnMask>,
    pub recompute: Option<&'a RecomputeGrads>,
}

/// One depth's own inputs: its embedded noisy target `(B, N, D)`, their
/// modulation and their RoPE ([`future_rope`]).
#[derive(Clone, Debug)]
pub struct DepthInput {
    pub embedded: Tensor,
    pub m: TokenMod,
    pub rope: RopeTable,
}

/// The fusion MLP and the chain of depths.
#[derive(Clone, Debug)]
pub struct McpChain {
    pub fuser: FusionMlp,
    pub depths: Vec<McpDepth>,
    pub fusion_layers: Vec<usize>,
}

impl McpChain {
    /// `vb` is the model root. Depth blocks are built like any block; the
    /// model copies the backbone's last blocks into them afterwards when
    /// `init_from_backbone` (see `WanModel::new`).
    pub fn new(cfg: &ModelConfig, vb: &ParamBuilder) -> Result<Self> {
        let d = cfg.dim;
        let fuser = FusionMlp::new(cfg.mcp.fusion_layers.len(), d, &vb.pp("mcp_hidden_fuser"))?;
        let mut depths = Vec::with_capacity(cfg.mcp.depths);
        for k in 0..cfg.mcp.depths {
            let w_k =
                Linear::with_init(2 * d, d, Init::Normal(MCP_PROJ_INIT_STD), &vb.pp("mcp_input_projections").pp(k))?;
            let bvb = vb.pp("mcp_blocks").pp(k);
            let blocks = (0..cfg.mcp.blocks_per_depth)
                .map(|j| WanBlock::new(d, cfg.ffn_dim, cfg.heads, cfg.eps, cfg.has_text(), &bvb.pp(j)))
                .collect::<Result<Vec<_>>>()?;
            depths.push(McpDepth { w_k, blocks });
        }
        Ok(Self { fuser, depths, fusion_layers: cfg.mcp.fusion_layers.clone() })
    }

    /// The context the depths attend after their future tokens, in the
    /// training sequence and in the inference cache alike: the fused clean
    /// video features (Eq. 5 over the clean video positions), then the
    /// backbone's final-layer action states (either may be absent: a commit
    /// of actions alone, a video-only model, but not both).
    pub fn context(fused_clean_video: Option<&Tensor>, final_actions: Option<&Tensor>) -> CResult<Tensor> {
        match (fused_clean_video, final_actions) {
            (Some(v), Some(a)) => Tensor::cat(&[v, a], 1),
            (Some(t), None) | (None, Some(t)) => Ok(t.clone()),
            (None, None) => candle_core::bail!("MCP context: neither video features nor action states"),
        }
    }

    /// The causal chain (Eq. 6–7) over the first `inputs.len()` depths:
    /// depth k runs its blocks over `[W_k[h^(k−1) ; Embed(x_t^[k])] | context]`
    /// and hands its outputs at the future positions, h^k, to depth k+1;
    /// `h0` is the fused main-model features of the noisy video (h^0).
    /// Returns h^1, h^2, … `(B, N, D)`, one per input.
    pub fn forward(&self, h0: &Tensor, inputs: &[DepthInput], shared: &ChainInputs<'_>) -> CResult<Vec<Tensor>> {
        if inputs.len() > self.depths.len() {
            candle_core::bail!("MCP chain: {} depth inputs for {} depths", inputs.len(), self.depths.len());
        }
        let mut h_prev = h0.clone();
        let mut out = Vec::with_capacity(inputs.len());
        for (depth, input) in self.depths.iter().zip(inputs) {
            let n = input.embedded.dims()[1];
            let seq = depth.sequence(&h_prev, &input.embedded, Some(shared.context))?;
            let m = TokenMod::cat(&[&input.m, shared.m_context])?;
            let rope = RopeTable::cat(&[&input.rope, shared.rope_context])?;
            let inp = BlockInputs { text: shared.text, m: &m, rope: &rope, mask: shared.mask, consts: None };
            let run = StackRun { recompute: shared.recompute, ..StackRun::default() };
            h_prev = run_blocks(&depth.blocks, &seq, &inp, &run)?.hidden.narrow(1, 0, n)?;
            out.push(h_prev.clone());
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn shift_pads_with_the_last_frame_and_marks_it_invalid() {
        let s = ChunkShift { depth: 2, chunk_size: 2, frames: 6 };
        assert_eq!(s.shift(), 4);
        assert_eq!(s.source_frames(), vec![4, 5, 5, 5, 5, 5]);
        assert_eq!(s.valid(), vec![true, true, false, false, false, false]);
        assert_eq!(s.valid_frames(), 2);
        // frames hold their own index: shifted frame j holds min(j+4, 5)
        let x = Tensor::arange(0f32, 6.0, &Device::Cpu).unwrap().reshape((1, 1, 6, 1, 1)).unwrap();
        let y = s.apply(&x).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(y, vec![4.0, 5.0, 5.0, 5.0, 5.0, 5.0]);
        let all_pad = ChunkShift { depth: 3, chunk_size: 4, frames: 8 };
        assert_eq!(all_pad.valid_frames(), 0);
    }
}
