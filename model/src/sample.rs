//! Inference (paper §3.5; DESIGN §3 "Inference"): autoregressive generation
//! over chunks with a KV cache of the clean context, in the two modes the
//! same checkpoint supports.
//!
//! The sequence is the training one, grown chunk by chunk. Clean tokens
//! (video block `2c`, action block `2c+1`) never attend noisy ones, so their
//! hidden states — and every block's keys/values — do not depend on what is
//! being denoised: computing them once, when a chunk is committed, and
//! caching them is exact. A denoising pass then runs only the noisy chunk's
//! tokens, attending `[cache ; themselves]` under the training mask rules
//! (noisy→clean `b_k < b_q`, noisy→noisy `b_k == b_q`, `|b_q − b_k| ≤ window`).
//!
//! - [`Mode::Standard`] (zero-overhead): the MCP modules are not used; each
//!   trajectory of `steps` Euler steps on the s_main schedule produces one
//!   chunk, which is then committed (one clean pass at t = 0).
//! - [`Mode::Parallel`]: in the same trajectory the depth-1 MCP module
//!   denoises chunk i+1 from the main pass's fused features (Eq. 5–6):
//!   `z = W_1[fuser(h_l…) ; Embed(x^{i+1}_t)]`, RoPE frame offset +M, through
//!   the depth's blocks with their own KV cache of the context (fused clean
//!   video features and backbone final-layer action states, as in training),
//!   then the shared head. Both chunks are committed, so one main-model
//!   trajectory advances two chunks.
//!
//! World-action mode: when the model has an action stream and no actions
//! are given, the actions are generated too, as a world action model does
//! (paper §3.4, two stages: video dynamics, then actions by inverse
//! dynamics). After each chunk's video is committed, its noisy action tokens
//! (block `2c+1`, which see the clean video of chunk c) are denoised by the
//! main model in a trajectory of their own on the action schedule
//! (`action_shift`), then committed, so later chunks see them as context;
//! the context's actions are decoded the same way, chunk by chunk.
//!
//! Every pass goes through the training path ([`run_blocks`]: the fused
//! kernels and the flash attention on CUDA), with the new tokens' queries
//! attending `[cache ; themselves]` under the training mask rules; the cache
//! holds `(B, L, H, Dh)` keys/values in the model's dtype on its device.
//!
//! Text CFG (optional): `v = v_u + s·(v_c − v_u)`, the unconditional branch
//! seeing the model's null text embedding ([`WanModel::null_text`]: zeros
//! unless one is given; training's text dropout uses the same one),
//! projected like any text. Both branches run as one doubled batch, each with its own cache
//! (the clean context's hidden states depend on the text through
//! cross-attention), so CFG is exactly two independent full recomputes.
//!
//! ```no_run
//! # use nf_model::{ModelConfig, WanModel, sample::*};
//! # fn main() -> nf_model::Result<()> {
//! # let model = WanModel::init(&ModelConfig::tiny(), 0, candle_core::DType::F32, &candle_core::Device::Cpu)?;
//! # let (context, text, actions): (candle_core::Tensor, candle_core::Tensor, candle_core::Tensor) = todo!();
//! let cfg = SampleConfig { chunk_size: 2, steps: 8, mode: Mode::Parallel, ..SampleConfig::default() };
//! let cond = Conditioning { text: Some(text), actions: Some(actions) };
//! let out = generate(&model, &cfg, &context, &cond, 6)?; // 6 chunks after the context
//! assert_eq!(out.counts.trajectories, 3);
//! # Ok(()) }
//! ```

use std::sync::Arc;

use candle_core::{DType, Result as CResult, Tensor};

use crate::error::{expect_shape, ModelError, Result};
use crate::layers::{
    run_blocks, unpatchify, BlockConsts, BlockInputs, BlocksText, GroupMap, HeadTime, KeyValue, Positions, RopeTable,
    StackRun, TimeCond, TokenMod, WanBlock,
};
use crate::mask::{frame_tags, AttnMask};
use crate::mcp::{future_rope, McpChain};
use crate::model::WanModel;
use crate::rng::Rng;
use crate::schedule::{euler_sigmas, TIMESTEP_SCALE};

