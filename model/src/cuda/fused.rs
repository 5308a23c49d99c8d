//! Fused LayerNorm + adaLN modulate, gated residual, RMSNorm (+ RoPE) and
//! GELU(tanh) as candle custom ops with backward, and the fused AdamW step.
//!
//! Modulation is the compact `e (B, G, 6, D)` f32 of `layers::TokenMod`
//! with the token → group map `row_group (L)` and the group ranges
//! `group_start (G + 1)` (u32 on the device).
//!
//! One file per kind: `modulation` (LN + modulate, gated residual), `norm`
//! (RMSNorm + RoPE), `elementwise` (GELU, bias add), `adamw`, `inplace`
//! (squared norms of parts, master → parameters); the launch shapes and
//! the group index live here.

use std::sync::Mutex;

use candle_core::backend::BackendStorage;
use candle_core::cuda_backend::cudarc::driver::{CudaSlice, LaunchConfig, PushKernelArg};
use candle_core::cuda_backend::{CudaDevice, CudaStorage, WrapErr};
use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Storage, Tensor};
use half::bf16;

use super::{cuda_device, wrap, FUSED_PTX, OPTIM_PTX, THREADS};

/// Token → group map of a sequence, on the device.
#[derive(Clone, Debug)]
pub struct GroupIndex {
    /// `(L,)` u32: group of each token.
    pub row_group: Tensor,
    /// `(G + 1,)` u32: first token of each group, then L.
    pub group_start: Tensor,
    pub groups: usize,
}

pub(super) fn suffix(dt: DType) -> Result<&'static str> {
    match dt {
        DType::F32 => Ok("f32"),
        DType::BF16 => Ok("bf16"),
        other => candle_core::bail!("fused kernels support f32 and bf16, not {other:?}"),
    }
}

pub(super) fn cfg1(n: usize) -> LaunchConfig {
    LaunchConfig {
        grid_dim: (n.div_ceil(THREADS as usize) as u32, 1, 1),
        block_dim: (THREADS, 1, 1),
        shared_mem_bytes: 0,
    }
}

/// A thread per 8 of `n` elements, for the grid-stride elementwise kernels
/// (their 8-wide path; the scalar fallback strides over the same grid).
pub(super) fn cfg8(n: usize) -> LaunchConfig {
    cfg1(n.div_ceil(8))
}

pub(super) fn rows_cfg(rows: usize) -> LaunchConfig {
    LaunchConfig { grid_dim: (rows.div_ceil(4) as u32, 1, 1), block_dim: (THREADS, 1, 1), shared_mem_bytes: 0 }
}

/// (b, g, d) grid for the per-group reductions.
pub(super) fn group_cfg(b: usize, g: usize, d: usize) -> LaunchConfig {
    // 32 threads across the columns, 8 columns each and 8 row slices where
    // d % 8 == 0, else 1 column and 32 slices (the kernels' `group_v`)
    let (v, slices) = if d.is_multiple_of(8) { (8, 8) } else { (1, 32) };
    LaunchConfig {
        grid_dim: (d.div_ceil(32 * v) as u32, g as u32, b as u32),
        block_dim: (32, slices, 1),
        shared_mem_bytes: 0,
    }
}

/// Device slice of a contiguous tensor, from its start offset.
macro_rules! view {
    ($t:expr, $ty:ty, $guard:ident) => {
        let $guard = $t.storage_and_layout();
        let Storage::Cuda(cs) = &*$guard.0 else { candle_core::bail!("expected a CUDA tensor") };
        let off = $guard.1.start_offset();
        let $guard = (cs.as_cuda_slice::<$ty>()?.slice(off..), ());
    };
}

macro_rules! with_dtype {
    ($dt:expr, $T:ident, $body:block) => {
        match $dt {
            DType::F32 => {
                type $T = f32;
                $body
            }
            DType::BF16 => {
                type $T = bf16;
                $body
            }
            other => candle_core::bail!("fused kernels support f32 and bf16, not {other:?}"),
        }
    };
}

pub(super) fn dims_rows_d(t: &Tensor) -> Result<(usize, usize)> {
    let d = *t.dims().last().unwrap_or(&0);
    Ok((t.elem_count() / d.max(1), d))
}

mod adamw;
mod elementwise;
mod inplace;
mod modulation;
mod norm;
pub(crate) use adamw::adamw_step;
pub(crate) use elementwise::bias_grad;
pub use elementwise::{BiasAdd, Gelu};
pub use inplace::{CastInto, SumsqRows, SUMSQ_ROW};
pub use modulation::{Gated, LnMod};
pub use norm::RmsRope;
