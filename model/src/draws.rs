//! The training batch and every random quantity of one step, made explicit.
//!
//! `forward_train` is a pure function of (weights, [`Batch`], [`StepDraws`]),
//! so the objective can be checked against an independent implementation by
//! handing it the same draws (`worker eval-loss`). Draws are keyed by
//! `(seed, step, global sample index, stream)`: a sample gets the same noise
//! whichever rank holds it, which is what makes world size 2 × batch b equal
//! world size 1 × batch 2b. The noise is generated on the device that uses
//! it ([`crate::philox`]); only the timestep ids (a few per sample) are drawn
//! on the host.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};

use crate::config::{ModelConfig, ObjectiveConfig};
use crate::error::{expect_shape, ModelError, Result};
use crate::philox::{stream_key, Span};
use crate::rng::{stream, Rng};
use crate::schedule::Schedules;

/// One training batch. Latents `(B, C, F, H, W)`; text `(B, L_text, text_dim)`;
/// actions `(B, F, A, action_dim)`.
#[derive(Clone, Debug)]
pub struct Batch {
    pub latents: Tensor,
    pub text: Option<Tensor>,
    pub actions: Option<Tensor>,
}

/// Dimensions of a batch's latents.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BatchDims {
    pub batch: usize,
    pub channels: usize,
    pub frames: usize,
    pub height: usize,
    pub width: usize,
}

impl BatchDims {
    pub fn video_elems(&self) -> usize {
        self.channels * self.frames * self.height * self.width
    }
}

impl Batch {
    /// Validates the batch against the model config; errors name the tensor
    /// and give expected vs actual shapes.
    pub fn dims(&self, cfg: &ModelConfig) -> Result<BatchDims> {
        let d = self.latents.dims();
        if d.len() != 5 {
            return Err(ModelError::Shape {
                tensor: "batch.latents".into(),
                expected: format!("[B, C={}, F, H, W] (rank 5)", cfg.latent_channels),
                actual: format!("{d:?}"),
            });
        }
        let dims = BatchDims { batch: d[0], channels: d[1], frames: d[2], height: d[3], width: d[4] };
        if dims.channels != cfg.latent_channels {
            return Err(ModelError::Shape {
                tensor: "batch.latents".into(),
                expected: format!("[B, C={}, F, H, W]", cfg.latent_channels),
                actual: format!("{d:?} ({} channels)", dims.channels),
            });
        }
        let (ph, pw) = (cfg.patch[1], cfg.patch[2]);
        if dims.batch == 0 || dims.frames == 0 || dims.height == 0 || dims.width == 0 {
            return Err(ModelError::Shape {
                tensor: "batch.latents".into(),
                expected: "[B, C, F, H, W] with every dim positive".into(),
                actual: format!("{d:?}"),
            });
        }
        if !dims.height.is_multiple_of(ph) || !dims.width.is_multiple_of(pw) {
            return Err(ModelError::Shape {
                tensor: "batch.latents".into(),
                expected: format!("H divisible by {ph} and W by {pw} (patch {:?})", cfg.patch),
                actual: format!("{d:?}"),
            });
        }
        match (&self.text, cfg.has_text()) {
            (Some(t), true) => expect_shape("batch.text", t.dims(), &[dims.batch, cfg.text_len, cfg.text_dim])?,
            (None, true) => {
                return Err(ModelError::Input(format!(
                    "batch.text is missing: the model has text conditioning [{}, {}]",
                    cfg.text_len, cfg.text_dim
                )))
            }
            (Some(_), false) => {
                return Err(ModelError::Input("batch.text given but the model has no text conditioning".into()))
            }
            (None, false) => {}
        }
        match (&self.actions, cfg.has_actions()) {
            (Some(a), true) => expect_shape(
                "batch.actions",
                a.dims(),
                &[dims.batch, dims.frames, cfg.actions_per_frame, cfg.action_dim],
            )?,
            (None, true) => {
                return Err(ModelError::Input(format!(
                    "batch.actions is missing: the model has an action stream [F, {}, {}]",
                    cfg.actions_per_frame, cfg.action_dim
                )))
            }
            (Some(_), false) => {
                return Err(ModelError::Input(
                    "batch.actions given but the model is video-only (action_dim = 0)".into(),
                ))
            }
            (None, false) => {}
        }
        Ok(dims)
    }