mod cache;
mod generate;
mod graphed;
mod settings;
mod world_action;
use cache::Cache;
pub use generate::{generate, generate_timed, load_for_inference, strip_mcp, RolloutTimes};
pub use settings::{Conditioning, Generated, Mode, PassCounts, SampleConfig, SAMPLE_ACTION_NOISE, SAMPLE_NOISE};

/// What a rollout makes once per block and every pass reads, for the main
/// blocks and (parallel mode) the depth-1 MCP blocks: the projected text's
/// cross-attention keys/values `(bx, L_text, H, Dh)` (`[cond ; uncond]` with
/// CFG; a model with text) and the blocks' packed parameters. A field of its
/// own, so a pass can read it while it holds a cache mutably.
#[derive(Debug)]
struct PerBlock {
    text_kv: Option<(Vec<KeyValue>, Vec<KeyValue>)>,
    consts: (Vec<BlockConsts>, Vec<BlockConsts>),
}

impl PerBlock {
    /// What the main stack or, with `mcp`, the depth-1 MCP stack reads.
    fn inputs<'a>(&'a self, mcp: bool, m: &'a TokenMod, rope: &'a RopeTable, mask: &'a AttnMask) -> BlockInputs<'a> {
        let text = match &self.text_kv {
            Some((main, depth1)) => BlocksText::PerBlock(if mcp { depth1 } else { main }),
            None => BlocksText::None,
        };
        let c = if mcp { &self.consts.1 } else { &self.consts.0 };
        BlockInputs { text, consts: (!c.is_empty()).then_some(c.as_slice()), m, rope, mask: Some(mask) }
    }
}

/// One time conditioning `(1, 6, D)` as the compact modulation of `n`
/// tokens in each of `bx` rows: one group.
fn one_group(proj: &Tensor, bx: usize, n: usize) -> CResult<TokenMod> {
    let (_, six, d) = proj.dims3()?;
    TokenMod::uniform(proj.unsqueeze(1)?.broadcast_as((bx, 1, six, d))?.contiguous()?, n)
}

/// Broadcasts per-row conditioning `(1, …)` over `(bx, n, …)` tokens.
fn expand(t: &Tensor, bx: usize, n: usize) -> CResult<Tensor> {
    let mut shape = vec![bx, n];
    shape.extend(&t.dims()[1..]);
    t.unsqueeze(1)?.broadcast_as(shape)?.contiguous()
}

/// What every denoising pass of a trajectory shares: the noisy chunk's (or,
/// world-action mode, its actions') RoPE and mask over the cache, and the
/// MCP depth's (parallel mode); built once per trajectory, not per Euler step.
#[derive(Debug)]
struct PassInputs {
    /// (committed video frames, main cache tokens, actions) it was built for.
    at: (usize, usize, bool),
    rope: RopeTable,
    mask: AttnMask,
    mcp: Option<(RopeTable, AttnMask)>,
    /// The noisy chunk's one modulation group of n tokens.
    groups: Arc<GroupMap>,
}

/// Where a rollout's actions come from.
#[derive(Debug)]
enum Actions {
    /// A video-only model.
    None,
    /// Given `(B, F_a, A, action_dim)` for every committed frame (action-conditioned rollout).
    Given(Tensor),
    /// Generated chunk by chunk (world-action mode).
    Generated,
}

/// The state of one rollout: caches, committed frames, pass counters.
#[derive(Debug)]
pub struct Rollout<'a> {
    model: &'a WanModel,
    cfg: SampleConfig,
    /// Samples B (the CFG branches double it to `bx`).
    batch: usize,
    bx: usize,
    height: usize,
    width: usize,
    /// The text's keys/values and the packed parameters, per block.
    per_block: PerBlock,
    actions: Actions,
    main: Cache,
    /// The depth-1 MCP blocks' cache of the context (parallel mode only).
    mcp: Option<Cache>,
    /// Latent frames of video committed, and of actions (they differ only
    /// inside a world-action step, between a chunk's video and its actions).
    video_frames: usize,
    action_frames: usize,
    counts: PassCounts,
    peak_cache_bytes: usize,
    pass_inputs: Option<PassInputs>,
    /// Why a trajectory's CUDA graph could not be recorded (later ones then
    /// run from the host).
    graph_error: Option<String>,
    clean_video: TimeCond,
    clean_action: Option<TimeCond>,
}

