//! FLOP count of one training step, main model and MCP chain separately.
//!
//! Counted: every matmul as `2·m·n·k` (linears, attention scores and
//! values). Attention is counted dense (`4·L²·D` per self-attention), which
//! is what the materialised path computes; `mask_density` < 1 counts only
//! the allowed pairs, for a kernel that skips masked tiles. Norms,
//! activations and the loss are ignored (<1% at these widths). A training
//! step is 3× the forward (backward = 2× forward).

use serde::Serialize;

use crate::config::ModelConfig;

/// Token counts of one training sample.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct SampleTokens {
    /// Video tokens of one copy, F·h·w.
    pub video: usize,
    /// Action tokens of one copy, F·A.
    pub action: usize,
    /// Text tokens.
    pub text: usize,
}

impl SampleTokens {
    pub fn new(cfg: &ModelConfig, frames: usize, height: usize, width: usize) -> Self {
        Self {
            video: frames * (height / cfg.patch[1]) * (width / cfg.patch[2]),
            action: if cfg.has_actions() { frames * cfg.actions_per_frame } else { 0 },
            text: if cfg.has_text() { cfg.text_len } else { 0 },
        }
    }
    /// Main-model sequence length 2·(video + action).
    pub fn seq_len(&self) -> usize {
        2 * (self.video + self.action)
    }
}

/// Forward FLOPs per sample.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct StepFlops {
    pub main_forward: f64,
    pub mcp_forward: f64,
}

impl StepFlops {
    pub fn main_training(&self) -> f64 {
        3.0 * self.main_forward
    }
    pub fn mcp_training(&self) -> f64 {
        3.0 * self.mcp_forward
    }
    pub fn training(&self) -> f64 {
        self.main_training() + self.mcp_training()
    }
    /// (main + MCP) / main: the FLOP ratio MCP adds.
    pub fn mcp_ratio(&self) -> f64 {
        (self.main_forward + self.mcp_forward) / self.main_forward
    }
}

/// Forward FLOPs of one Wan block over `l` tokens with `lt` text tokens.
pub fn block_forward(cfg: &ModelConfig, l: usize, lt: usize, mask_density: f64) -> f64 {
    let (l, lt, d, ff) = (l as f64, lt as f64, cfg.dim as f64, cfg.ffn_dim as f64);
    let self_attn = 4.0 * 2.0 * l * d * d + 4.0 * l * l * d * mask_density;
    let cross = if cfg.has_text() { 2.0 * 2.0 * l * d * d + 2.0 * 2.0 * lt * d * d + 4.0 * l * lt * d } else { 0.0 };
    let ffn = 2.0 * 2.0 * l * d * ff;
    self_attn + cross + ffn
}

/// FLOPs of a training sample of the given token counts.
pub fn step_flops(cfg: &ModelConfig, t: &SampleTokens, mask_density: f64) -> StepFlops {
    let d = cfg.dim as f64;
    let l = t.seq_len();
    let (nv, na) = (t.video as f64, t.action as f64);
    let lin = |rows: f64, i: f64, o: f64| 2.0 * rows * i * o;
    let pd = cfg.patch_dim() as f64;
    let embed = lin(2.0 * nv, pd, d)
        + lin(2.0 * na, cfg.action_dim as f64, d)
        + if cfg.has_text() { lin(t.text as f64, cfg.text_dim as f64, d) + lin(t.text as f64, d, d) } else { 0.0 };
    let heads = lin(nv, d, pd) + lin(na, d, cfg.action_dim as f64);
    let blocks = cfg.layers as f64 * block_forward(cfg, l, t.text, mask_density);
    let main_forward = embed + heads + blocks;
    let mcp_forward = if cfg.mcp_enabled() {
        let nf = cfg.mcp.fusion_layers.len() as f64;
        let fuser = lin(2.0 * nv, nf * d, d) + lin(2.0 * nv, d, d);
        let per_depth = lin(nv, pd, d)
            + lin(nv, 2.0 * d, d)
            + cfg.mcp.blocks_per_depth as f64 * block_forward(cfg, l, t.text, mask_density)
            + lin(nv, d, pd);
        fuser + cfg.mcp.depths as f64 * per_depth
    } else {
        0.0
    };
    StepFlops { main_forward, mcp_forward }
}

