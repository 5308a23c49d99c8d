//! The Next Forcing training objective (paper Eq. 9–12; DESIGN §3 "Loss"):
//!
//! `L = L_video + L_action + Σ_k w_k · L_k^MCP`, each term the per-frame
//! weighted MSE on the flow-matching velocity, averaged over valid elements.
//!
//! The main pass runs the teacher-forced sequence
//! `[noisy video | clean video | noisy action | clean action]` through the
//! backbone under the block mask; the MCP chain then denoises the video
//! shifted k·M frames ahead from the backbone's fused features (Eq. 5–6).
//!
//! Two switches of the post-training recipe (DESIGN §8), both off by
//! default: `text_dropout` swaps a drawn sample's text for the model's null
//! text embedding ([`WanModel::null_text`], zeros unless given), and
//! `action_channels` marks the real action channels: the others are zeroed
//! in the input and left out of the action loss, which is normalised per
//! frame by the count of real channels.

use candle_core::{DType, Device, Result as CResult, Tensor};
use serde::{Deserialize, Serialize};

use crate::config::ObjectiveConfig;
use crate::draws::{Batch, BatchDims, NoiseDraw, StepDraws};
use crate::error::Result;
use crate::layers::{
    run_blocks, unpatchify, BlockInputs, BlocksText, ConditionEmbedder, HeadTime, Positions, RopeTable, StackOut,
    StackRun, TokenMod,
};
use crate::mask::{AttnMask, SequenceLayout};
use crate::mcp::{future_rope, ChainInputs, ChunkShift, DepthInput, McpChain};
use crate::model::WanModel;
use crate::ops;
use crate::schedule::{Schedule, Schedules};

/// The loss terms of one step, as differentiable scalars.
#[derive(Clone, Debug)]
pub struct Losses {
    pub video: Tensor,
    pub action: Option<Tensor>,
    /// `L_k^MCP`, k = 1..K (unweighted); 0 for a depth with no valid frame.
    pub mcp: Vec<Tensor>,
    /// Whether depth k had valid frames this step (k·M < F); an inactive
    /// depth's 0 is "not measured", not a loss of 0.
    pub mcp_active: Vec<bool>,
    pub total: Tensor,
    /// Parameter gradients of checkpointed blocks (`objective.recompute`).
    pub recomputed: Option<crate::recompute::RecomputeGrads>,
}

impl Losses {
    /// Gradients of `total` for every parameter, including those of blocks
    /// whose activations were recomputed (use this, not `total.backward()`).
    /// The graph is released as the backward goes (vendored candle's
    /// `backward_release`): each node's saved activations are freed once its
    /// backward has run, as PyTorch frees them, instead of all staying alive
    /// until the losses are dropped. So a `Losses` is backpropagated once
    /// (a second call is an error); its values stay readable.
    pub fn backward(&self) -> CResult<candle_core::backprop::GradStore> {
        let mut g = self.total.backward_release()?;
        if let Some(r) = &self.recomputed {
            r.merge_into(&mut g)?;
        }
        Ok(g)
    }

    /// [`Self::backward`] that reports each variable's gradient as soon as
    /// it is final (vendored candle's `backward_release_with`), with the
    /// gradient in the store: `on_final(id, store)` may take it out. A
    /// checkpointed block's parameters are reported after the block's
    /// recomputed backward, their gradients moved into the store first.
    /// The same gradients, bit for bit, as [`Self::backward`]; what
    /// `on_final` leaves in the store is returned.
    pub fn backward_with(
        &self,
        on_final: &mut dyn FnMut(candle_core::TensorId, &mut candle_core::backprop::GradStore) -> CResult<()>,
    ) -> CResult<candle_core::backprop::GradStore> {
        let recomputed = self.recomputed.clone();
        let mut report = |id, g: &mut candle_core::backprop::GradStore| {
            if let Some(r) = &recomputed {
                r.move_into(id, g)?;
            }
            on_final(id, g)
        };
        let mut g = self.total.backward_release_with(&mut report)?;
        if let Some(r) = &self.recomputed {
            r.merge_into(&mut g)?; // a gradient no node reported (none, when every block's tensors are listed)
        }
        Ok(g)
    }
}