impl<'a> Rollout<'a> {
    /// An empty rollout of `batch` samples of `height × width` latents.
    pub fn new(
        model: &'a WanModel,
        cfg: &SampleConfig,
        cond: &Conditioning,
        batch: usize,
        height: usize,
        width: usize,
    ) -> Result<Self> {
        let mc = &model.cfg;
        cfg.validate(mc)?;
        let (ph, pw) = (mc.patch[1], mc.patch[2]);
        if batch == 0 || height == 0 || width == 0 || !height.is_multiple_of(ph) || !width.is_multiple_of(pw) {
            return Err(ModelError::Input(format!(
                "latent grid {height}×{width} (batch {batch}) must be non-empty and divisible by the patch {ph}×{pw}"
            )));
        }
        let cfg_on = cfg.cfg_scale.is_some();
        let bx = batch * if cfg_on { 2 } else { 1 };
        if let (Some(t), true) = (&cond.text, mc.has_text()) {
            expect_shape("text", t.dims(), &[batch, mc.text_len, mc.text_dim])?;
        }
        let text = match (model.project_text(cond.text.as_ref())?, &cond.text) {
            (Some(c), Some(raw)) if cfg_on => {
                let null = model.null_text_embedding()?.to_dtype(raw.dtype())?.to_device(raw.device())?; // (L_text, text_dim)
                let null = null.unsqueeze(0)?.broadcast_as(raw.shape())?.contiguous()?; // (B, L_text, text_dim)
                let u = model.project_text(Some(&null))?.expect("text model");
                Some(Tensor::cat(&[c, u], 0)?) // (2B, L_text, D)
            }
            (p, _) => p,
        }
        .map(|t| t.detach());
        let text_kv = match &text {
            None => None,
            Some(t) => {
                let per = |blocks: &[WanBlock]| -> Result<Vec<KeyValue>> {
                    let kvs = blocks.iter().map(|b| b.text_keys_values(t)).collect::<CResult<Vec<_>>>()?;
                    Ok(kvs.into_iter().flatten().map(|kv| kv.detach()).collect())
                };
                let mcp = match (&model.mcp, cfg.mode) {
                    (Some(chain), Mode::Parallel) => per(&chain.depths[0].blocks)?,
                    _ => vec![],
                };
                Some((per(&model.blocks)?, mcp))
            }
        };
        let pack = |blocks: &[WanBlock]| blocks.iter().map(|b| b.consts(bx)).collect::<CResult<Vec<_>>>();
        let consts = (
            pack(&model.blocks)?,
            match (&model.mcp, cfg.mode) {
                (Some(chain), Mode::Parallel) => pack(&chain.depths[0].blocks)?,
                _ => vec![],
            },
        );
        let actions = match (&cond.actions, mc.has_actions()) {
            (Some(a), true) => {
                let d = a.dims();
                if d.len() != 4 || d[0] != batch || d[2] != mc.actions_per_frame || d[3] != mc.action_dim {
                    return Err(ModelError::Shape {
                        tensor: "actions".into(),
                        expected: format!("[{batch}, F, {}, {}]", mc.actions_per_frame, mc.action_dim),
                        actual: format!("{d:?}"),
                    });
                }
                Actions::Given(a.to_device(model.device())?)
            }
            (None, true) => Actions::Generated,
            (Some(_), false) => {
                return Err(ModelError::Input("actions given but the model is video-only (action_dim = 0)".into()))
            }
            (None, false) => Actions::None,
        };
        let detach = |t: TimeCond| TimeCond { temb: t.temb.detach(), proj: t.proj.detach() };
        let clean_video = detach(model.condition_embedder.time(&[0.0])?);
        let clean_action = model.condition_embedder_action.as_ref().map(|e| e.time(&[0.0])).transpose()?.map(detach);
        Ok(Self {
            model,
            cfg: cfg.clone(),
            batch,
            bx,
            height,
            width,
            per_block: PerBlock { text_kv, consts },
            actions,
            main: Cache::default(),
            mcp: (cfg.mode == Mode::Parallel).then(Cache::default),
            video_frames: 0,
            action_frames: 0,
            counts: PassCounts::default(),
            peak_cache_bytes: 0,
            pass_inputs: None,
            graph_error: None,
            clean_video,
            clean_action,
        })
    }

