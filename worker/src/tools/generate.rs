//! `worker generate`: load a checkpoint, take the first chunks of clips as
//! context, generate K chunks autoregressively (`nf_model::sample`), and
//! write the result as Parquet (the dataset schema) or safetensors.
//!
//! ```text
//! worker generate --config configs/tiny-cpu.toml --checkpoint runs/tiny-cpu/checkpoints \
//!     --data data/heldout --clip-index 0 --context-chunks 1 --chunks 6 --chunk-size 2 \
//!     --steps 8 --mode parallel --out gen.parquet
//! ```
//! `--checkpoint` is a checkpoint directory (`step-N/`, holding
//! `model.safetensors`), a checkpoint root (its `latest`), `step-N` (under the
//! run's `checkpoint.dir`), or a `.safetensors` file. The model config comes
//! from the run config; a checkpoint that does not match it is refused with
//! the tensor that differs (exit 8).
//!
//! Output: `.parquet` — one row per clip, the context frames followed by the
//! generated ones (`F = (c0 + K)·M`), with the clip's text and the actions
//! used, clip id `<clip>/gen-<mode>`; `.safetensors` — `generated`
//! `(N, C, K·M, H, W)` and `context` `(N, C, c0·M, H, W)`, with the clip ids
//! and settings in the metadata.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use nf_dataset::{Clip, ClipRecord, WriterOptions};
use nf_model::sample::{self, Conditioning, Generated, Mode, PassCounts, SampleConfig};
use nf_model::{ModelError, WanModel};
use thiserror::Error;

use crate::checkpoint;
use crate::config::{ComputeDtype, RunConfig};
use crate::exit::Exit;