/// The loss terms as numbers.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LossValues {
    pub video: f64,
    pub action: Option<f64>,
    pub mcp: Vec<f64>,
    pub total: f64,
    /// See [`Losses::mcp_active`] (empty = all active, for older records).
    #[serde(default)]
    pub mcp_active: Vec<bool>,
}

impl Losses {
    pub fn values(&self) -> CResult<LossValues> {
        self.pending_values().read()
    }

    /// The loss scalars detached from the graph, to read later: the trainer
    /// issues the backward first and reads them once the device has run it
    /// (no wait between the forward and the backward).
    pub fn pending_values(&self) -> PendingValues {
        PendingValues {
            video: self.video.detach(),
            action: self.action.as_ref().map(Tensor::detach),
            mcp: self.mcp.iter().map(Tensor::detach).collect(),
            total: self.total.detach(),
            mcp_active: self.mcp_active.clone(),
        }
    }
}

/// [`Losses`]' scalars without their graph ([`Losses::pending_values`]).
#[derive(Clone, Debug)]
pub struct PendingValues {
    video: Tensor,
    action: Option<Tensor>,
    mcp: Vec<Tensor>,
    total: Tensor,
    mcp_active: Vec<bool>,
}

impl PendingValues {
    /// The values as numbers: one transfer from the device (f64, exact for
    /// the f32 and bf16 scalars the objective makes).
    pub fn read(&self) -> CResult<LossValues> {
        let mut all: Vec<&Tensor> = vec![&self.video, &self.total];
        all.extend(self.action.as_ref());
        all.extend(self.mcp.iter());
        let flat = all.iter().map(|t| t.to_dtype(DType::F64)?.reshape(1)).collect::<CResult<Vec<_>>>()?;
        let v = Tensor::cat(&flat, 0)?.to_vec1::<f64>()?;
        let (video, total) = (v[0], v[1]);
        let rest = &v[2..];
        let (action, mcp) = match self.action {
            Some(_) => (Some(rest[0]), rest[1..].to_vec()),
            None => (None, rest.to_vec()),
        };
        Ok(LossValues { video, action, mcp, total, mcp_active: self.mcp_active.clone() })
    }
}

/// Per-(sample, frame) values as a tensor broadcastable over a stream:
/// `(B, 1, F, 1, 1)` for video, `(B, F, 1, 1)` for actions.
fn per_frame(values: Vec<f32>, dims: &BatchDims, video: bool, device: &Device) -> CResult<Tensor> {
    let (b, f) = (dims.batch, dims.frames);
    if video {
        Tensor::from_vec(values, (b, 1, f, 1, 1), device)
    } else {
        Tensor::from_vec(values, (b, f, 1, 1), device)
    }
}

/// `x_σ = (1−σ̃)·x0 + σ̃·ε` and the target `v = ε − x0`, with σ̃ per frame.
fn noise(x0: &Tensor, d: &NoiseDraw, sched: &Schedule, dims: &BatchDims, video: bool) -> CResult<(Tensor, Tensor)> {
    let sig: Vec<f32> = d.ids.iter().map(|&i| sched.sigma(i) as f32).collect();
    let sigma = per_frame(sig, dims, video, x0.device())?;
    let eps = d.noise.to_dtype(x0.dtype())?;
    let xt = (x0.broadcast_mul(&(1.0 - &sigma)?)? + eps.broadcast_mul(&sigma)?)?;
    let target = (eps - x0)?;
    Ok((xt, target))
}

/// Per-frame loss weights of a draw (× the valid mask), as a tensor.
fn weights(
    d: &NoiseDraw,
    sched: &Schedule,
    dims: &BatchDims,
    video: bool,
    valid: Option<&[bool]>,
    device: &Device,
) -> CResult<Tensor> {
    let f = dims.frames;
    let w: Vec<f32> = d
        .ids
        .iter()
        .enumerate()
        .map(|(i, &id)| if valid.is_none_or(|v| v[i % f]) { sched.weight(id) as f32 } else { 0.0 })
        .collect();
    per_frame(w, dims, video, device)
}

/// Time conditioning of a stream from per-(sample, frame) timesteps: the
/// head's `temb (B, F, D)` and the block modulation (`(B, F, 6, D)`), both
/// per frame, over the same groups of `pf` tokens.
fn stream_time(
    emb: &ConditionEmbedder,
    t: &[f64],
    dims: &BatchDims,
    per_frame: usize,
) -> CResult<(HeadTime, TokenMod)> {
    let tc = emb.time(t)?;
    let (b, f) = (dims.batch, dims.frames);
    let d = tc.temb.dims()[1];
    let proj = TokenMod::uniform(tc.proj.reshape((b, f, 6, d))?, per_frame)?;
    Ok((HeadTime { temb: tc.temb.reshape((b, f, d))?, groups: proj.groups.clone() }, proj))
}

