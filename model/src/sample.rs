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

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Result as CResult, Tensor};

use crate::config::ModelConfig;
use crate::error::{expect_shape, ModelError, Result};
use crate::layers::{unpatchify, BlocksText, KeyValue, Positions, RopeTable, TimeCond, WanBlock};
use crate::mask::{BlockMask, TokenTag};
use crate::model::WanModel;
use crate::params::{ParamBuilder, ParamStore};
use crate::rng::Rng;
use crate::schedule::{euler_sigmas, TIMESTEP_SCALE};

mod settings;
pub use settings::{Conditioning, Generated, Mode, PassCounts, SampleConfig, SAMPLE_NOISE};

/// Keys/values of cached clean tokens, one entry per block, and their tags.
#[derive(Clone, Debug, Default)]
struct Cache {
    kv: Vec<KeyValue>,
    tags: Vec<TokenTag>,
}

impl Cache {
    fn past(&self) -> Option<&[KeyValue]> {
        (!self.tags.is_empty()).then_some(self.kv.as_slice())
    }

    /// Appends new keys/values, detached: the parameters are `Var`s, so
    /// every output records its graph, and a cache holding that graph would
    /// keep every intermediate of every pass alive.
    fn append(&mut self, kv: Vec<KeyValue>, tags: Vec<TokenTag>) -> CResult<()> {
        let kv: Vec<KeyValue> = kv.into_iter().map(|p| KeyValue { k: p.k.detach(), v: p.v.detach() }).collect();
        if self.tags.is_empty() {
            self.kv = kv;
        } else {
            self.kv = self.kv.iter().zip(&kv).map(|(a, b)| KeyValue::cat(&[a, b])).collect::<CResult<_>>()?;
        }
        self.tags.extend(tags);
        Ok(())
    }

    /// Drops tokens no future query can see: every later query has block
    /// ≥ `min_query_block`, and the window hides keys more than `window` below it.
    fn evict(&mut self, min_query_block: i64, window: usize) -> CResult<()> {
        let keep: Vec<u32> = (0..self.tags.len() as u32)
            .filter(|&j| min_query_block - self.tags[j as usize].block <= window as i64)
            .collect();
        if keep.len() == self.tags.len() {
            return Ok(());
        }
        let dev = self.kv[0].k.device().clone();
        let idx = Tensor::new(keep.as_slice(), &dev)?;
        for kv in &mut self.kv {
            *kv =
                KeyValue { k: kv.k.contiguous()?.index_select(&idx, 2)?, v: kv.v.contiguous()?.index_select(&idx, 2)? };
        }
        self.tags = keep.iter().map(|&j| self.tags[j as usize]).collect();
        Ok(())
    }
}

/// The cached text keys/values of a rollout (`Rollout::text_kv`) for the
/// main blocks or, with `mcp`, the depth-1 MCP blocks. A free function over
/// the field, so a commit can read it while it holds the MCP cache mutably.
fn text_of(kv: &Option<(Vec<KeyValue>, Vec<KeyValue>)>, mcp: bool) -> BlocksText<'_> {
    match kv {
        Some((main, depth1)) => BlocksText::PerBlock(if mcp { depth1 } else { main }),
        None => BlocksText::None,
    }
}

/// `blocks` over `x` with each block's self-attention also seeing `past[i]`;
/// returns the output and each block's new keys/values (the MCP depth's
/// counterpart of [`WanModel::run_blocks_cached`]).
fn run_blocks_past(
    blocks: &[WanBlock],
    x: &Tensor,
    text: BlocksText<'_>,
    m: &Tensor,
    rope: &RopeTable,
    mask: &Tensor,
    past: Option<&[KeyValue]>,
) -> CResult<(Tensor, Vec<KeyValue>)> {
    let mut h = x.clone();
    let mut kvs = Vec::with_capacity(blocks.len());
    for (i, block) in blocks.iter().enumerate() {
        let (out, kv) = block.forward(&h, text.block(i), m, rope, Some(mask), past.map(|p| &p[i]))?;
        h = out;
        kvs.push(kv);
    }
    Ok((h, kvs))
}

/// Broadcasts per-row conditioning `(1, …)` over `(bx, n, …)` tokens.
fn expand(t: &Tensor, bx: usize, n: usize) -> CResult<Tensor> {
    let mut shape = vec![bx, n];
    shape.extend(&t.dims()[1..]);
    t.unsqueeze(1)?.broadcast_as(shape)?.contiguous()
}