#[derive(Debug, Error)]
pub enum GenerateError {
    /// Bad arguments or inputs (exit 2).
    #[error("{0}")]
    Usage(String),
    /// The checkpoint is missing or does not fit the model config (exit 8).
    #[error("checkpoint {path}: {msg}")]
    Checkpoint { path: PathBuf, msg: String },
    /// No usable data (exit 3).
    #[error("data: {0}")]
    Data(String),
    /// Writing the output failed (exit 1).
    #[error("writing {path}: {msg}")]
    Output { path: PathBuf, msg: String },
    #[error(transparent)]
    Model(#[from] ModelError),
}

impl GenerateError {
    pub fn exit(&self) -> Exit {
        match self {
            GenerateError::Usage(_) => Exit::Usage,
            GenerateError::Checkpoint { .. } => Exit::Resume,
            GenerateError::Data(_) => Exit::Data,
            GenerateError::Output { .. } => Exit::Failure,
            GenerateError::Model(ModelError::Input(_) | ModelError::Shape { .. } | ModelError::Config(_)) => {
                Exit::Usage
            }
            GenerateError::Model(_) => Exit::Failure,
        }
    }
}

impl From<candle_core::Error> for GenerateError {
    fn from(e: candle_core::Error) -> Self {
        GenerateError::Model(ModelError::Candle(e))
    }
}

/// What `worker generate` is asked, beside the run config.
#[derive(clap::Args, Clone, Debug)]
pub struct GenerateArgs {
    /// Checkpoint: a step-N/ directory, a checkpoint root (its latest), step-N, or a .safetensors file.
    #[arg(long)]
    pub checkpoint: String,
    /// Clips to take the context (and text, actions) from; default: the config's data.urls.
    #[arg(long)]
    pub data: Vec<String>,
    /// Which clip (0-based, dataset order).
    #[arg(long, conflicts_with = "all", required_unless_present = "all")]
    pub clip_index: Option<usize>,
    /// Every clip of the data.
    #[arg(long)]
    pub all: bool,
    #[command(flatten)]
    pub rollout: RolloutArgs,
    /// Chunks K to generate per clip.
    #[arg(long)]
    pub chunks: usize,
    /// standard (MCP unused) or parallel (depth-1 MCP denoises the next chunk).
    #[arg(long, default_value = "standard")]
    pub mode: Mode,
    /// Output file: .parquet (dataset schema) or .safetensors.
    #[arg(long)]
    pub out: PathBuf,
}

/// The rollout settings shared by `generate` and `rollout-eval`.
#[derive(clap::Args, Clone, Debug)]
pub struct RolloutArgs {
    /// Context: the first c0 chunks of each clip, clean.
    #[arg(long, default_value_t = 1)]
    pub context_chunks: usize,
    /// Chunk size M (latent frames per chunk); must be in the trained range.
    #[arg(long, default_value_t = 2)]
    pub chunk_size: usize,
    /// Euler steps per trajectory (s_main schedule).
    #[arg(long, default_value_t = 8)]
    pub steps: usize,
    /// Text classifier-free guidance scale (unconditional text = zeros).
    #[arg(long)]
    pub cfg_scale: Option<f64>,
    /// Attention window in block-id units (default: the objective's window_max).
    #[arg(long)]
    pub window: Option<usize>,
    /// Seed of the initial noise (clip i draws with sample index i).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// World-action mode: ignore the clips' actions and generate them with
    /// the video (each chunk's actions decoded from its video, as a world
    /// action model does); written beside the video.
    #[arg(long)]
    pub generate_actions: bool,
    /// The most latent frames the KV cache may hold; a longer rollout is refused before it starts.
    #[arg(long)]
    pub max_cache_frames: Option<usize>,
    /// Launch every denoising pass from the host instead of replaying a
    /// CUDA graph per trajectory (the same results; for A/B runs).
    #[arg(long)]
    pub no_cuda_graphs: bool,
}

impl RolloutArgs {
    /// The sample config for `mode`, following the run's objective (shift, trained M range).
    pub fn sample_config(&self, run: &RunConfig, mode: Mode) -> SampleConfig {
        let base = SampleConfig::for_objective(&run.objective);
        SampleConfig {
            chunk_size: self.chunk_size,
            steps: self.steps,
            cfg_scale: self.cfg_scale,
            window: self.window.unwrap_or(base.window),
            seed: self.seed,
            max_cache_frames: self.max_cache_frames,
            mode,
            cuda_graphs: !self.no_cuda_graphs,
            ..base
        }
    }
}

/// The run config of `generate` / `rollout-eval` (a bad one is a usage error, exit 2).
pub fn load_run_config(path: Option<&Path>, overrides: &[String]) -> Result<RunConfig, GenerateError> {
    RunConfig::load(path, overrides).map_err(|e| GenerateError::Usage(e.to_string()))
}

/// The weights file `spec` names (see the module doc), and its checkpoint directory if any.
pub fn resolve_checkpoint(spec: &str, run: &RunConfig) -> Result<PathBuf, GenerateError> {
    let p = Path::new(spec);
    if p.is_file() {
        return Ok(p.to_path_buf());
    }
    if p.join("model.safetensors").is_file() {
        return Ok(p.join("model.safetensors"));
    }
    if p.is_dir() {
        if let Some(dir) = checkpoint::latest(p) {
            return Ok(dir.join("model.safetensors"));
        }
    }
    let root = run.checkpoint_dir();
    let named = match spec.strip_prefix("step-").and_then(|n| n.parse::<u64>().ok()) {
        Some(n) => Some(root.join(checkpoint::step_name(n))),
        None if spec == "latest" => checkpoint::latest(&root),
        None => None,
    };
    if let Some(dir) = named.filter(|d| d.join("model.safetensors").is_file()) {
        return Ok(dir.join("model.safetensors"));
    }
    Err(GenerateError::Checkpoint {
        path: p.to_path_buf(),
        msg: format!(
            "not found: expected a .safetensors file, a directory holding model.safetensors, a checkpoint root \
             with complete step-N/ directories, or step-N / latest under {}",
            root.display()
        ),
    })
}

/// Device and dtype of the run config (`job.device`, `job.dtype`).
pub fn device_and_dtype(run: &RunConfig) -> Result<(Device, DType), GenerateError> {
    let device = crate::launch::device_for(run.job.device, 0).map_err(|e| GenerateError::Usage(e.to_string()))?;
    let dtype = match (run.job.dtype, device.is_cpu()) {
        (ComputeDtype::F32, _) | (ComputeDtype::Auto, true) => DType::F32,
        (ComputeDtype::Bf16, _) | (ComputeDtype::Auto, false) => DType::BF16,
    };
    Ok((device, dtype))
}

/// Loads the checkpoint `spec` for inference in `mode` (standard mode drops
/// the MCP modules). Returns the model and the weights file.
pub fn load_model(run: &RunConfig, spec: &str, mode: Mode) -> Result<(WanModel, PathBuf), GenerateError> {
    let path = resolve_checkpoint(spec, run)?;
    if let Some(dir) = path.parent().filter(|d| d.join("train_state.json").is_file()) {
        match checkpoint::read_train_state(dir) {
            Ok(st) if st.config_hash != run.resume_hash() => tracing::warn!(
                "checkpoint {} was trained under another config (hash {} vs {}); loading it against this model config",
                dir.display(),
                &st.config_hash[..12.min(st.config_hash.len())],
                &run.resume_hash()[..12]
            ),
            Ok(_) => {}
            Err(e) => tracing::warn!("{e}"),
        }
    }
    let (device, dtype) = device_and_dtype(run)?;
    let model = sample::load_for_inference(&run.model, &path, mode, dtype, &device).map_err(|e| {
        GenerateError::Checkpoint { path: path.clone(), msg: format!("does not fit the model config of the run: {e}") }
    })?;
    // CFG's unconditional branch sees the null text embedding training's text dropout used
    let model = crate::init::with_null_text(run, model).map_err(|e| GenerateError::Usage(e.to_string()))?;
    Ok((model, path))
}

/// Reads clips; `index` = Some(i) keeps only clip i (0-based, dataset order).
pub fn read_clips(
    urls: &[String],
    index: Option<usize>,
    limit: Option<usize>,
) -> Result<Vec<(usize, Clip)>, GenerateError> {
    if urls.is_empty() {
        return Err(GenerateError::Usage("no data: pass --data URL (or set data.urls in the config)".into()));
    }
    let want = match (index, limit) {
        (Some(i), _) => Some(i + 1),
        (None, l) => l,
    };
    let clips = nf_dataset::read_clips(urls, want).map_err(|e| GenerateError::Data(e.to_string()))?;
    match index {
        Some(i) => {
            let n = clips.len();
            let c = clips
                .into_iter()
                .nth(i)
                .ok_or_else(|| GenerateError::Usage(format!("--clip-index {i}: the data holds only {n} clips")))?;
            Ok(vec![(i, c)])
        }
        None => Ok(clips.into_iter().enumerate().collect()),
    }
}

/// One clip's rollout inputs: context `(1, C, c0·M, H, W)` and conditioning
/// (the clip's actions unless `generate_actions`).
pub fn clip_inputs(
    clip: &Clip,
    model: &WanModel,
    context_chunks: usize,
    m: usize,
    generate_actions: bool,
) -> Result<(Tensor, Conditioning), GenerateError> {
    let dev = model.device();
    let (_, f, _, _) = clip.latents.dims4()?;
    if context_chunks == 0 {
        return Err(GenerateError::Usage("--context-chunks 0: the context must hold at least one chunk".into()));
    }
    let fc = context_chunks * m;
    if f < fc {
        return Err(GenerateError::Usage(format!(
            "clip {}: {f} latent frames, fewer than the {context_chunks} context chunks × M = {m} = {fc} asked for",
            clip.clip_id
        )));
    }
    let context = clip.latents.narrow(1, 0, fc)?.unsqueeze(0)?.to_device(dev)?;
    let text = match (&clip.text, model.cfg.has_text()) {
        (Some(t), true) => Some(t.unsqueeze(0)?.to_device(dev)?),
        (None, true) => {
            return Err(GenerateError::Usage(format!(
                "clip {} has no text embedding but the model is text-conditioned ([{}, {}])",
                clip.clip_id, model.cfg.text_len, model.cfg.text_dim
            )))
        }
        (_, false) => None,
    };
    if generate_actions && !model.cfg.has_actions() {
        return Err(GenerateError::Usage("--generate-actions: the model has no action stream (action_dim = 0)".into()));
    }
    let actions = match (&clip.actions, model.cfg.has_actions()) {
        _ if generate_actions => None,
        (Some(a), true) => Some(a.unsqueeze(0)?.to_device(dev)?),
        (None, true) => {
            return Err(GenerateError::Usage(format!(
                "clip {} has no actions but the model has an action stream: an action-conditioned rollout needs \
                 them (or pass --generate-actions to generate them)",
                clip.clip_id
            )))
        }
        (_, false) => None,
    };
    Ok((context, Conditioning { text, actions }))
}

/// A generated clip.
#[derive(Clone, Debug)]
pub struct GeneratedClip {
    pub index: usize,
    pub clip_id: String,
    /// `(C, c0·M, H, W)`.
    pub context: Tensor,
    /// `(C, K·M, H, W)`, f32 on CPU.
    pub generated: Tensor,
    /// `((c0 + K)·M, A, action_dim)`, f32 on CPU: the decoded actions of
    /// every frame (world-action mode).
    pub actions: Option<Tensor>,
    pub counts: PassCounts,
    /// The most bytes the KV caches held (text cache apart).
    pub peak_cache_bytes: usize,
    pub seconds: f64,
}

/// Generates `chunks` chunks for one clip (noise keyed by the clip index).
pub fn generate_clip(
    model: &WanModel,
    sc: &SampleConfig,
    index: usize,
    clip: &Clip,
    context_chunks: usize,
    chunks: usize,
    generate_actions: bool,
) -> Result<GeneratedClip, GenerateError> {
    let mut one = generate_batch(model, sc, &[(index, clip)], context_chunks, chunks, generate_actions)?;
    Ok(one.pop().expect("a batch of one clip gives one result"))
}

/// [`generate_clip`] for several clips in one batch: clips of consecutive
/// indices (`clips[b].0 = clips[0].0 + b`, so each draws the noise it draws
/// alone: the sampler keys sample b's noise by `first_sample + b`) and of one
/// shape (latents, text, actions), rolled out together — on a GPU the
/// batch's passes cost about what one clip's did. Each result carries the
/// batch's pass counts (the passes its rollout went through) and an equal
/// share of its time and of its caches' peak bytes.
pub fn generate_batch(
    model: &WanModel,
    sc: &SampleConfig,
    clips: &[(usize, &Clip)],
    context_chunks: usize,
    chunks: usize,
    generate_actions: bool,
) -> Result<Vec<GeneratedClip>, GenerateError> {
    let Some(&(first, _)) = clips.first() else {
        return Ok(vec![]);
    };
    if let Some((b, (i, _))) = clips.iter().enumerate().find(|(b, (i, _))| *i != first + b) {
        return Err(GenerateError::Usage(format!(
            "a generation batch must hold consecutive clip indices: position {b} holds clip {i}, not {}",
            first + b
        )));
    }
    let mut contexts = Vec::with_capacity(clips.len());
    let (mut texts, mut actions) = (vec![], vec![]);
    for (_, clip) in clips {
        let (context, cond) = clip_inputs(clip, model, context_chunks, sc.chunk_size, generate_actions)?;
        if let Some(c0) = contexts.first().map(|c: &Tensor| c.dims().to_vec()) {
            if c0 != context.dims() {
                return Err(GenerateError::Usage(format!(
                    "clip {}: context {:?} differs from the batch's first {c0:?} (a batch holds clips of one shape)",
                    clip.clip_id,
                    context.dims()
                )));
            }
        }
        contexts.push(context);
        texts.extend(cond.text);
        actions.extend(cond.actions);
    }
    let cat = |v: Vec<Tensor>, what: &str| -> Result<Option<Tensor>, GenerateError> {
        match v.len() {
            0 => Ok(None),
            n if n == clips.len() => Tensor::cat(&v, 0)
                .map(Some)
                .map_err(|e| GenerateError::Usage(format!("the batch's {what} differ in shape: {e}"))),
            n => Err(GenerateError::Usage(format!("{n} of the batch's {} clips have {what}", clips.len()))),
        }
    };
    let cond = Conditioning { text: cat(texts, "text embeddings")?, actions: cat(actions, "actions")? };
    let context = Tensor::cat(&contexts, 0)?;
    let sc = SampleConfig { first_sample: first as u64, ..sc.clone() };
    let t0 = std::time::Instant::now();
    let Generated { latents, actions, counts, peak_cache_bytes, graph_error, .. } =
        sample::generate(model, &sc, &context, &cond, chunks)?;
    if let Some(e) = graph_error {
        tracing::warn!("a CUDA graph could not be recorded, so the passes ran from the host (same results): {e}");
    }
    let context = context.to_device(&Device::Cpu)?.to_dtype(DType::F32)?;
    let latents = latents.to_device(&Device::Cpu)?;
    let actions = actions.map(|a| a.to_device(&Device::Cpu)).transpose()?;
    let seconds = t0.elapsed().as_secs_f64() / clips.len() as f64;
    clips
        .iter()
        .enumerate()
        .map(|(b, (index, clip))| {
            Ok(GeneratedClip {
                index: *index,
                clip_id: clip.clip_id.clone(),
                context: context.get(b)?,
                generated: latents.get(b)?,
                actions: actions.as_ref().map(|a| a.get(b)).transpose()?,
                counts,
                peak_cache_bytes: peak_cache_bytes / clips.len(),
                seconds,
            })
        })
        .collect()
}

/// Writes generated clips to `out` (`.parquet` or `.safetensors`, see the module doc).
pub fn write_output(
    out: &Path,
    gens: &[GeneratedClip],
    clips: &[(usize, Clip)],
    sc: &SampleConfig,
) -> Result<(), GenerateError> {
    let err = |msg: String| GenerateError::Output { path: out.to_path_buf(), msg };
    if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(|e| err(e.to_string()))?;
    }
    match out.extension().and_then(|e| e.to_str()) {
        Some("parquet") => {
            let mut records = Vec::with_capacity(gens.len());
            for (g, (_, clip)) in gens.iter().zip(clips) {
                let video = Tensor::cat(&[&g.context, &g.generated], 1)?; // (C, F, H, W)
                let (c, f, h, w) = video.dims4()?;
                let mut rec = ClipRecord::from_f32(
                    format!("{}/gen-{}", g.clip_id, sc.mode.name()),
                    &video.flatten_all()?.to_vec1::<f32>()?,
                    [c, f, h, w],
                    clip.fps,
                );
                if let Some(t) = &clip.text {
                    let (l, d) = t.dims2()?;
                    rec = rec.with_text(t.flatten_all()?.to_vec1::<f32>()?, [l, d]);
                }
                if let Some(a) = &g.actions {
                    // world-action mode: the decoded actions of every frame
                    let (fa, n, ad) = a.dims3()?;
                    rec = rec.with_actions(a.flatten_all()?.to_vec1::<f32>()?, [fa, n, ad]);
                } else if let Some(a) = &clip.actions {
                    let (fa, n, ad) = a.dims3()?;
                    // the actions the rollout was conditioned on; frames past the clip's end are zeros
                    let a = if fa >= f {
                        a.narrow(0, 0, f)?
                    } else {
                        Tensor::cat(&[a, &Tensor::zeros((f - fa, n, ad), DType::F32, &Device::Cpu)?], 0)?
                    };
                    rec = rec.with_actions(a.flatten_all()?.to_vec1::<f32>()?, [f, n, ad]);
                }
                records.push(rec);
            }
            nf_dataset::writer::write_shard(out, records, &WriterOptions::default()).map_err(|e| err(e.to_string()))?;
        }
        Some("safetensors") => {
            let stack =
                |f: &dyn Fn(&GeneratedClip) -> &Tensor| Tensor::stack(&gens.iter().map(f).collect::<Vec<_>>(), 0);
            let mut tensors = HashMap::new();
            tensors.insert("generated".to_string(), stack(&|g| &g.generated)?);
            tensors.insert("context".to_string(), stack(&|g| &g.context)?);
            if gens.iter().all(|g| g.actions.is_some()) && !gens.is_empty() {
                // world-action mode: (N, (c0 + K)·M, A, action_dim)
                let a: Vec<&Tensor> = gens.iter().filter_map(|g| g.actions.as_ref()).collect();
                tensors.insert("actions".to_string(), Tensor::stack(&a, 0)?);
            }
            let mut meta = HashMap::new();
            meta.insert(
                "clip_ids".to_string(),
                serde_json::to_string(&gens.iter().map(|g| &g.clip_id).collect::<Vec<_>>()).expect("json"),
            );
            meta.insert("sample_config".to_string(), serde_json::to_string(sc).expect("json"));
            checkpoint::write_tensors(out, &tensors, meta).map_err(|e| err(e.to_string()))?;
        }
        _ => {
            return Err(GenerateError::Usage(format!(
                "--out {}: expected a .parquet or .safetensors file",
                out.display()
            )))
        }
    }
    Ok(())
}