/// The action stream of a training sequence: its head's time embedding, the
/// velocity target, the draw (for the loss weights) and the real-channel mask.
struct ActionStream {
    temb: HeadTime,
    target: Tensor,
    draw: NoiseDraw,
    channel_mask: Option<Tensor>,
}

/// A step's teacher-forced sequence and what its losses read.
struct TrainSequence {
    dims: BatchDims,
    layout: SequenceLayout,
    /// Token grid (h, w) of a latent frame.
    grid: (usize, usize),
    /// The clean latents, f32.
    x0: Tensor,
    /// `(B, L, D)` embedded tokens.
    x: Tensor,
    mods: TokenMod,
    rope: RopeTable,
    mask: AttnMask,
    /// The projected text (with text dropout applied).
    text: Option<Tensor>,
    temb_video: HeadTime,
    video_target: Tensor,
    actions: Option<ActionStream>,
}

/// The objective: its config and schedules.
#[derive(Clone, Debug)]
pub struct Objective {
    pub cfg: ObjectiveConfig,
    pub schedules: Schedules,
}

impl Objective {
    pub fn new(cfg: &ObjectiveConfig) -> Self {
        Self { cfg: cfg.clone(), schedules: Schedules::new(cfg) }
    }

    /// The batch's text with every sample that `drop` marks replaced by the
    /// model's null text embedding (the others untouched, bit for bit).
    fn dropped_text(model: &WanModel, text: &Tensor, drop: &[bool]) -> Result<Tensor> {
        let null = model.null_text_embedding()?.to_dtype(text.dtype())?.to_device(text.device())?.unsqueeze(0)?; // (1, L_text, text_dim)
        let rows = drop
            .iter()
            .enumerate()
            .map(|(i, &dropped)| if dropped { Ok(null.clone()) } else { text.narrow(0, i, 1) })
            .collect::<CResult<Vec<_>>>()?;
        Ok(Tensor::cat(&rows, 0)?) // (B, L_text, text_dim)
    }

    /// `(1, 1, 1, action_dim)` 1/0 per channel (`action_channels`), or None
    /// when every channel is real.
    fn action_channel_mask(&self, action_dim: usize, device: &Device) -> CResult<Option<Tensor>> {
        if self.cfg.action_channels.is_empty() {
            return Ok(None);
        }
        let mut m = vec![0u8; action_dim];
        for &c in &self.cfg.action_channels {
            m[c] = 1;
        }
        Tensor::from_vec(m, (1, 1, 1, action_dim), device).map(Some)
    }

    /// Draws for a step (see [`StepDraws::sample`]).
    pub fn sample_draws(
        &self,
        model: &WanModel,
        dims: &BatchDims,
        seed: u64,
        step: u64,
        first_sample: u64,
    ) -> Result<StepDraws> {
        let key = crate::draws::DrawKey { seed, step, first_sample };
        StepDraws::sample(&model.cfg, &self.cfg, &self.schedules, dims, key, model.device())
    }

