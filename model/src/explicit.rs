//! Explicit-batch evaluation: a safetensors file that holds a batch and every
//! random quantity of the step, so that the loss terms can be recomputed by an
//! independent implementation (e.g. the PyTorch reference) and compared.
//!
//! Tensor names (B = batch, F = frames):
//! - `latents` `(B, C, F, H, W)` f32; `text` `(B, L_text, text_dim)`; `actions` `(B, F, A, action_dim)`;
//! - `chunk_size`, `window`: `[1]` i64;
//! - `video.ids` `(B, F)` i64, `video.noise` like `latents`;
//! - `history.ids`/`history.noise`: present iff noisy-history augmentation is on;
//! - `action.ids` `(B, F)`, `action.noise` like `actions`;
//! - `mcp.{k}.ids`, `mcp.{k}.noise` for k = 1..K (noise on the shifted target).
//!
//! Schedule ids index the grid `σ_i = 1 − i/T` of the stream's schedule.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};

use crate::config::ModelConfig;
use crate::draws::{Batch, StepDraws};
use crate::error::{ModelError, Result};

/// Writes `batch` and `draws` to `path`.
pub fn save(path: &Path, batch: &Batch, draws: &StepDraws) -> Result<()> {
    let dims = batch.latents.dims();
    let mut m: HashMap<String, Tensor> = draws.to_tensors(dims[0], dims[2])?;
    m.insert("latents".into(), batch.latents.to_dtype(DType::F32)?);
    if let Some(t) = &batch.text {
        m.insert("text".into(), t.to_dtype(DType::F32)?);
    }
    if let Some(a) = &batch.actions {
        m.insert("actions".into(), a.to_dtype(DType::F32)?);
    }
    candle_core::safetensors::save(&m, path)?;
    Ok(())
}

/// Reads a batch and its draws from `path` for a model of config `cfg`.
pub fn load(path: &Path, cfg: &ModelConfig, device: &Device) -> Result<(Batch, StepDraws)> {
    let m = candle_core::safetensors::load(path, device).map_err(|e| ModelError::Io {
        context: format!("reading explicit batch {}", path.display()),
        source: std::io::Error::other(e.to_string()),
    })?;
    let f32_of = |name: &str| -> Result<Option<Tensor>> {
        m.get(name).map(|t| t.to_dtype(DType::F32).map_err(ModelError::from)).transpose()
    };
    let latents = f32_of("latents")?.ok_or_else(|| ModelError::MissingTensor("latents".into()))?;
    let batch = Batch { latents, text: f32_of("text")?, actions: f32_of("actions")? };
    let draws = StepDraws::from_tensors(&m, cfg.mcp.depths, device)?;
    Ok((batch, draws))
}