    /// Sample `i..i+n` of the batch.
    pub fn narrow(&self, i: usize, n: usize) -> Result<Batch> {
        self.map_tensors(|_, t| t.narrow(0, i, n))
    }

    /// The batch on `device`.
    pub fn to_device(&self, device: &Device) -> Result<Batch> {
        self.map_tensors(|_, t| t.to_device(device))
    }

    /// `f` applied to each tensor with its slot (0 latents, 1 text, 2 actions).
    pub fn map_tensors(&self, mut f: impl FnMut(usize, &Tensor) -> candle_core::Result<Tensor>) -> Result<Batch> {
        Ok(Batch {
            latents: f(0, &self.latents)?,
            text: self.text.as_ref().map(|t| f(1, t)).transpose()?,
            actions: self.actions.as_ref().map(|t| f(2, t)).transpose()?,
        })
    }
}

/// Grid ids (one per sample and frame, sample-major) and the Gaussian noise
/// of one noised tensor.
#[derive(Clone, Debug)]
pub struct NoiseDraw {
    /// `B·F` schedule ids, `ids[b·F + f]`.
    pub ids: Vec<usize>,
    /// ε, the shape of the noised tensor.
    pub noise: Tensor,
}

/// Every random quantity of one training step.
#[derive(Clone, Debug)]
pub struct StepDraws {
    /// Chunk size M (latent frames per chunk), shared by all ranks.
    pub chunk_size: usize,
    /// Attention window in block-id units, shared by all ranks.
    pub window: usize,
    /// Video stream (s_main schedule).
    pub video: NoiseDraw,
    /// Noisy-history augmentation of the clean copy (ids ≥ `noisy_history_min_id`), if on this step.
    pub history: Option<NoiseDraw>,
    /// Action stream (action schedule).
    pub action: Option<NoiseDraw>,
    /// One per MCP depth (s_mcp schedule), on the shifted targets.
    pub mcp: Vec<NoiseDraw>,
    /// Text dropout: `text_drop[b]` replaces sample b's text by the null
    /// embedding. Empty = no sample dropped (text dropout off).
    pub text_drop: Vec<bool>,
}

/// Whether global sample `sample` of `step` has its text dropped, with
/// probability `p`: one uniform from the generator keyed by
/// `(seed, [TEXT_DROP, step, sample])`. A pure function of the global sample
/// index, so the same samples are dropped at any world size.
pub fn text_dropped(seed: u64, step: u64, sample: u64, p: f64) -> bool {
    p > 0.0 && Rng::keyed(seed, &[stream::TEXT_DROP, step, sample]).uniform() < p
}

/// What keys a step's draws: the run seed, the step, and the global index of
/// the batch's first sample (rank · per-rank batch).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DrawKey {
    pub seed: u64,
    pub step: u64,
    pub first_sample: u64,
}

impl StepDraws {
    /// Draws for `key.step` of a batch whose first sample has global index
    /// `key.first_sample`.
    pub fn sample(
        cfg: &ModelConfig,
        obj: &ObjectiveConfig,
        sched: &Schedules,
        dims: &BatchDims,
        key: DrawKey,
        device: &Device,
    ) -> Result<Self> {
        let DrawKey { seed, step, first_sample } = key;
        let mut srng = Rng::keyed(seed, &[stream::STEP, step]);
        let chunk_size = srng.range_inclusive(obj.chunk_size_min as u64, obj.chunk_size_max as u64) as usize;
        let window = srng.range_inclusive(obj.window_min as u64, obj.window_max as u64) as usize;
        let history_on = srng.uniform() < obj.noisy_history_prob;

        let (b, f) = (dims.batch, dims.frames);
        let video_shape = [b, dims.channels, f, dims.height, dims.width];
        let nv = dims.video_elems();
        let na = f * cfg.actions_per_frame * cfg.action_dim;
        // Timestep ids: a few per sample, from the host generator keyed by
        // (stream, step, sample). Noise: the counter-based generator, on the
        // device (`crate::philox`).
        let collect =
            |tag: u64, sched: &crate::schedule::Schedule, lo: usize, n: usize, shape: &[usize]| -> Result<NoiseDraw> {
                let mut ids = Vec::with_capacity(b * f);
                for i in 0..b {
                    let mut rng = Rng::keyed(seed, &[tag, step, first_sample + i as u64]);
                    ids.extend(sched.sample_ids(&mut rng, f, lo));
                }
                let span = Span { key: stream_key(seed, tag, step), first_sample, samples: b, per_sample: n };
                Ok(NoiseDraw { ids, noise: span.normals(shape, device)? })
            };
        let video = collect(stream::VIDEO, &sched.video, 0, nv, &video_shape)?;
        let history = if history_on {
            Some(collect(stream::HISTORY, &sched.video, obj.noisy_history_min_id, nv, &video_shape)?)
        } else {
            None
        };
        let action = if cfg.has_actions() {
            Some(collect(stream::ACTION, &sched.action, 0, na, &[b, f, cfg.actions_per_frame, cfg.action_dim])?)
        } else {
            None
        };
        let mcp = (0..cfg.mcp.depths)
            .map(|k| collect(stream::MCP + k as u64, &sched.mcp, 0, nv, &video_shape))
            .collect::<Result<Vec<_>>>()?;
        let text_drop = if obj.text_dropout > 0.0 && cfg.has_text() {
            (0..b as u64).map(|i| text_dropped(seed, step, first_sample + i, obj.text_dropout)).collect()
        } else {
            vec![]
        };
        Ok(Self { chunk_size, window, video, history, action, mcp, text_drop })
    }