/// What `worker generate` did (printed as JSON).
#[derive(Clone, Debug, serde::Serialize)]
pub struct GenerateSummary {
    pub checkpoint: PathBuf,
    pub out: PathBuf,
    pub mode: Mode,
    pub clips: Vec<String>,
    pub chunks_per_clip: usize,
    pub counts: PassCounts,
    pub seconds: f64,
    pub chunks_per_second: f64,
}

/// `worker generate`: the clips `args` names (default: the run's data), each
/// rolled out and written to `args.out`.
pub fn run(run: &RunConfig, args: &GenerateArgs) -> Result<GenerateSummary, GenerateError> {
    let GenerateArgs { checkpoint, rollout, chunks, mode, .. } = args;
    let (chunks, mode, out) = (*chunks, *mode, args.out.as_path());
    let data = if args.data.is_empty() { &run.data.urls } else { &args.data };
    let clip_index = if args.all { None } else { args.clip_index };
    if chunks == 0 {
        return Err(GenerateError::Usage("--chunks 0: nothing to generate (ask for at least one chunk)".into()));
    }
    let sc = rollout.sample_config(run, mode);
    sc.validate(&run.model)?;
    match out.extension().and_then(|e| e.to_str()) {
        Some("parquet" | "safetensors") => {}
        _ => {
            return Err(GenerateError::Usage(format!(
                "--out {}: expected a .parquet or .safetensors file",
                out.display()
            )))
        }
    }
    let (model, path) = load_model(run, checkpoint, mode)?;
    let clips = read_clips(data, clip_index, None)?;
    let mut gens = Vec::with_capacity(clips.len());
    let mut counts = PassCounts::default();
    for (i, clip) in &clips {
        let g = generate_clip(&model, &sc, *i, clip, rollout.context_chunks, chunks, rollout.generate_actions)?;
        tracing::info!("clip {} ({}): {chunks} chunks in {:.2} s", i, g.clip_id, g.seconds);
        add_counts(&mut counts, &g.counts);
        gens.push(g);
    }
    write_output(out, &gens, &clips, &sc)?;
    let seconds: f64 = gens.iter().map(|g| g.seconds).sum();
    Ok(GenerateSummary {
        checkpoint: path,
        out: out.to_path_buf(),
        mode,
        clips: gens.iter().map(|g| g.clip_id.clone()).collect(),
        chunks_per_clip: chunks,
        counts,
        seconds,
        chunks_per_second: (chunks * gens.len()) as f64 / seconds.max(1e-9),
    })
}