    /// Every loss term for one batch and its draws: Eq. 11,
    /// `L = L_video + L_action + Σ_k w_k · L_k^MCP`.
    pub fn forward_train(&self, model: &WanModel, batch: &Batch, draws: &StepDraws) -> Result<Losses> {
        self.cfg.validate(&model.cfg)?;
        let dims = batch.dims(&model.cfg)?;
        draws.validate(&model.cfg, &self.cfg, &dims)?;
        let seq = self.sequence(model, batch, draws, &dims)?;
        let blocks = self.cfg.recompute == crate::config::Recompute::Blocks;
        if model.gather.is_some() && !blocks {
            return Err(crate::ModelError::Config(format!(
                "a model with gathered (sharded) blocks needs objective.recompute = \"blocks\", not {:?}: \
                 a block's gathered parameters are dropped after its forward and gathered again by its \
                 recomputed backward",
                self.cfg.recompute
            )));
        }
        if model.gather.is_some() && self.cfg.recompute_every != 1 {
            return Err(crate::ModelError::Config(format!(
                "a model with gathered (sharded) blocks recomputes every block: objective.recompute_every = {} \
                 would keep a gathered block's activations, and with them its dropped parameters",
                self.cfg.recompute_every
            )));
        }
        let recomputed = blocks.then(|| {
            crate::recompute::RecomputeGrads::with_gather(model.gather.clone()).every(self.cfg.recompute_every)
        });

        // the main pass, under the teacher-forcing mask
        let collect: Vec<usize> = model.mcp.as_ref().map(|c| c.fusion_layers.clone()).unwrap_or_default();
        let text = seq.text.as_ref().map_or(BlocksText::None, BlocksText::Shared);
        let inp = BlockInputs { text, m: &seq.mods, rope: &seq.rope, mask: Some(&seq.mask), consts: None };
        let run = StackRun { collect: &collect, recompute: recomputed.as_ref(), ..Default::default() };
        let main = run_blocks(&model.blocks, &seq.x, &inp, &run)?;

        let video = self.video_loss(model, &seq, &main.hidden, draws)?;
        let action = seq.actions.as_ref().map(|a| self.action_loss(model, &seq, a, &main.hidden)).transpose()?;
        let mcp = match &model.mcp {
            Some(chain) => self.mcp_losses(model, chain, &seq, &main, draws, recomputed.as_ref())?,
            None => vec![],
        };

        let mut total = video.clone();
        if let Some(a) = &action {
            total = (total + a)?;
        }
        for (l, w) in mcp.iter().zip(&self.cfg.mcp_loss_weights) {
            total = (total + (l * *w)?)?;
        }
        let mcp_active = (1..=mcp.len()).map(|k| k * draws.chunk_size < dims.frames).collect();
        Ok(Losses { video, action, mcp, mcp_active, total, recomputed })
    }

    /// The clean copy of the video the main model sees as history: the
    /// ground truth at t = 0, or — noisy-history augmentation (DESIGN §8,
    /// drawn with probability `objective.history_prob` in [`StepDraws`]) —
    /// the latents re-noised at the history draw's timesteps. Returns the
    /// copy and its per-(sample, frame) timesteps.
    fn history(&self, x0: &Tensor, draws: &StepDraws, dims: &BatchDims) -> CResult<(Tensor, Vec<f64>)> {
        let sched = &self.schedules.video;
        Ok(match &draws.history {
            Some(h) => (noise(x0, h, sched, dims, true)?.0, h.ids.iter().map(|&i| sched.timestep(i)).collect()),
            None => (x0.clone(), vec![0.0; dims.batch * dims.frames]),
        })
    }