    /// Checks every draw against the batch and config.
    pub fn validate(&self, cfg: &ModelConfig, obj: &ObjectiveConfig, dims: &BatchDims) -> Result<()> {
        let m = self.chunk_size;
        if m < obj.chunk_size_min || m > obj.chunk_size_max {
            return Err(ModelError::Input(format!(
                "chunk size M = {m} is outside {}..={}",
                obj.chunk_size_min, obj.chunk_size_max
            )));
        }
        if dims.frames < m {
            return Err(ModelError::Input(format!(
                "batch.latents has {} latent frames, fewer than one chunk of M = {m}",
                dims.frames
            )));
        }
        if self.window == 0 {
            return Err(ModelError::Input("attention window must be positive".into()));
        }
        let t = obj.num_train_timesteps;
        let video_shape = [dims.batch, dims.channels, dims.frames, dims.height, dims.width];
        let check = |name: &str, d: &NoiseDraw, shape: &[usize], lo: usize| -> Result<()> {
            expect_shape(&format!("{name}.noise"), d.noise.dims(), shape)?;
            if d.ids.len() != dims.batch * dims.frames {
                return Err(ModelError::Shape {
                    tensor: format!("{name}.ids"),
                    expected: format!("[{}, {}]", dims.batch, dims.frames),
                    actual: format!("{} ids", d.ids.len()),
                });
            }
            if let Some(bad) = d.ids.iter().find(|&&i| i < lo || i >= t) {
                return Err(ModelError::Input(format!("{name}.ids contains {bad}, outside {lo}..{t}")));
            }
            Ok(())
        };
        check("draws.video", &self.video, &video_shape, 0)?;
        if let Some(h) = &self.history {
            check("draws.history", h, &video_shape, 0)?;
        }
        match (&self.action, cfg.has_actions()) {
            (Some(a), true) => {
                check("draws.action", a, &[dims.batch, dims.frames, cfg.actions_per_frame, cfg.action_dim], 0)?
            }
            (None, true) => return Err(ModelError::Input("draws.action is missing for a model with actions".into())),
            (Some(_), false) => return Err(ModelError::Input("draws.action given for a video-only model".into())),
            (None, false) => {}
        }
        if self.mcp.len() != cfg.mcp.depths {
            return Err(ModelError::Input(format!(
                "draws.mcp has {} depths, the model has {}",
                self.mcp.len(),
                cfg.mcp.depths
            )));
        }
        for (k, d) in self.mcp.iter().enumerate() {
            check(&format!("draws.mcp.{}", k + 1), d, &video_shape, 0)?;
        }
        if !self.text_drop.is_empty() {
            if !cfg.has_text() {
                return Err(ModelError::Input("draws.text_drop given for a model without text conditioning".into()));
            }
            if self.text_drop.len() != dims.batch {
                return Err(ModelError::Shape {
                    tensor: "draws.text_drop".into(),
                    expected: format!("[{}]", dims.batch),
                    actual: format!("[{}]", self.text_drop.len()),
                });
            }
        }
        Ok(())
    }