/// `a += b`, field by field.
pub fn add_counts(a: &mut PassCounts, b: &PassCounts) {
    a.main_denoise += b.main_denoise;
    a.main_commit += b.main_commit;
    a.action_denoise += b.action_denoise;
    a.mcp_denoise += b.mcp_denoise;
    a.mcp_commit += b.mcp_commit;
    a.trajectories += b.trajectories;
    a.chunks += b.chunks;
}

#[cfg(test)]
mod tests {
    use super::*;
    use nf_dataset::synth::{write_synth, SynthConfig};

    fn synth(dir: &Path, clips: usize) -> SynthConfig {
        let cfg =
            SynthConfig { clips, fps: 25.0, duration_s: 0.64, height: 8, width: 8, seed: 3, ..Default::default() };
        write_synth(dir, &cfg).unwrap();
        cfg
    }

    #[test]
    fn checkpoints_resolve_from_every_spelling() {
        let tmp = tempfile::tempdir().unwrap();
        let mut run = RunConfig::default();
        run.checkpoint.dir = tmp.path().join("ck").display().to_string();
        let step = tmp.path().join("ck").join(checkpoint::step_name(30));
        std::fs::create_dir_all(&step).unwrap();
        std::fs::write(step.join("model.safetensors"), b"x").unwrap();
        std::fs::write(step.join("train_state.json"), b"{}").unwrap();
        let want = step.join("model.safetensors");
        assert_eq!(resolve_checkpoint(step.to_str().unwrap(), &run).unwrap(), want);
        assert_eq!(resolve_checkpoint(want.to_str().unwrap(), &run).unwrap(), want);
        assert_eq!(resolve_checkpoint(&run.checkpoint.dir, &run).unwrap(), want); // the root: its newest
        assert_eq!(resolve_checkpoint("step-30", &run).unwrap(), want);
        assert_eq!(resolve_checkpoint("latest", &run).unwrap(), want);
        let e = resolve_checkpoint("step-31", &run).unwrap_err();
        assert_eq!(e.exit(), Exit::Resume);
        assert!(e.to_string().contains("step-31") && e.to_string().contains("not found"), "{e}");
    }

