//! Whole rollouts ([`generate`], [`generate_timed`]) and loading a model for
//! inference in a mode ([`load_for_inference`], [`strip_mcp`]).

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};

use super::{Conditioning, Generated, Mode, Rollout, SampleConfig};
use crate::config::ModelConfig;
use crate::error::{ModelError, Result};
use crate::model::WanModel;
use crate::params::{ParamBuilder, ParamStore};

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
    Ok(rollout(model, cfg, context, cond, chunks, false)?.0)
}

/// Wall times of a rollout, the device synchronised at each boundary.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RolloutTimes {
    /// The context's commit (and its decoded actions in world-action mode).
    pub prefill_s: f64,
    /// Each trajectory with the commits that follow it, in plan order.
    pub trajectories_s: Vec<f64>,
}

/// [`generate`] with the time of the prefill and of each trajectory (the
/// device synchronised after each, so a time is the chunk's latency).
pub fn generate_timed(
    model: &WanModel,
    cfg: &SampleConfig,
    context: &Tensor,
    cond: &Conditioning,
    chunks: usize,
) -> Result<(Generated, RolloutTimes)> {
    rollout(model, cfg, context, cond, chunks, true)
}

fn rollout(
    model: &WanModel,
    cfg: &SampleConfig,
    context: &Tensor,
    cond: &Conditioning,
    chunks: usize,
    timed: bool,
) -> Result<(Generated, RolloutTimes)> {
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
    cfg.check_cache(d[2] / m, chunks)?;
    let mut times = RolloutTimes::default();
    let mut clock = std::time::Instant::now();
    let mut lap = |acc: &mut f64| -> Result<()> {
        if timed {
            model.device().synchronize()?;
            *acc = clock.elapsed().as_secs_f64();
            clock = std::time::Instant::now();
        }
        Ok(())
    };
    let mut r = Rollout::new(model, cfg, cond, d[0], d[3], d[4])?;
    let mut actions = Vec::with_capacity(chunks + 1);
    actions.extend(r.advance(&context.to_dtype(DType::F32)?.to_device(model.device())?, true)?);
    lap(&mut times.prefill_s)?;
    let mut out = Vec::with_capacity(chunks);
    for (t, &n) in plan.iter().enumerate() {
        let (x, xn) = r.denoise(n == 2)?;
        let new = match xn {
            Some(xn) => Tensor::cat(&[&x, &xn], 2)?, // (B, C, 2M, H, W)
            None => x,
        };
        let decoded = if t + 1 < plan.len() { r.advance(&new, true)? } else { r.finish(&new)? };
        actions.extend(decoded);
        out.push(new);
        let mut dt = 0.0;
        lap(&mut dt)?;
        if timed {
            times.trajectories_s.push(dt);
        }
    }
    let actions = if actions.is_empty() { None } else { Some(Tensor::cat(&actions, 1)?) };
    let generated = Generated {
        latents: Tensor::cat(&out, 2)?,
        actions,
        counts: r.counts(),
        peak_cache_bytes: r.peak_cache_bytes(),
        text_cache_bytes: r.text_cache_bytes(),
        graph_error: r.graph_error().map(str::to_string),
    };
    Ok((generated, times))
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