    pub fn counts(&self) -> PassCounts {
        self.counts
    }

    /// Chunks of video in the cache (context and committed generated chunks).
    pub fn committed_chunks(&self) -> usize {
        self.video_frames / self.cfg.chunk_size
    }

    /// Tokens in the main cache (after window eviction).
    pub fn cache_tokens(&self) -> usize {
        self.main.tags.len()
    }

    /// Bytes of keys/values held now (main and MCP caches, text excluded).
    pub fn cache_bytes(&self) -> usize {
        self.main.bytes() + self.mcp.as_ref().map_or(0, Cache::bytes)
    }

    /// The most [`Self::cache_bytes`] held after any commit so far.
    pub fn peak_cache_bytes(&self) -> usize {
        self.peak_cache_bytes
    }

    /// Bytes of the text's cached cross-attention keys/values.
    pub fn text_cache_bytes(&self) -> usize {
        self.per_block.text_kv.as_ref().map_or(0, |(a, b)| a.iter().chain(b).map(KeyValue::bytes).sum())
    }

    /// Why a trajectory's CUDA graph could not be recorded, if one could not.
    pub fn graph_error(&self) -> Option<&str> {
        self.graph_error.as_deref()
    }

    /// Whether the actions are generated (world-action mode).
    pub fn generates_actions(&self) -> bool {
        matches!(self.actions, Actions::Generated)
    }

    fn grid(&self) -> (usize, usize) {
        let p = &self.model.cfg.patch;
        (self.height / p[1], self.width / p[2])
    }

    fn chunk_shape(&self, frames: usize) -> [usize; 5] {
        [self.batch, self.model.cfg.latent_channels, frames, self.height, self.width]
    }

    fn action_chunk_shape(&self) -> [usize; 4] {
        let mc = &self.model.cfg;
        [self.batch, self.cfg.chunk_size, mc.actions_per_frame, mc.action_dim]
    }

    /// Both CFG branches see the same latents.
    fn dup(&self, x: &Tensor) -> CResult<Tensor> {
        if self.bx == self.batch {
            Ok(x.clone())
        } else {
            Tensor::cat(&[x, x], 0)
        }
    }

    /// `v_u + s·(v_c − v_u)` over the doubled batch, or `v` without CFG.
    fn guide(&self, v: Tensor) -> CResult<Tensor> {
        match self.cfg.cfg_scale {
            None => Ok(v),
            Some(s) => {
                let (c, u) = (v.narrow(0, 0, self.batch)?, v.narrow(0, self.batch, self.batch)?);
                u.clone() + ((c - u)? * s)?
            }
        }
    }

    /// Keyed standard normals of `shape` (`[B, …]`): sample b draws with key
    /// `[tag, first_sample + b, chunk]`.
    fn keyed_noise(&self, tag: u64, chunk: usize, shape: &[usize]) -> Result<Tensor> {
        let per: usize = shape[1..].iter().product();
        let mut v = Vec::with_capacity(self.batch * per);
        for b in 0..self.batch {
            let mut rng = Rng::keyed(self.cfg.seed, &[tag, self.cfg.first_sample + b as u64, chunk as u64]);
            v.extend(rng.normals_f32(per));
        }
        Ok(Tensor::from_vec(v, shape, self.model.device())?)
    }

    /// Initial noise `(B, C, M, H, W)` of chunk `chunk`, keyed by sample and chunk.
    pub fn initial_noise(&self, chunk: usize) -> Result<Tensor> {
        self.keyed_noise(SAMPLE_NOISE, chunk, &self.chunk_shape(self.cfg.chunk_size))
    }