/// Forward FLOPs of one block over `lq` new tokens attending `lk` keys
/// (cache and themselves) with `lt` text tokens: an inference pass.
pub fn block_forward_cached(cfg: &ModelConfig, lq: usize, lk: usize, lt: usize) -> f64 {
    let (lq, lk, d) = (lq as f64, lk as f64, cfg.dim as f64);
    // as block_forward at l = lq, with the attention products over lk keys;
    // the text keys/values are projected once per rollout, not per pass
    let dense = block_forward(cfg, lq as usize, lt, 0.0);
    let text_kv = if cfg.has_text() { 2.0 * 2.0 * lt as f64 * d * d } else { 0.0 };
    dense - text_kv + 4.0 * lq * lk * d
}

/// FLOPs of a rollout's denoising passes: the main model's per video chunk
/// and, in parallel mode, the depth-1 MCP module's beside it, with `cache`
/// tokens in view.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct PassFlops {
    pub main: f64,
    pub mcp: f64,
}

impl PassFlops {
    /// r = MCP pass / main pass.
    pub fn ratio(&self) -> f64 {
        self.mcp / self.main
    }

    /// The parallel-over-standard speedup FLOPs allow: two chunks for
    /// (1 + r) of one chunk's passes, `2/(1 + r)` (commits left out).
    pub fn parallel_bound(&self) -> f64 {
        2.0 / (1.0 + self.ratio())
    }
}

/// [`PassFlops`] of one sample's denoising pass over a chunk of `chunk_tokens`
/// video tokens with `cache_tokens` cached.
pub fn denoise_pass_flops(cfg: &ModelConfig, chunk_tokens: usize, cache_tokens: usize) -> PassFlops {
    let d = cfg.dim as f64;
    let n = chunk_tokens as f64;
    let lt = if cfg.has_text() { cfg.text_len } else { 0 };
    let lin = |rows: f64, i: f64, o: f64| 2.0 * rows * i * o;
    let pd = cfg.patch_dim() as f64;
    let block = block_forward_cached(cfg, chunk_tokens, cache_tokens + chunk_tokens, lt);
    let main = lin(n, pd, d) + cfg.layers as f64 * block + lin(n, d, pd);
    let mcp = if cfg.mcp_enabled() {
        let nf = cfg.mcp.fusion_layers.len() as f64;
        lin(n, nf * d, d) + lin(n, d, d) // fuser
            + lin(n, pd, d) + lin(n, 2.0 * d, d) // embed, W_1
            + cfg.mcp.blocks_per_depth as f64 * block
            + lin(n, d, pd)
    } else {
        0.0
    };
    PassFlops { main, mcp }
}

/// Query × key tile of the flash kernel's forward (`kernels/flash_attn.cu`:
/// 16 rows a warp × 4 warps, 64 keys): a tile with any allowed pair is
/// computed whole, one with none is skipped.
pub const FLASH_TILE: (usize, usize) = (64, 64);

/// The share of `tile`-sized query × key tiles of `mask` that hold at least
/// one allowed pair: what a kernel that skips dead tiles computes of the
/// dense attention.
pub fn live_tile_density(mask: &crate::mask::BlockMask, len: usize, tile: (usize, usize)) -> f64 {
    let (tq, tk) = (len.div_ceil(tile.0), len.div_ceil(tile.1));
    let mut live = 0usize;
    for i in 0..tq {
        for j in 0..tk {
            let rows = i * tile.0..((i + 1) * tile.0).min(len);
            let any = rows.clone().any(|q| (j * tile.1..((j + 1) * tile.1).min(len)).any(|k| mask.get(q, k)));
            live += any as usize;
        }
    }
    // the covered area over the dense one (edge tiles are partial)
    live as f64 * (tile.0 * tile.1) as f64 / (len * len) as f64
}