    /// The teacher-forced sequence `[noisy video | clean video | noisy
    /// action | clean action]` with its modulation, RoPE, mask and text, and
    /// the targets of its streams.
    fn sequence(&self, model: &WanModel, batch: &Batch, draws: &StepDraws, dims: &BatchDims) -> Result<TrainSequence> {
        let cfg = &model.cfg;
        let dev = model.device().clone();
        let s = &self.schedules;
        let (b, f) = (dims.batch, dims.frames);
        let grid = (dims.height / cfg.patch[1], dims.width / cfg.patch[2]);
        let hw = grid.0 * grid.1;
        let a_pf = if cfg.has_actions() { cfg.actions_per_frame } else { 0 };
        let layout = SequenceLayout { frames: f, video_per_frame: hw, actions_per_frame: a_pf };

        // video: noisy current copy and the history copy. Noising, targets and
        // losses stay in f32 whatever the compute dtype; the embedders cast
        // their inputs to the model's dtype.
        let x0 = batch.latents.to_dtype(DType::F32)?;
        let (xt, v_target) = noise(&x0, &draws.video, &s.video, dims, true)?;
        let t_noisy: Vec<f64> = draws.video.ids.iter().map(|&i| s.video.timestep(i)).collect();
        let (x_clean, t_clean) = self.history(&x0, draws, dims)?;
        let ce = &model.condition_embedder;
        let (temb_nv, m_nv) = stream_time(ce, &t_noisy, dims, hw)?;
        let (_, m_cv) = stream_time(ce, &t_clean, dims, hw)?;
        let mut hidden = vec![model.embed_video(&xt)?, model.embed_video(&x_clean)?];
        let mut mods = vec![m_nv, m_cv];
        let pos_v = Positions::video(f, grid.0, grid.1, 0.0);
        let mut pos = vec![pos_v.clone(), pos_v.clone()];

        // actions: noisy and clean copies (actions get no history augmentation)
        let mut actions = None;
        let channel_mask = self.action_channel_mask(cfg.action_dim, &dev)?;
        if let (Some(a0), Some(ad), Some(ace)) = (&batch.actions, &draws.action, &model.condition_embedder_action) {
            let a0 = a0.to_dtype(DType::F32)?;
            // padding channels hold zeros, whatever the data says (LingBot-VA's
            // unused channels are zero in the data; the noise still covers them)
            let a0 = match &channel_mask {
                Some(mask) => mask.broadcast_as(a0.shape())?.where_cond(&a0, &a0.zeros_like()?)?,
                None => a0,
            };
            let (at, target) = noise(&a0, ad, &s.action, dims, false)?;
            let t_a: Vec<f64> = ad.ids.iter().map(|&i| s.action.timestep(i)).collect();
            let (temb, m_na) = stream_time(ace, &t_a, dims, a_pf)?;
            let (_, m_ca) = stream_time(ace, &vec![0.0; b * f], dims, a_pf)?;
            hidden.push(model.embed_actions(&at)?);
            hidden.push(model.embed_actions(&a0)?);
            mods.push(m_na);
            mods.push(m_ca);
            let pos_a = Positions::actions(f, a_pf, 0.0);
            pos.push(pos_a.clone());
            pos.push(pos_a);
            actions = Some(ActionStream { temb, target, draw: ad.clone(), channel_mask });
        }
        let x = Tensor::cat(&hidden, 1)?; // (B, L, D)
        let mods = TokenMod::cat(&mods.iter().collect::<Vec<_>>())?; // (B, G, 6, D), G = 2F (+ 2F with actions)
        let pos = Positions::concat(&pos.iter().collect::<Vec<_>>());
        let rope = RopeTable::new(&pos, cfg.head_dim(), cfg.rope_theta, &dev)?;
        let mask = AttnMask::training(&layout, draws.chunk_size, draws.window, &dev);
        let text = match (&batch.text, draws.text_drop.iter().any(|&d| d)) {
            (Some(t), true) => model.project_text(Some(&Self::dropped_text(model, t, &draws.text_drop)?))?,
            (t, _) => model.project_text(t.as_ref())?,
        };
        Ok(TrainSequence {
            dims: *dims,
            layout,
            grid,
            x0,
            x,
            mods,
            rope,
            mask,
            text,
            temb_video: temb_nv,
            video_target: v_target,
            actions,
        })
    }

    /// `L_video`: the noisy video positions' velocity against `ε − x0`.
    fn video_loss(&self, model: &WanModel, seq: &TrainSequence, h: &Tensor, draws: &StepDraws) -> Result<Tensor> {
        let (cfg, dims) = (&model.cfg, &seq.dims);
        let nv = seq.layout.video_tokens();
        let v_pred = model.head.video(&h.narrow(1, 0, nv)?, &seq.temb_video)?; // (B, Nv, C·ph·pw)
        let v_pred =
            unpatchify(&v_pred, dims.channels, dims.frames, dims.height, dims.width, cfg.patch[1], cfg.patch[2])?;
        let w_v = weights(&draws.video, &self.schedules.video, dims, true, None, model.device())?;
        Ok(ops::weighted_mse(&v_pred, &seq.video_target, &w_v, (dims.batch * dims.video_elems()) as f64)?)
    }

    /// `L_action`: the noisy action positions (inverse dynamics), over the
    /// real channels only when `action_channels` marks them.
    fn action_loss(&self, model: &WanModel, seq: &TrainSequence, a: &ActionStream, h: &Tensor) -> Result<Tensor> {
        let (nv, na) = (seq.layout.video_tokens(), seq.layout.action_tokens());
        let a_pred = model.head.action(&h.narrow(1, 2 * nv, na)?, &a.temb)?; // (B, Na, action_dim)
        let a_pred = a_pred.reshape(a.target.dims())?;
        let w_a = weights(&a.draw, &self.schedules.action, &seq.dims, false, None, model.device())?;
        Ok(match &a.channel_mask {
            None => ops::weighted_mse(&a_pred, &a.target, &w_a, a.target.elem_count() as f64)?,
            // mean over the real channels only: Σ w·m·(p−t)² / (B·F·A·c)
            Some(mask) => {
                let real = self.cfg.action_channels.len();
                let count = (a.target.elem_count() / model.cfg.action_dim * real) as f64;
                let w_m = w_a.broadcast_mul(&mask.to_dtype(DType::F32)?)?; // (B, F, 1, action_dim)
                ops::weighted_mse(&a_pred, &a.target, &w_m, count)?
            }
        })
    }