    /// Initial noise `(B, M, A, action_dim)` of chunk `chunk`'s actions (world-action mode).
    pub fn initial_action_noise(&self, chunk: usize) -> Result<Tensor> {
        self.keyed_noise(SAMPLE_ACTION_NOISE, chunk, &self.action_chunk_shape())
    }

    /// Commits clean chunks `x0 (B, C, n·M, H, W)` after the committed ones,
    /// with their given actions (action-conditioned rollout); in world-action
    /// mode the video only (its actions follow by [`Self::commit_actions`]).
    pub fn commit(&mut self, x0: &Tensor) -> Result<()> {
        let mc = &self.model.cfg;
        let m = self.cfg.chunk_size;
        let d = x0.dims();
        if d.len() != 5
            || d[0] != self.batch
            || d[1] != mc.latent_channels
            || d[3] != self.height
            || d[4] != self.width
            || d[2] == 0
            || !d[2].is_multiple_of(m)
        {
            return Err(ModelError::Shape {
                tensor: "committed chunks".into(),
                expected: format!(
                    "[{}, {}, n·M (M = {m}), {}, {}]",
                    self.batch, mc.latent_channels, self.height, self.width
                ),
                actual: format!("{d:?}"),
            });
        }
        if self.action_frames != self.video_frames {
            return Err(ModelError::Input(format!(
                "committing video frames {}.. before the actions of frames {}..{} (world-action mode commits a chunk's actions first)",
                self.video_frames, self.action_frames, self.video_frames
            )));
        }
        let (f, f0) = (d[2], self.video_frames);
        let given = match &self.actions {
            Actions::Given(a) => {
                if a.dims()[1] < f0 + f {
                    return Err(ModelError::Input(format!(
                        "actions cover {} frames but committing frames {f0}..{} needs them (action-conditioned rollout)",
                        a.dims()[1],
                        f0 + f
                    )));
                }
                Some(a.narrow(1, f0, f)?)
            }
            _ => None,
        };
        self.commit_tokens(Some(x0), given.as_ref())
    }

