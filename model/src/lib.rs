//! # nf-model — the Next Forcing network and objective
//!
//! Pure tensors, no I/O beyond safetensors weights: a Wan2.2-style causal
//! video diffusion transformer (the "main model"), the chain of multi-chunk
//! prediction (MCP) modules, and the teacher-forced flow-matching objective
//! of the Next Forcing paper (`../shared/paper/next-forcing.tex`, §3 and
//! Appendix A–C), on candle.
//!
//! ```no_run
//! use nf_model::{ModelConfig, ObjectiveConfig, Objective, WanModel};
//! # fn main() -> nf_model::Result<()> {
//! let cfg = ModelConfig::tiny();
//! let model = WanModel::init(&cfg, 0, candle_core::DType::F32, &candle_core::Device::Cpu)?;
//! let objective = Objective::new(&ObjectiveConfig::default());
//! # Ok(()) }
//! ```
//!
//! Modules (the table of contents):
//! - [`config`]    — `ModelConfig` (presets tiny / small / wan5b), `ObjectiveConfig`
//! - [`error`]     — typed errors with tensor names and shapes
//! - [`rng`]       — keyed deterministic random numbers
//! - [`params`]    — name-sorted parameter store, seeded init, strict loading
//! - [`ops`]       — the hot primitives (one place to fuse), all differentiable
//! - `cuda`        — (feature `cuda`) fused CUDA kernels behind `ops`: flash attention, LN-modulate, RMSNorm+RoPE, GELU, AdamW
//! - [`layers`]    — embeddings, 3D RoPE, attention, the Wan block, heads
//! - [`mask`]      — the teacher-forcing block mask with the attention window
//! - [`schedule`]  — shifted sigma schedule, timestep sampling, loss weights
//! - [`mcp`]       — chunk shift, fusion MLP, the causal chain of depths
//! - [`model`]     — `WanModel`: backbone + heads + MCP chain
//! - [`backbone`]  — warm start from a pretrained backbone: file tensors ↔ parameters (`McpInit`)
//! - [`draws`]     — `Batch` and `StepDraws`: every random quantity of a step
//! - [`objective`] — `forward_train` → `Losses {video, action, mcp[k], total}`
//! - [`sample`]    — inference: KV cache, zero-overhead (standard) and parallel-chunk modes
//! - [`recompute`] — activation recomputation per block (`objective.recompute`)
//! - [`explicit`]  — explicit-batch evaluation files (safetensors)
//! - [`flops`]     — FLOP counts of a training step (main vs MCP)

pub mod adamw;
pub mod backbone;
pub mod config;
#[cfg(feature = "cuda")]
pub mod cuda;
pub mod draws;
pub mod error;
pub mod explicit;
pub mod flops;
pub mod kernels;
pub mod layers;
pub mod mask;
pub mod mcp;
pub mod model;
pub mod objective;
pub mod ops;
pub mod params;
pub mod philox;
pub mod recompute;
pub mod rng;
pub mod sample;
pub mod schedule;

pub use config::{McpConfig, ModelConfig, ObjectiveConfig, Recompute};
pub use draws::{Batch, BatchDims, NoiseDraw, StepDraws};
pub use error::{ModelError, Result};
pub use kernels::KernelConfig;
pub use model::WanModel;
pub use objective::{LossValues, Losses, Objective, PendingValues};
pub use params::{Init, ParamBuilder, ParamStore};
pub use rng::Rng;

/// CUDA device `ordinal` as training and inference use it: with the `cuda`
/// feature, its memory pool keeps freed memory across synchronisations
/// (`cuda::pool`), as PyTorch's caching allocator does, unless
/// `kernels.pool_retain` is off (to measure the driver's default). Without
/// CUDA support, candle's error.
pub fn cuda_device(ordinal: usize) -> candle_core::Result<candle_core::Device> {
    let dev = candle_core::Device::new_cuda(ordinal)?;
    #[cfg(feature = "cuda")]
    if let (candle_core::Device::Cuda(d), true) = (&dev, kernels::current().pool_retain) {
        cuda::pool::retain_freed_memory(d)?;
    }
    Ok(dev)
}

/// After setup (model and optimizer state built): the CUDA memory pool
/// gives the driver back what setup freed (`cuda::pool::trim`), which it
/// would otherwise keep for the whole run. Nothing to do elsewhere.
pub fn release_setup_memory(dev: &candle_core::Device) -> candle_core::Result<()> {
    #[cfg(feature = "cuda")]
    if let candle_core::Device::Cuda(d) = dev {
        return cuda::pool::trim(d);
    }
    let _ = dev;
    Ok(())
}

/// [`cuda::pool::trace`] for a CUDA device (`NF_MEM_TRACE=1`); nothing elsewhere.
pub fn memtrace(device: &candle_core::Device, label: &str) {
    #[cfg(feature = "cuda")]
    if let (candle_core::Device::Cuda(d), true) = (device, memtrace_on()) {
        cuda::pool::trace(d, label);
    }
    let _ = (device, label);
}

/// Whether `NF_MEM_TRACE=1` (read once): callers that build a label test it first.
pub fn memtrace_on() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| std::env::var("NF_MEM_TRACE").is_ok_and(|v| v == "1"))
}