/// The state of one rollout: caches, committed chunks, pass counters.
#[derive(Debug)]
pub struct Rollout<'a> {
    model: &'a WanModel,
    cfg: SampleConfig,
    /// Samples B (the CFG branches double it to `bx`).
    batch: usize,
    bx: usize,
    height: usize,
    width: usize,
    /// The projected text's cross-attention keys/values `(bx, H, L_text, Dh)`
    /// (`[cond ; uncond]` with CFG), once per main block and per depth-1 MCP
    /// block (parallel mode): the text is the same in every pass.
    text_kv: Option<(Vec<KeyValue>, Vec<KeyValue>)>,
    /// Given actions `(B, F_a, A, action_dim)`.
    actions: Option<Tensor>,
    main: Cache,
    /// The depth-1 MCP blocks' cache of the context (parallel mode only).
    mcp: Option<Cache>,
    committed: usize,
    counts: PassCounts,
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
                    Ok(kvs.into_iter().flatten().map(|kv| KeyValue { k: kv.k.detach(), v: kv.v.detach() }).collect())
                };
                let mcp = match (&model.mcp, cfg.mode) {
                    (Some(chain), Mode::Parallel) => per(&chain.depths[0].blocks)?,
                    _ => vec![],
                };
                Some((per(&model.blocks)?, mcp))
            }
        };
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
                Some(a.to_device(model.device())?)
            }
            (None, true) => {
                return Err(ModelError::Input(format!(
                    "the model has an action stream [F, {}, {}] but no actions were given",
                    mc.actions_per_frame, mc.action_dim
                )))
            }
            (Some(_), false) => {
                return Err(ModelError::Input("actions given but the model is video-only (action_dim = 0)".into()))
            }
            (None, false) => None,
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
            text_kv,
            actions,
            main: Cache::default(),
            mcp: (cfg.mode == Mode::Parallel).then(Cache::default),
            committed: 0,
            counts: PassCounts::default(),
            clean_video,
            clean_action,
        })
    }

    pub fn counts(&self) -> PassCounts {
        self.counts
    }

    /// Chunks in the cache (context and committed generated chunks).
    pub fn committed_chunks(&self) -> usize {
        self.committed
    }

    /// Tokens in the main cache (after window eviction).
    pub fn cache_tokens(&self) -> usize {
        self.main.tags.len()
    }

    fn grid(&self) -> (usize, usize) {
        let p = &self.model.cfg.patch;
        (self.height / p[1], self.width / p[2])
    }

    fn chunk_shape(&self, frames: usize) -> [usize; 5] {
        [self.batch, self.model.cfg.latent_channels, frames, self.height, self.width]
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

    /// Initial noise `(B, C, M, H, W)` of chunk `chunk`, keyed by sample and chunk.
    pub fn initial_noise(&self, chunk: usize) -> Result<Tensor> {
        let shape = self.chunk_shape(self.cfg.chunk_size);
        let per: usize = shape[1..].iter().product();
        let mut v = Vec::with_capacity(self.batch * per);
        for b in 0..self.batch {
            let mut rng = Rng::keyed(self.cfg.seed, &[SAMPLE_NOISE, self.cfg.first_sample + b as u64, chunk as u64]);
            v.extend(rng.normals_f32(per));
        }
        Ok(Tensor::from_vec(v, shape.as_slice(), self.model.device())?)
    }

    /// Commits clean chunks `x0 (B, C, n·M, H, W)` after the committed ones:
    /// one clean pass (t = 0) of their video and given actions through the
    /// main blocks, whose keys/values join the cache; in parallel mode also
    /// through the depth-1 MCP blocks (fused clean-video features and
    /// final-layer action states), for the MCP cache.
    pub fn commit(&mut self, x0: &Tensor) -> Result<()> {
        let model = self.model;
        let mc = &model.cfg;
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
        let (f, f0) = (d[2], self.committed * m);
        let (gh, gw) = self.grid();
        let hw = gh * gw;
        let (bx, dev) = (self.bx, model.device().clone());
        let block = |frame: usize, action: bool| 2 * (frame / m) as i64 + action as i64;

        let mut hidden = vec![model.embed_video(&self.dup(x0)?)?]; // (bx, f·hw, D)
        let mut mods = vec![expand(&self.clean_video.proj, bx, f * hw)?];
        let mut pos = vec![Positions::video(f, gh, gw, f0 as f64)];
        let mut tags: Vec<TokenTag> = (f0..f0 + f)
            .flat_map(|fr| std::iter::repeat_n(TokenTag { block: block(fr, false), noisy: false }, hw))
            .collect();
        let na = match (&self.actions, &self.clean_action) {
            (Some(a), Some(ca)) => {
                let a_pf = mc.actions_per_frame;
                if a.dims()[1] < f0 + f {
                    return Err(ModelError::Input(format!(
                        "actions cover {} frames but committing frames {f0}..{} needs them (action-conditioned rollout)",
                        a.dims()[1],
                        f0 + f
                    )));
                }
                hidden.push(model.embed_actions(&self.dup(&a.narrow(1, f0, f)?)?)?); // (bx, f·A, D)
                mods.push(expand(&ca.proj, bx, f * a_pf)?);
                pos.push(Positions::actions(f, a_pf, f0 as f64));
                tags.extend(
                    (f0..f0 + f)
                        .flat_map(|fr| std::iter::repeat_n(TokenTag { block: block(fr, true), noisy: false }, a_pf)),
                );
                f * a_pf
            }
            _ => 0,
        };
        let x = Tensor::cat(&hidden, 1)?; // (bx, L_new, D)
        let mods = Tensor::cat(&mods, 1)?; // (bx, L_new, 6, D)
        let pos = Positions::concat(&pos.iter().collect::<Vec<_>>());
        let rope = RopeTable::new(&pos, mc.head_dim(), mc.rope_theta, &dev)?;
        let keys: Vec<TokenTag> = self.main.tags.iter().chain(&tags).copied().collect();
        let mask = BlockMask::from_tags(&tags, &keys, self.cfg.window).additive(&dev)?;
        let chain = model.mcp.as_ref().filter(|_| self.mcp.is_some());
        let collect = chain.map(|c| c.fusion_layers.clone()).unwrap_or_default();
        let (h, kvs, collected) = model.run_blocks_cached(
            &x,
            text_of(&self.text_kv, false),
            &mods,
            &rope,
            Some(&mask),
            self.main.past(),
            &collect,
        )?;
        self.counts.main_commit += 1;

        if let (Some(chain), Some(cache)) = (chain, self.mcp.as_mut()) {
            let nv = f * hw;
            let fused =
                chain.fuser.forward(&collected.iter().map(|c| c.narrow(1, 0, nv)).collect::<CResult<Vec<_>>>()?)?; // (bx, nv, D)
            let mut ctx = vec![fused];
            if na > 0 {
                ctx.push(h.narrow(1, nv, na)?); // final-layer action states (bx, na, D)
            }
            let ctx = Tensor::cat(&ctx, 1)?;
            let mkeys: Vec<TokenTag> = cache.tags.iter().chain(&tags).copied().collect();
            let mmask = BlockMask::from_tags(&tags, &mkeys, self.cfg.window).additive(&dev)?;
            let blocks = &chain.depths[0].blocks;
            let (_, mkv) =
                run_blocks_past(blocks, &ctx, text_of(&self.text_kv, true), &mods, &rope, &mmask, cache.past())?;
            cache.append(mkv, tags.clone())?;
            self.counts.mcp_commit += 1;
        }
        self.main.append(kvs, tags)?;
        self.committed += f / m;
        // Every later query (noisy chunk `committed`, its MCP tokens, later commits) has block ≥ 2·committed.
        let next = 2 * self.committed as i64;
        self.main.evict(next, self.cfg.window)?;
        if let Some(c) = self.mcp.as_mut() {
            c.evict(next, self.cfg.window)?;
        }
        Ok(())
    }

    /// The velocity of the next chunk (index = committed chunks) at noise
    /// level `sigma` from its noisy latents `x (B, C, M, H, W)`, attending the
    /// cache; with `x_next` (parallel mode) also the depth-1 MCP velocity of
    /// the chunk after it. Returns `(v, v_next)`, f32, CFG applied.
    pub fn velocity(&mut self, x: &Tensor, x_next: Option<&Tensor>, sigma: f64) -> Result<(Tensor, Option<Tensor>)> {
        let model = self.model;
        let mc = &model.cfg;
        let m = self.cfg.chunk_size;
        let shape = self.chunk_shape(m);
        expect_shape("noisy chunk", x.dims(), &shape)?;
        let chain = match (x_next, &self.mcp, &model.mcp) {
            (None, _, _) => None,
            (Some(xn), Some(_), Some(chain)) => {
                expect_shape("next noisy chunk", xn.dims(), &shape)?;
                Some(chain)
            }
            _ => return Err(ModelError::Input("a next chunk (MCP) was given outside parallel mode".into())),
        };
        let i = self.committed;
        let (gh, gw) = self.grid();
        let n = m * gh * gw;
        let (bx, dev) = (self.bx, model.device().clone());
        let (c, h, w) = (mc.latent_channels, self.height, self.width);
        let (ph, pw) = (mc.patch[1], mc.patch[2]);

        let tc = model.condition_embedder.time(&[TIMESTEP_SCALE * sigma])?;
        let mods = expand(&tc.proj, bx, n)?; // (bx, n, 6, D)
        let temb = expand(&tc.temb, bx, n)?; // (bx, n, D)
        let tags = vec![TokenTag { block: 2 * i as i64, noisy: true }; n];
        let mask_for = |cache: &Cache| -> CResult<Tensor> {
            let keys: Vec<TokenTag> = cache.tags.iter().chain(&tags).copied().collect();
            BlockMask::from_tags(&tags, &keys, self.cfg.window).additive(&dev)
        };

        // --- main model on chunk i
        let rope = RopeTable::new(&Positions::video(m, gh, gw, (i * m) as f64), mc.head_dim(), mc.rope_theta, &dev)?;
        let collect = chain.map(|c| c.fusion_layers.clone()).unwrap_or_default();
        let tokens = model.embed_video(&self.dup(x)?)?; // (bx, n, D)
        let (hid, _, collected) = model.run_blocks_cached(
            &tokens,
            text_of(&self.text_kv, false),
            &mods,
            &rope,
            Some(&mask_for(&self.main)?),
            self.main.past(),
            &collect,
        )?;
        self.counts.main_denoise += 1;
        let v = unpatchify(&model.head.video(&hid, &temb)?, c, m, h, w, ph, pw)?.to_dtype(DType::F32)?.detach();
        let v = self.guide(v)?;

        // --- depth-1 MCP on chunk i+1, from the fused features of chunk i (Eq. 5–6)
        let v_next = match (chain, x_next, &self.mcp) {
            (Some(chain), Some(xn), Some(cache)) => {
                let fused = chain.fuser.forward(&collected)?; // h_prev^0 (bx, n, D)
                let depth = &chain.depths[0];
                let z = depth.fuse_input(&fused, &model.embed_video(&self.dup(xn)?)?)?; // (bx, n, D)
                let rope_z = RopeTable::new(
                    &Positions::video(m, gh, gw, ((i + 1) * m) as f64),
                    mc.head_dim(),
                    mc.rope_theta,
                    &dev,
                )?;
                let (out, _) = run_blocks_past(
                    &depth.blocks,
                    &z,
                    text_of(&self.text_kv, true),
                    &mods,
                    &rope_z,
                    &mask_for(cache)?,
                    cache.past(),
                )?;
                self.counts.mcp_denoise += 1;
                let vn =
                    unpatchify(&model.head.video(&out, &temb)?, c, m, h, w, ph, pw)?.to_dtype(DType::F32)?.detach();
                Some(self.guide(vn)?)
            }
            _ => None,
        };
        Ok((v, v_next))
    }

    /// One denoising trajectory from the keyed initial noise: chunk i (=
    /// committed chunks) and, when `two`, chunk i+1 by the MCP. Euler on the
    /// s_main sigmas, `x += v·(σ_next − σ)`. Nothing is committed.
    pub fn denoise(&mut self, two: bool) -> Result<(Tensor, Option<Tensor>)> {
        let i = self.committed;
        let mut x = self.initial_noise(i)?;
        let mut xn = if two { Some(self.initial_noise(i + 1)?) } else { None };
        let sig = euler_sigmas(self.cfg.shift, self.cfg.steps);
        for s in 0..self.cfg.steps {
            let (v, vn) = self.velocity(&x, xn.as_ref(), sig[s])?;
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

/// Checks the context `(B, C, F_ctx, H, W)`: whole chunks, at least one.
fn check_context(cfg: &ModelConfig, m: usize, context: &Tensor) -> Result<()> {
    let d = context.dims();
    if d.len() != 5 || d[1] != cfg.latent_channels {
        return Err(ModelError::Shape {
            tensor: "context".into(),
            expected: format!("[B, C={}, F, H, W]", cfg.latent_channels),
            actual: format!("{d:?}"),
        });
    }
    if d[2] < m {
        return Err(ModelError::Input(format!(
            "the context has {} latent frames, shorter than one chunk of M = {m}",
            d[2]
        )));
    }
    if !d[2].is_multiple_of(m) {
        return Err(ModelError::Input(format!(
            "the context has {} latent frames, not a whole number of chunks of M = {m}",
            d[2]
        )));
    }
    Ok(())
}

/// Generates `chunks` chunks after `context (B, C, c0·M, H, W)`: prefill the
/// context, then trajectories as [`SampleConfig::plan`] says, committing each
/// result except the last (nothing follows it).
pub fn generate(
    model: &WanModel,
    cfg: &SampleConfig,
    context: &Tensor,
    cond: &Conditioning,
    chunks: usize,
) -> Result<Generated> {
    cfg.validate(&model.cfg)?;
    if chunks == 0 {
        return Err(ModelError::Input("chunks K = 0: nothing to generate (ask for at least one chunk)".into()));
    }
    let m = cfg.chunk_size;
    check_context(&model.cfg, m, context)?;
    let d = context.dims();
    let plan = cfg.plan(chunks);
    if let Some(a) = &cond.actions {
        // Frames whose actions are committed: the context and every chunk but the last trajectory's.
        let need = d[2] + (chunks - plan.last().copied().unwrap_or(0)) * m;
        if a.dims().len() == 4 && a.dims()[1] < need {
            return Err(ModelError::Input(format!(
                "actions cover {} frames; a rollout of {chunks} chunks of M = {m} after {} context frames commits {need}",
                a.dims()[1],
                d[2]
            )));
        }
    }
    let mut r = Rollout::new(model, cfg, cond, d[0], d[3], d[4])?;
    r.commit(&context.to_dtype(DType::F32)?.to_device(model.device())?)?;
    let mut out = Vec::with_capacity(chunks);
    for (t, &n) in plan.iter().enumerate() {
        let (x, xn) = r.denoise(n == 2)?;
        let new = match xn {
            Some(xn) => Tensor::cat(&[&x, &xn], 2)?, // (B, C, 2M, H, W)
            None => x,
        };
        if t + 1 < plan.len() {
            r.commit(&new)?;
        }
        out.push(new);
    }
    Ok(Generated { latents: Tensor::cat(&out, 2)?, counts: r.counts() })
}

/// The model without its MCP modules (the zero-overhead deployment): the
/// same tensors (shared, not copied) minus every `mcp_*` one, under the
/// config with `mcp.depths = 0`. Dropping the original frees the MCP weights.
pub fn strip_mcp(model: &WanModel) -> Result<WanModel> {
    let mut cfg = model.cfg.clone();
    cfg.mcp.depths = 0;
    let tensors: HashMap<String, Tensor> = model
        .params
        .vars()
        .into_iter()
        .filter(|(n, _)| !n.starts_with("mcp_"))
        .map(|(n, v)| (n, v.as_tensor().clone()))
        .collect();
    let store = ParamStore::new();
    let vb = ParamBuilder::load(&store, tensors, model.dtype(), model.device());
    let mut out = WanModel::new(&cfg, &vb, &store)?;
    let unused = vb.unused_tensors();
    if !unused.is_empty() {
        return Err(ModelError::UnexpectedTensors(unused));
    }
    out.null_text = model.null_text.clone();
    Ok(out)
}

/// Loads weights for inference in `mode`: strictly against `cfg` (a missing,
/// mis-shaped or unexpected tensor is an error naming it), then, in standard
/// mode, without the MCP modules ([`strip_mcp`]).
pub fn load_for_inference(
    cfg: &ModelConfig,
    path: &Path,
    mode: Mode,
    dtype: DType,
    device: &Device,
) -> Result<WanModel> {
    let full = WanModel::load(cfg, path, dtype, device)?;
    match mode {
        Mode::Standard if full.mcp.is_some() => strip_mcp(&full),
        _ => Ok(full),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
        let cfg = ModelConfig::tiny();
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
        let (main_text, mcp_text) = r.text_kv.as_ref().unwrap();
        assert_eq!(
            (main_text.len(), mcp_text.len()),
            (cfg.layers, cfg.mcp.blocks_per_depth),
            "text keys/values per block"
        );
        assert!(main_text.iter().chain(mcp_text).all(|kv| !kv.k.track_op() && !kv.v.track_op()));
    }

    #[test]
    fn eviction_keeps_what_the_window_shows() {
        let dev = Device::Cpu;
        let tags: Vec<TokenTag> = [0, 1, 2, 3, 4, 5].iter().map(|&b| TokenTag { block: b, noisy: false }).collect();
        let k = Tensor::arange(0f32, 6.0, &dev).unwrap().reshape((1, 1, 6, 1)).unwrap();
        let mut c = Cache { kv: vec![KeyValue { k: k.clone(), v: k }], tags };
        c.evict(6, 3).unwrap(); // queries at block ≥ 6 see blocks ≥ 3
        assert_eq!(c.tags.iter().map(|t| t.block).collect::<Vec<_>>(), vec![3, 4, 5]);
        assert_eq!(c.kv[0].k.flatten_all().unwrap().to_vec1::<f32>().unwrap(), vec![3.0, 4.0, 5.0]);
    }
}