    /// One clean pass (t = 0) of video `x0` (frames from the committed
    /// video's end) and actions `a0` (frames from the committed actions'
    /// end) through the main blocks, whose keys/values join the cache; in
    /// parallel mode also through the depth-1 MCP blocks (the context of
    /// [`McpChain::context`]: fused clean-video features, final-layer action
    /// states), for the MCP cache.
    fn commit_tokens(&mut self, x0: Option<&Tensor>, a0: Option<&Tensor>) -> Result<()> {
        let model = self.model;
        let mc = &model.cfg;
        let m = self.cfg.chunk_size;
        let (gh, gw) = self.grid();
        let hw = gh * gw;
        let (bx, dev) = (self.bx, model.device().clone());

        let (mut hidden, mut mods, mut pos, mut tags) = (vec![], vec![], vec![], vec![]);
        let (f0, fa0) = (self.video_frames, self.action_frames);
        let fv = x0.map_or(0, |x| x.dims()[2]);
        if let Some(x0) = x0 {
            hidden.push(model.embed_video(&self.dup(x0)?)?); // (bx, fv·hw, D)
            mods.push(one_group(&self.clean_video.proj, bx, fv * hw)?);
            pos.push(Positions::video(fv, gh, gw, f0 as f64));
            tags.extend(frame_tags(f0..f0 + fv, hw, m, false, false));
        }
        let fa = a0.map_or(0, |a| a.dims()[1]);
        let na = fa * mc.actions_per_frame;
        if let (Some(a0), Some(ca)) = (a0, &self.clean_action) {
            hidden.push(model.embed_actions(&self.dup(a0)?)?); // (bx, fa·A, D)
            mods.push(one_group(&ca.proj, bx, na)?);
            pos.push(Positions::actions(fa, mc.actions_per_frame, fa0 as f64));
            tags.extend(frame_tags(fa0..fa0 + fa, mc.actions_per_frame, m, true, false));
        }
        let x = Tensor::cat(&hidden, 1)?; // (bx, L_new, D)
        let mods = TokenMod::cat(&mods.iter().collect::<Vec<_>>())?;
        let pos = Positions::concat(&pos.iter().collect::<Vec<_>>());
        let rope = RopeTable::new(&pos, mc.head_dim(), mc.rope_theta, &dev)?;
        let mask = self.main.mask(&tags, self.cfg.window, &dev);
        let chain = model.mcp.as_ref().filter(|_| self.mcp.is_some());
        let collect = match (chain, x0) {
            (Some(c), Some(_)) => c.fusion_layers.clone(),
            _ => vec![],
        };
        let inp = self.per_block.inputs(false, &mods, &rope, &mask);
        let run = StackRun { past: self.main.past(), collect: &collect, keep_kv: true, ..Default::default() };
        let out = run_blocks(&model.blocks, &x, &inp, &run)?;
        self.counts.main_commit += 1;

        if let (Some(chain), Some(cache)) = (chain, self.mcp.as_mut()) {
            let nv = fv * hw;
            let fused = match x0 {
                Some(_) => Some(
                    chain
                        .fuser
                        .forward(&out.collected.iter().map(|c| c.narrow(1, 0, nv)).collect::<CResult<Vec<_>>>()?)?,
                ),
                None => None,
            };
            let final_actions = (na > 0).then(|| out.hidden.narrow(1, nv, na)).transpose()?;
            let ctx = McpChain::context(fused.as_ref(), final_actions.as_ref())?;
            let mmask = cache.mask(&tags, self.cfg.window, &dev);
            let inp = self.per_block.inputs(true, &mods, &rope, &mmask);
            let run = StackRun { past: cache.past(), keep_kv: true, ..Default::default() };
            let mout = run_blocks(&chain.depths[0].blocks, &ctx, &inp, &run)?;
            cache.append(mout.kv, tags.clone())?;
            self.counts.mcp_commit += 1;
        }
        self.main.append(out.kv, tags)?;
        self.video_frames += fv;
        self.action_frames += fa;
        if !self.generates_actions() {
            self.action_frames = self.video_frames; // given with the video, or none
        }
        // Every later query (the next noisy video or actions, its MCP tokens, later commits) has
        // block ≥ 2·(first chunk without committed actions).
        let next = 2 * (self.action_frames / m) as i64;
        self.main.evict(next, self.cfg.window)?;
        if let Some(c) = self.mcp.as_mut() {
            c.evict(next, self.cfg.window)?;
        }
        self.peak_cache_bytes = self.peak_cache_bytes.max(self.cache_bytes());
        Ok(())
    }

    /// The velocity of the next chunk (index = committed chunks) at noise
    /// level `sigma` from its noisy latents `x (B, C, M, H, W)`, attending the
    /// cache; with `x_next` (parallel mode) also the depth-1 MCP velocity of
    /// the chunk after it. Returns `(v, v_next)`, f32, CFG applied.
    pub fn velocity(&mut self, x: &Tensor, x_next: Option<&Tensor>, sigma: f64) -> Result<(Tensor, Option<Tensor>)> {
        let two = self.check_pass(x, x_next)?;
        let tc = self.time_condition(sigma)?;
        let (v, v_next) = self.pass(x, x_next, &tc, two)?;
        self.counts.main_denoise += 1;
        self.counts.mcp_denoise += v_next.is_some() as usize;
        Ok((v, v_next))
    }

    /// Checks a denoising pass's inputs (see [`Self::velocity`]); whether
    /// it runs the depth-1 MCP pass too.
    fn check_pass(&self, x: &Tensor, x_next: Option<&Tensor>) -> Result<bool> {
        let model = self.model;
        let shape = self.chunk_shape(self.cfg.chunk_size);
        expect_shape("noisy chunk", x.dims(), &shape)?;
        let chain = match (x_next, &self.mcp, &model.mcp) {
            (None, _, _) => None,
            (Some(xn), Some(_), Some(chain)) => {
                expect_shape("next noisy chunk", xn.dims(), &shape)?;
                Some(chain)
            }
            _ => return Err(ModelError::Input("a next chunk (MCP) was given outside parallel mode".into())),
        };
        if self.action_frames != self.video_frames {
            return Err(ModelError::Input(format!(
                "denoising the video of frames {}.. before the actions of frames {}..{} are committed",
                self.video_frames, self.action_frames, self.video_frames
            )));
        }
        Ok(chain.is_some())
    }