/// FLOPs the step executes rather than the model's dense count: attention
/// over the live tiles of the training mask at chunk size `m` and `window`
/// only (the main sequence's mask, used for the MCP blocks too, whose
/// sequences have the same length and block structure), and only the MCP
/// depths that have frames at this M (depth k needs k·M < F; the others are
/// skipped).
pub fn executed_step_flops(
    cfg: &ModelConfig,
    frames: usize,
    height: usize,
    width: usize,
    m: usize,
    window: usize,
) -> StepFlops {
    let t = SampleTokens::new(cfg, frames, height, width);
    let hw = (height / cfg.patch[1]) * (width / cfg.patch[2]);
    let layout = crate::mask::SequenceLayout {
        frames,
        video_per_frame: hw,
        actions_per_frame: if cfg.has_actions() { cfg.actions_per_frame } else { 0 },
    };
    let mask = crate::mask::BlockMask::training(&layout, m, window);
    let density = live_tile_density(&mask, layout.len(), FLASH_TILE).min(1.0);
    let full = step_flops(cfg, &t, density);
    let depths = cfg.mcp.depths.max(1);
    let active = (1..=cfg.mcp.depths).filter(|k| k * m < frames).count();
    StepFlops { main_forward: full.main_forward, mcp_forward: full.mcp_forward * active as f64 / depths as f64 }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn small_preset_counts() {
        let cfg = ModelConfig::small();
        let t = SampleTokens::new(&cfg, 8, 24, 20);
        assert_eq!(t.video, 8 * 12 * 10);
        assert_eq!(t.seq_len(), 2176);
        let f = step_flops(&cfg, &t, 1.0);
        // 12 main blocks vs 9 MCP blocks over the same length: ratio a bit under 1.75
        assert!(f.mcp_ratio() > 1.6 && f.mcp_ratio() < 1.8, "{}", f.mcp_ratio());
        let mut off = cfg.clone();
        off.mcp.depths = 0;
        assert_eq!(step_flops(&off, &t, 1.0).mcp_forward, 0.0);
        assert_eq!(step_flops(&off, &t, 1.0).main_forward, f.main_forward);
    }

    #[test]
    fn executed_flops_skip_dead_tiles_and_empty_depths() {
        let cfg = ModelConfig::preset("small").unwrap();
        let dense = step_flops(&cfg, &SampleTokens::new(&cfg, 8, 24, 20), 1.0);
        let e2 = executed_step_flops(&cfg, 8, 24, 20, 2, 64);
        let e4 = executed_step_flops(&cfg, 8, 24, 20, 4, 64);
        // block-causal: about half the tiles are dead, so less than dense, more than the FFN-only floor
        assert!(e2.main_forward < dense.main_forward && e2.main_forward > 0.7 * dense.main_forward, "{e2:?} {dense:?}");
        // M = 2: all 3 depths have frames (2, 4, 6 < 8); M = 4: only depth 1 (4 < 8, 8 is not)
        assert!((e2.mcp_forward / dense.mcp_forward - e2.main_forward / dense.main_forward).abs() < 0.05);
        assert!(e4.mcp_forward < 0.4 * dense.mcp_forward, "{e4:?}");
        // a fully allowed mask counts every tile
        let layout = crate::mask::SequenceLayout { frames: 2, video_per_frame: 40, actions_per_frame: 0 };
        let all = crate::mask::BlockMask::from_tags(&layout.tags(2), &layout.tags(2), 64);
        let d = live_tile_density(&all, layout.len(), (64, 64));
        assert!((1.0..1.3).contains(&d), "{d}");
    }
}