    /// `L_k^MCP`, k = 1..K (Eq. 5–7): the chain over the depths with valid
    /// frames at this M (k·M < F), from the main pass's fused features;
    /// a depth whose every frame is padding, and every later one, gives 0.
    fn mcp_losses(
        &self,
        model: &WanModel,
        chain: &McpChain,
        seq: &TrainSequence,
        main: &StackOut,
        draws: &StepDraws,
        recompute: Option<&crate::recompute::RecomputeGrads>,
    ) -> Result<Vec<Tensor>> {
        let (cfg, dims, dev) = (&model.cfg, &seq.dims, model.device());
        let s = &self.schedules;
        let (f, hw) = (dims.frames, seq.layout.video_per_frame);
        let (nv, na) = (seq.layout.video_tokens(), seq.layout.action_tokens());
        let video_len = 2 * nv;
        let fused = chain
            .fuser
            .forward(&main.collected.iter().map(|c| c.narrow(1, 0, video_len)).collect::<CResult<Vec<_>>>()?)?; // (B, 2Nv, D)
        let actions_final = (na > 0).then(|| main.hidden.narrow(1, video_len, 2 * na)).transpose()?;
        let context = McpChain::context(Some(&fused.narrow(1, nv, nv)?), actions_final.as_ref())?;
        let m_context = seq.mods.narrow_groups(f, seq.mods.groups.groups() - f)?; // clean video + actions
        let rope_context = seq.rope.narrow(nv, seq.x.dims()[1] - nv)?;
        let active: Vec<ChunkShift> = (1..=chain.depths.len())
            .map(|k| ChunkShift { depth: k, chunk_size: draws.chunk_size, frames: f })
            .take_while(|shift| shift.valid_frames() > 0)
            .collect();
        let mut targets = Vec::with_capacity(active.len());
        let mut inputs = Vec::with_capacity(active.len());
        for shift in &active {
            let d = &draws.mcp[shift.depth - 1];
            let (xkt, k_target) = noise(&shift.apply(&seq.x0)?, d, &s.mcp, dims, true)?;
            let t_k: Vec<f64> = d.ids.iter().map(|&i| s.mcp.timestep(i)).collect();
            let (temb_k, m_k) = stream_time(&model.condition_embedder, &t_k, dims, hw)?;
            let rope_k = future_rope(cfg, f, seq.grid, 0, shift.shift(), dev)?;
            inputs.push(DepthInput { embedded: model.embed_video(&xkt)?, m: m_k, rope: rope_k });
            targets.push((k_target, temb_k));
        }
        let shared = ChainInputs {
            text: seq.text.as_ref().map_or(BlocksText::None, BlocksText::Shared),
            context: &context,
            m_context: &m_context,
            rope_context: &rope_context,
            mask: Some(&seq.mask),
            recompute,
        };
        let outs = chain.forward(&fused.narrow(1, 0, nv)?, &inputs, &shared)?;
        let mut losses = Vec::with_capacity(chain.depths.len());
        for ((shift, h_k), (k_target, temb_k)) in active.iter().zip(&outs).zip(&targets) {
            let d = &draws.mcp[shift.depth - 1];
            let pred = model.head.video(h_k, temb_k)?;
            let pred = unpatchify(&pred, dims.channels, f, dims.height, dims.width, cfg.patch[1], cfg.patch[2])?;
            let w_k = weights(d, &s.mcp, dims, true, Some(&shift.valid()), dev)?;
            let count = (dims.batch * shift.valid_frames() * dims.channels * dims.height * dims.width) as f64;
            losses.push(ops::weighted_mse(&pred, k_target, &w_k, count)?);
        }
        for _ in active.len()..chain.depths.len() {
            losses.push(Tensor::zeros((), DType::F32, dev)?);
        }
        Ok(losses)
    }
}