    /// The time conditioning of a denoising pass at noise level `sigma`.
    fn time_condition(&self, sigma: f64) -> CResult<TimeCond> {
        let tc = self.model.condition_embedder.time(&[TIMESTEP_SCALE * sigma])?;
        Ok(TimeCond { temb: tc.temb.detach(), proj: tc.proj.detach() })
    }

    /// One denoising pass of [`Self::velocity`] (shapes checked there) at
    /// time conditioning `tc`; with `two`, the depth-1 MCP pass on
    /// `x_next` too. Counts nothing: a CUDA-graph replay
    /// ([`graphed`]) runs it once to record and many times to replay.
    fn pass(
        &mut self,
        x: &Tensor,
        x_next: Option<&Tensor>,
        tc: &TimeCond,
        two: bool,
    ) -> Result<(Tensor, Option<Tensor>)> {
        let model = self.model;
        let mc = &model.cfg;
        let m = self.cfg.chunk_size;
        let chain = model.mcp.as_ref().filter(|_| two);
        let f0 = self.video_frames;
        let (gh, gw) = self.grid();
        let n = m * gh * gw;
        let (bx, dev) = (self.bx, model.device().clone());
        let (c, h, w) = (mc.latent_channels, self.height, self.width);
        let (ph, pw) = (mc.patch[1], mc.patch[2]);

        let at = (f0, self.main.tags.len(), false);
        if self.pass_inputs.as_ref().is_none_or(|p| p.at != at || (chain.is_some() && p.mcp.is_none())) {
            let tags = frame_tags(f0..f0 + m, gh * gw, m, false, true);
            let rope = RopeTable::new(&Positions::video(m, gh, gw, f0 as f64), mc.head_dim(), mc.rope_theta, &dev)?;
            let mcp = match (&self.mcp, chain) {
                (Some(cache), Some(_)) => Some((
                    future_rope(mc, m, (gh, gw), f0, m, &dev)?, // depth 1: the chunk after, +M frames
                    cache.mask(&tags, self.cfg.window, &dev),
                )),
                _ => None,
            };
            let mask = self.main.mask(&tags, self.cfg.window, &dev);
            let groups = GroupMap::new(vec![n], &dev);
            self.pass_inputs = Some(PassInputs { at, rope, mask, mcp, groups });
        }
        let p = self.pass_inputs.as_ref().expect("built above");
        // the chunk's tokens are one modulation group; its map (and the device
        // copies it makes) is the trajectory's, so a recorded pass uploads nothing
        let mods = TokenMod::new(expand(&tc.proj, bx, 1)?, p.groups.clone()); // (bx, 1, 6, D)
        let temb = HeadTime { temb: expand(&tc.temb, bx, 1)?, groups: p.groups.clone() }; // (bx, 1, D)

        // --- main model on chunk i
        let collect = chain.map(|c| c.fusion_layers.clone()).unwrap_or_default();
        let tokens = model.embed_video(&self.dup(x)?)?; // (bx, n, D)
        let inp = self.per_block.inputs(false, &mods, &p.rope, &p.mask);
        let run = StackRun { past: self.main.past_for(n)?, collect: &collect, ..Default::default() };
        let out = run_blocks(&model.blocks, &tokens, &inp, &run)?;
        let v = unpatchify(&model.head.video(&out.hidden, &temb)?, c, m, h, w, ph, pw)?.to_dtype(DType::F32)?.detach();

        // --- depth-1 MCP on chunk i+1, from the fused features of chunk i (Eq. 5–6)
        let v_next = match (chain, x_next, &p.mcp) {
            (Some(chain), Some(xn), Some((rope_z, mmask))) if self.mcp.is_some() => {
                let fused = chain.fuser.forward(&out.collected)?; // h^0 (bx, n, D)
                let depth = &chain.depths[0];
                let z = depth.sequence(&fused, &model.embed_video(&self.dup(xn)?)?, None)?; // (bx, n, D)
                let cache = self.mcp.as_mut().expect("matched above");
                let inp = self.per_block.inputs(true, &mods, rope_z, mmask);
                let run = StackRun { past: cache.past_for(n)?, ..Default::default() };
                let mout = run_blocks(&depth.blocks, &z, &inp, &run)?;
                let vn = unpatchify(&model.head.video(&mout.hidden, &temb)?, c, m, h, w, ph, pw)?
                    .to_dtype(DType::F32)?
                    .detach();
                Some(vn)
            }
            _ => None,
        };
        let v_next = v_next.map(|vn| self.guide(vn)).transpose()?;
        let v = self.guide(v)?;
        Ok((v, v_next))
    }