    /// The draws as named tensors (for the explicit-batch file format):
    /// `chunk_size`, `window` (i64 scalars as `[1]`), `{stream}.ids` `(B, F)`
    /// i64 and `{stream}.noise`, for stream in `video`, `history`, `action`,
    /// `mcp.1` … `mcp.K`; `text_drop` `(B,)` i64 (0/1) when text dropout is on.
    pub fn to_tensors(&self, batch: usize, frames: usize) -> Result<HashMap<String, Tensor>> {
        let mut m = HashMap::new();
        let dev = self.video.noise.device().clone();
        m.insert("chunk_size".into(), Tensor::new(&[self.chunk_size as i64], &dev)?);
        m.insert("window".into(), Tensor::new(&[self.window as i64], &dev)?);
        let mut put = |name: String, d: &NoiseDraw| -> Result<()> {
            let ids: Vec<i64> = d.ids.iter().map(|&i| i as i64).collect();
            m.insert(format!("{name}.ids"), Tensor::from_vec(ids, (batch, frames), &dev)?);
            m.insert(format!("{name}.noise"), d.noise.clone());
            Ok(())
        };
        put("video".into(), &self.video)?;
        if let Some(h) = &self.history {
            put("history".into(), h)?;
        }
        if let Some(a) = &self.action {
            put("action".into(), a)?;
        }
        for (k, d) in self.mcp.iter().enumerate() {
            put(format!("mcp.{}", k + 1), d)?;
        }
        if !self.text_drop.is_empty() {
            let v: Vec<i64> = self.text_drop.iter().map(|&d| d as i64).collect();
            m.insert("text_drop".into(), Tensor::new(v.as_slice(), &dev)?);
        }
        Ok(m)
    }

    /// Inverse of [`Self::to_tensors`]; `mcp_depths` tells how many MCP draws to expect.
    pub fn from_tensors(t: &HashMap<String, Tensor>, mcp_depths: usize, device: &Device) -> Result<Self> {
        let get = |name: &str| t.get(name).ok_or_else(|| ModelError::MissingTensor(name.to_string()));
        let scalar = |name: &str| -> Result<usize> {
            let v = get(name)?.flatten_all()?.to_dtype(DType::I64)?.to_vec1::<i64>()?;
            match v.as_slice() {
                [x] if *x >= 0 => Ok(*x as usize),
                _ => Err(ModelError::Input(format!("`{name}` must be one non-negative integer, got {v:?}"))),
            }
        };
        let nd = |name: &str| -> Result<Option<NoiseDraw>> {
            let (ids_name, noise_name) = (format!("{name}.ids"), format!("{name}.noise"));
            match (t.get(&ids_name), t.get(&noise_name)) {
                (None, None) => Ok(None),
                (Some(ids), Some(noise)) => {
                    let ids = ids.flatten_all()?.to_dtype(DType::I64)?.to_vec1::<i64>()?;
                    if let Some(bad) = ids.iter().find(|&&i| i < 0) {
                        return Err(ModelError::Input(format!("`{ids_name}` contains {bad}")));
                    }
                    Ok(Some(NoiseDraw {
                        ids: ids.into_iter().map(|i| i as usize).collect(),
                        noise: noise.to_dtype(DType::F32)?.to_device(device)?,
                    }))
                }
                (Some(_), None) => Err(ModelError::MissingTensor(noise_name)),
                (None, Some(_)) => Err(ModelError::MissingTensor(ids_name)),
            }
        };
        Ok(Self {
            chunk_size: scalar("chunk_size")?,
            window: scalar("window")?,
            video: nd("video")?.ok_or_else(|| ModelError::MissingTensor("video.ids".into()))?,
            history: nd("history")?,
            action: nd("action")?,
            mcp: (1..=mcp_depths)
                .map(|k| nd(&format!("mcp.{k}"))?.ok_or_else(|| ModelError::MissingTensor(format!("mcp.{k}.ids"))))
                .collect::<Result<Vec<_>>>()?,
            text_drop: match t.get("text_drop") {
                None => vec![],
                Some(d) => {
                    let v = d.flatten_all()?.to_dtype(DType::I64)?.to_vec1::<i64>()?;
                    if let Some(bad) = v.iter().find(|&&x| x != 0 && x != 1) {
                        return Err(ModelError::Input(format!("`text_drop` must hold 0 or 1 per sample, got {bad}")));
                    }
                    v.into_iter().map(|x| x == 1).collect()
                }
            },
        })
    }
}