    #[test]
    fn mismatched_checkpoint_exits_8_naming_the_tensor() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("model.safetensors");
        WanModel::init(&nf_model::ModelConfig::tiny(), 0, DType::F32, &Device::Cpu)
            .unwrap()
            .params
            .save_safetensors(&path)
            .unwrap();
        let mut run = RunConfig::default();
        run.job.device = crate::config::DeviceKind::Cpu;
        run.model.layers = 5;
        run.model.mcp.fusion_layers = vec![0, 4];
        let e = load_model(&run, path.to_str().unwrap(), Mode::Standard).unwrap_err();
        assert_eq!(e.exit(), Exit::Resume);
        assert!(e.to_string().contains("blocks.4") && e.to_string().contains("does not fit"), "{e}");
    }

    #[test]
    fn generated_clips_round_trip_through_parquet_and_safetensors() {
        let tmp = tempfile::tempdir().unwrap();
        synth(&tmp.path().join("data"), 2);
        let urls = vec![tmp.path().join("data").display().to_string()];
        let model = WanModel::init(&nf_model::ModelConfig::tiny(), 0, DType::F32, &Device::Cpu).unwrap();
        let clips = read_clips(&urls, None, None).unwrap();
        assert_eq!(clips.len(), 2);
        let sc = SampleConfig { steps: 2, mode: Mode::Parallel, ..SampleConfig::default() };
        let gens: Vec<GeneratedClip> =
            clips.iter().map(|(i, c)| generate_clip(&model, &sc, *i, c, 1, 3, false).unwrap()).collect();
        assert_eq!(gens[0].generated.dims(), &[4, 6, 8, 8]);
        assert_eq!(gens[0].counts.trajectories, 2);
        let pq = tmp.path().join("out/gen.parquet");
        write_output(&pq, &gens, &clips, &sc).unwrap();
        let back = nf_dataset::read_clips(&[pq.display().to_string()], None).unwrap();
        assert_eq!(back.len(), 2);
        assert_eq!(back[0].latents.dims(), &[4, 8, 8, 8]);
        assert!(back[0].clip_id.ends_with("/gen-parallel"), "{}", back[0].clip_id);
        let want = Tensor::cat(&[&gens[0].context, &gens[0].generated], 1).unwrap();
        let d = (back[0].latents.clone() - want).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert_eq!(d, 0.0);
        assert_eq!(back[0].actions.as_ref().unwrap().dims(), &[8, 2, 4]);
        let st = tmp.path().join("gen.safetensors");
        write_output(&st, &gens, &clips, &sc).unwrap();
        let (t, meta) = checkpoint::read_tensors(&st).unwrap();
        assert_eq!(t["generated"].dims(), &[2, 4, 6, 8, 8]);
        assert_eq!(t["context"].dims(), &[2, 4, 2, 8, 8]);
        assert!(meta["clip_ids"].contains("collision-000001"));
        let e = write_output(&tmp.path().join("gen.npy"), &gens, &clips, &sc).unwrap_err();
        assert_eq!(e.exit(), Exit::Usage);
    }

    #[test]
    fn bad_requests_are_usage_errors() {
        let tmp = tempfile::tempdir().unwrap();
        synth(&tmp.path().join("data"), 1);
        let urls = vec![tmp.path().join("data").display().to_string()];
        let model = WanModel::init(&nf_model::ModelConfig::tiny(), 0, DType::F32, &Device::Cpu).unwrap();
        let clips = read_clips(&urls, None, None).unwrap();
        let sc = SampleConfig { steps: 1, ..SampleConfig::default() };
        let (i, clip) = &clips[0];
        let e = generate_clip(&model, &sc, *i, clip, 9, 1, false).unwrap_err();
        assert_eq!(e.exit(), Exit::Usage);
        assert!(e.to_string().contains("16 latent frames") && e.to_string().contains("18"), "{e}");
        let e = generate_clip(&model, &sc, *i, clip, 1, 0, false).unwrap_err();
        assert!(e.to_string().contains("K = 0") && e.exit() == Exit::Usage, "{e}");
        let e = read_clips(&urls, Some(5), None).unwrap_err();
        assert!(e.to_string().contains("only 1 clips"), "{e}");
        let e = generate_clip(&model, &SampleConfig { chunk_size: 6, ..sc }, *i, clip, 1, 1, false).unwrap_err();
        assert!(e.to_string().contains("M = 6"), "{e}");
    }
}