    /// One denoising trajectory from the keyed initial noise: chunk i (=
    /// committed chunks) and, when `two`, chunk i+1 by the MCP. Euler on the
    /// s_main sigmas, `x += v·(σ_next − σ)`. Nothing is committed.
    pub fn denoise(&mut self, two: bool) -> Result<(Tensor, Option<Tensor>)> {
        let i = self.committed_chunks();
        let mut x = self.initial_noise(i)?;
        let mut xn = if two { Some(self.initial_noise(i + 1)?) } else { None };
        let sig = euler_sigmas(self.cfg.shift, self.cfg.steps);
        let graphs = self.graphs_wanted();
        let mut replay = None;
        for s in 0..self.cfg.steps {
            let (v, vn) = if graphs && self.graph_error.is_none() {
                self.replayed_velocity(&mut replay, &x, xn.as_ref(), sig[s])?
            } else {
                self.velocity(&x, xn.as_ref(), sig[s])?
            };
            let dt = sig[s + 1] - sig[s];
            x = (x + (v * dt)?)?;
            if let (Some(a), Some(b)) = (&xn, vn) {
                xn = Some((a + (b * dt)?)?);
            }
        }
        self.counts.trajectories += 1;
        self.counts.chunks += 1 + two as usize;
        Ok((x, xn))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn plans_cover_the_chunks() {
        let mut c = SampleConfig::default();
        assert_eq!(c.plan(3), vec![1, 1, 1]);
        c.mode = Mode::Parallel;
        assert_eq!(c.plan(4), vec![2, 2]);
        assert_eq!(c.plan(5), vec![2, 2, 1]);
        assert_eq!(c.plan(1), vec![1]);
    }

    #[test]
    fn cache_and_velocities_hold_no_graph() {
        // Regression: the cache kept each pass's autograd graph alive (the
        // weights are Vars), so memory grew by every intermediate of every pass.
        let cfg = crate::ModelConfig::tiny();
        let model = WanModel::init(&cfg, 0, DType::F32, &Device::Cpu).unwrap();
        let dev = Device::Cpu;
        let cond = Conditioning {
            text: Some(Tensor::zeros((1, cfg.text_len, cfg.text_dim), DType::F32, &dev).unwrap()),
            actions: Some(Tensor::zeros((1, 8, cfg.actions_per_frame, cfg.action_dim), DType::F32, &dev).unwrap()),
        };
        let sc = SampleConfig { mode: Mode::Parallel, cfg_scale: Some(2.0), ..SampleConfig::default() };
        let mut r = Rollout::new(&model, &sc, &cond, 1, 4, 4).unwrap();
        r.commit(&Tensor::zeros((1, 4, 2, 4, 4), DType::F32, &dev).unwrap()).unwrap();
        let x = r.initial_noise(1).unwrap();
        let (v, vn) = r.velocity(&x, Some(&x), 0.5).unwrap();
        assert!(!v.track_op() && !vn.unwrap().track_op());
        for c in [&r.main, r.mcp.as_ref().unwrap()] {
            assert!(c.kv.iter().all(|kv| !kv.k.track_op() && !kv.v.track_op()));
        }
        let (main_text, mcp_text) = r.per_block.text_kv.as_ref().unwrap();
        assert_eq!(
            (main_text.len(), mcp_text.len()),
            (cfg.layers, cfg.mcp.blocks_per_depth),
            "text keys/values per block"
        );
        assert!(main_text.iter().chain(mcp_text).all(|kv| !kv.k.track_op() && !kv.v.track_op()));
    }
}
