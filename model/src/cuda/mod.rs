//! Fused CUDA kernels (feature `cuda`): candle custom ops with forward and
//! backward, `.cu` sources in `model/kernels/` compiled to PTX by build.rs
//! and JIT-loaded through cudarc. `ops` dispatches to them for CUDA tensors.
//!
//! - [`flash`] — block-masked flash attention (self and cross), fwd + bwd
//! - [`fused`] — LayerNorm + adaLN modulate, gated residual, RMSNorm + RoPE, GELU(tanh), AdamW

pub mod flash;
pub mod fused;

use candle_core::cuda_backend::{CudaDevice, CudaStorage};
use candle_core::op::BackpropOp;
use candle_core::{Device, Result, Shape, Storage, Tensor};

pub(crate) const FLASH_PTX: &str = include_str!(concat!(env!("OUT_DIR"), "/flash_attn.ptx"));
pub(crate) const FUSED_PTX: &str = include_str!(concat!(env!("OUT_DIR"), "/fused.ptx"));

/// Threads per block of every kernel here.
pub(crate) const THREADS: u32 = 128;

pub(crate) fn cuda_device(t: &Tensor) -> Result<CudaDevice> {
    match t.device() {
        Device::Cuda(d) => Ok(d.clone()),
        _ => candle_core::bail!("expected a CUDA tensor"),
    }
}

/// Wraps a device buffer as a tensor (no autograd history).
pub(crate) fn wrap<T: candle_core::cuda_backend::CudaDType>(
    slice: candle_core::cuda_backend::cudarc::driver::CudaSlice<T>,
    dev: &CudaDevice,
    shape: impl Into<Shape>,
) -> Tensor {
    Tensor::from_storage(Storage::Cuda(CudaStorage::wrap_cuda_slice(slice, dev.clone())), shape, BackpropOp::none(), false)
}

/// Whether the fused kernels may be used for this tensor: a CUDA device,
/// and not switched off by `NF_FUSED=0` (to measure the composite path).
pub fn enabled_for(t: &Tensor) -> bool {
    t.device().is_cuda() && std::env::var("NF_FUSED").map(|v| v != "0").unwrap_or(true)
}
