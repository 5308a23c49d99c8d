//! Fused CUDA kernels (feature `cuda`): candle custom ops with forward and
//! backward, `.cu` sources in `model/kernels/` compiled to PTX by build.rs
//! and JIT-loaded through cudarc. `ops` dispatches to them for CUDA tensors.
//!
//! - [`flash`] — block-masked flash attention (self and cross), fwd + bwd
//! - [`gemm`] — the Linear as one cuBLASLt GEMM with the bias in its epilogue
//! - [`graph`] — CUDA-graph capture and replay of a closure's launches (generation's denoising passes)
//! - [`fused`] — LayerNorm + adaLN modulate, gated residual, RMSNorm + RoPE, GELU(tanh), AdamW
//! - [`multi`] — the optimizer phase over every parameter tensor in one launch each
//! - [`rng`] — the step's noise generated on the device (`crate::philox`)
//! - [`upload`] — host batches copied through pinned buffers, without a stall
//!
//! # Soundness of the `unsafe` blocks
//!
//! Each is an allocation left uninitialised, a kernel launch through cudarc,
//! a cuBLASLt call or a driver call, with a `// SAFETY:` comment saying what
//! it relies on. What they all rely on:
//! - **One stream.** Allocations (stream-ordered `cuMemAllocAsync`), the
//!   launches (`get_or_load_custom_func(..).builder()`), the cuBLASLt handle
//!   and the frees of dropped buffers (`cuMemFreeAsync`) all go on the
//!   device's one stream, the one candle runs its own ops on. So a kernel
//!   starts after the work that wrote its inputs, and memory freed after a
//!   launch is not reused before the kernel is done. That also holds for
//!   the raw addresses [`multi`] passes, which cudarc does not track.
//! - **Arguments mirror the `extern "C"` signature** in `model/kernels/*.cu`,
//!   in order and type: `i32` = `int`, `u32` = `unsigned` / `uint32_t` (and
//!   the u32 mask tags = `const int*`), `usize` = `size_t`, `u64` =
//!   `unsigned long long`, `f32` = `float`, a `CudaSlice` / `CudaView` of
//!   `T` = a pointer to `T` (`bf16` = `__nv_bfloat16`).
//! - **Lengths.** A kernel indexes only below the counts it is passed. Each
//!   comment says where the buffers were checked against those counts, or,
//!   where these modules do not check them, which caller makes them hold.
//! - **Uninitialised outputs** are written in full by the launch that
//!   follows, before anything reads them; on an error they are dropped
//!   unread.

pub mod flash;
pub mod fused;
pub mod gemm;
pub mod graph;
pub mod multi;
pub mod rng;
pub mod upload;

use candle_core::cuda_backend::{CudaDevice, CudaStorage};
use candle_core::op::BackpropOp;
use candle_core::{Device, Result, Shape, Storage, Tensor};

/// Which kernel sources the embedded PTX was compiled from (build.rs's
/// `kernels_digest`), as `worker check-kernels` prints it and
/// `bench/pack-gpu.sh` looks for it in the binary.
pub const KERNELS_DIGEST: &str = concat!("nf-kernels-digest:", env!("NF_KERNELS_DIGEST"));

pub(crate) const FLASH_PTX: &str = include_str!(concat!(env!("OUT_DIR"), "/flash_attn.ptx"));
/// The flash forward and deterministic backward on Hopper's warpgroup MMA (`kernels/flash_wgmma.cu`,
/// sm_90a), module `nf_flash_wg`: loaded only with `kernels.flash_wgmma`.
pub(crate) const FLASH_WG_PTX: &str = include_str!(concat!(env!("OUT_DIR"), "/flash_wgmma.ptx"));
pub(crate) const FUSED_PTX: &str = include_str!(concat!(env!("OUT_DIR"), "/fused.ptx"));
/// The optimizer phase's kernels (`kernels/optim.cu`: AdamW, squared norms,
/// the master written back), module `nf_optim`.
pub(crate) const OPTIM_PTX: &str = include_str!(concat!(env!("OUT_DIR"), "/optim.ptx"));
pub(crate) const RNG_PTX: &str = include_str!(concat!(env!("OUT_DIR"), "/rng.ptx"));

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
    Tensor::from_storage(
        Storage::Cuda(CudaStorage::wrap_cuda_slice(slice, dev.clone())),
        shape,
        BackpropOp::none(),
        false,
    )
}

/// Whether the fused kernels may be used for this tensor: a CUDA device,
/// and `kernels.fused` on (off: the composite path, for A/B runs).
pub fn enabled_for(t: &Tensor) -> bool {
    enabled_on(t.device())
}

/// [`enabled_for`] a tensor on `dev`.
pub fn enabled_on(dev: &candle_core::Device) -> bool {
    dev.is_cuda() && crate::kernels::current().fused
}

/// Whether the Linear goes through [`gemm::LinearBias`]: on unless
/// `kernels.linear_lt = false` (candle's matmul + the fused bias add, for A/B runs).
/// On by default because its check-kernels rows pass on a device (run
/// twice, the same bits) and, against it off, it made the step
/// faster and the pool's peak smaller (bench/results/LOG.md).
pub fn linear_lt_enabled() -> bool {
    crate::kernels::current().linear_lt
}

/// The stream-ordered memory pool candle allocates from.
///
/// cudarc allocates every tensor with `cuMemAllocAsync` from the device's
/// default pool, whose release threshold is 0: at every synchronisation (a
/// loss read, a phase timer, a host copy) the driver takes back all freed
/// memory, and the next step maps it again, allocation by allocation.
/// PyTorch's caching allocator keeps what it has reserved; [`retain_freed_memory`]
/// makes the pool do the same. [`high_water`] reads the pool's peaks, the
/// analogues of `torch.cuda.max_memory_allocated` / `max_memory_reserved`.
pub mod pool {
    use candle_core::cuda_backend::cudarc::driver::sys;
    use candle_core::cuda_backend::CudaDevice;
    use candle_core::Result;

    fn default_pool(dev: &CudaDevice) -> Result<sys::CUmemoryPool> {
        dev.default_memory_pool().map_err(|e| {
            candle_core::Error::Msg(format!(
                "default memory pool of CUDA device {}: {e}",
                dev.cuda_stream().context().cu_device()
            ))
        })
    }

    fn attr(pool: sys::CUmemoryPool, a: sys::CUmemPool_attribute, set: Option<u64>) -> Result<u64> {
        let mut v: u64 = set.unwrap_or(0);
        let p = &mut v as *mut u64 as *mut core::ffi::c_void;
        // SAFETY: `pool` is the device's default pool (`cuDeviceGetDefaultMemPool` of
        // a live context) and `p` points at `v`, a live u64. Every attribute this
        // module passes (release threshold; used and reserved memory, current and
        // high) is a `cuuint64_t` one, so the driver reads or writes exactly those 8
        // bytes; the high-water ones are only set to 0, the reset the driver accepts.
        let r = unsafe {
            if set.is_some() {
                sys::cuMemPoolSetAttribute(pool, a, p)
            } else {
                sys::cuMemPoolGetAttribute(pool, a, p)
            }
        };
        r.result().map_err(|e| candle_core::Error::Msg(format!("memory pool attribute {a:?}: {e}")))?;
        Ok(v)
    }

    /// Freed memory stays in the pool across synchronisations.
    pub fn retain_freed_memory(dev: &CudaDevice) -> Result<()> {
        attr(default_pool(dev)?, sys::CUmemPool_attribute::CU_MEMPOOL_ATTR_RELEASE_THRESHOLD, Some(u64::MAX))
            .map(|_| ())
    }

    /// Gives the driver back what the pool holds beyond the tensors alive
    /// now (after the device has synchronised): setup's transients (the
    /// f32 copies a master is built from) would otherwise stay reserved for
    /// the whole run, since freed memory is kept ([`retain_freed_memory`]).
    pub fn trim(dev: &CudaDevice) -> Result<()> {
        dev.trim_memory_pool().map_err(|e| candle_core::Error::Msg(format!("trimming the CUDA memory pool: {e}")))
    }

    /// (bytes in use by tensors, bytes the pool holds) now.
    pub fn current(dev: &CudaDevice) -> Result<(u64, u64)> {
        let p = default_pool(dev)?;
        Ok((
            attr(p, sys::CUmemPool_attribute::CU_MEMPOOL_ATTR_USED_MEM_CURRENT, None)?,
            attr(p, sys::CUmemPool_attribute::CU_MEMPOOL_ATTR_RESERVED_MEM_CURRENT, None)?,
        ))
    }

    /// (peak bytes in use by tensors, peak bytes the pool held) since the last [`reset_high_water`].
    pub fn high_water(dev: &CudaDevice) -> Result<(u64, u64)> {
        let p = default_pool(dev)?;
        Ok((
            attr(p, sys::CUmemPool_attribute::CU_MEMPOOL_ATTR_USED_MEM_HIGH, None)?,
            attr(p, sys::CUmemPool_attribute::CU_MEMPOOL_ATTR_RESERVED_MEM_HIGH, None)?,
        ))
    }

    /// With `NF_MEM_TRACE=1`: synchronises and prints the pool's use now
    /// and its peak since the last trace, labelled (a diagnostic: where in a
    /// step the memory goes). Otherwise nothing.
    pub fn trace(dev: &CudaDevice, label: &str) {
        if !crate::memtrace_on() {
            return;
        }
        let gib = |b: u64| b as f64 / (1u64 << 30) as f64;
        let _ = dev.cuda_stream().synchronize();
        if let (Ok((u, _)), Ok((hu, _))) = (current(dev), high_water(dev)) {
            eprintln!("memtrace {label}: in use {:.3} GiB, peak since last {:.3} GiB", gib(u), gib(hu));
            let _ = reset_high_water(dev);
        }
    }

    /// Restarts both peaks from the current use.
    pub fn reset_high_water(dev: &CudaDevice) -> Result<()> {
        let p = default_pool(dev)?;
        attr(p, sys::CUmemPool_attribute::CU_MEMPOOL_ATTR_USED_MEM_HIGH, Some(0))?;
        attr(p, sys::CUmemPool_attribute::CU_MEMPOOL_ATTR_RESERVED_MEM_HIGH, Some(0)).map(|_| ())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every kernel the host code loads by name is an entry of the PTX it
    /// loads it from: a missing one fails only when a GPU first calls it
    /// ("named symbol not found"), as the unlaunched multi-tensor AdamW
    /// entries of build c4c7238 did in `worker check-kernels`. Needs no GPU
    /// (the PTX is text); `bench/pack-gpu.sh` runs it before packing.
    #[test]
    fn every_kernel_the_host_loads_is_in_its_ptx() {
        let entries = |ptx: &str| -> Vec<String> {
            ptx.split(".entry ")
                .skip(1)
                .map(|s| s.split(|c: char| c == '(' || c.is_whitespace()).next().unwrap_or("").to_string())
                .collect()
        };
        let mut want: Vec<(&str, String)> = vec![];
        for t in ["f32", "bf16"] {
            for k in
                ["gelu_fwd", "gelu_bwd", "bias_add", "bias_grad_part", "ln_mod_fwd", "ln_mod_bwd_dx", "ln_mod_bwd_de"]
            {
                want.push((FUSED_PTX, format!("nf_{k}_{t}")));
            }
            for k in ["gated_fwd", "gated_bwd_dy", "gated_bwd_de", "rms_rope_fwd", "rms_rope_bwd"] {
                want.push((FUSED_PTX, format!("nf_{k}_{t}")));
            }
            for k in ["sumsq_rows", "sumsq_rows_multi", "cast_from_f32", "cast_from_f32_multi"] {
                want.push((OPTIM_PTX, format!("nf_{k}_{t}")));
            }
        }
        want.push((FUSED_PTX, "nf_colsum_rows".into()));
        for g in ["f32", "bf16g"] {
            want.push((OPTIM_PTX, format!("nf_adamw_{g}")));
            want.push((OPTIM_PTX, format!("nf_adamw_multi_{g}")));
            for p in ["f32", "bf16"] {
                want.push((OPTIM_PTX, format!("nf_adamw_multi_w_{g}_{p}")));
            }
        }
        for d in [16, 32, 64, 128] {
            for k in ["fwd", "bwd", "bwd_dq"] {
                want.push((FLASH_PTX, format!("nf_flash_{k}_d{d}")));
            }
        }
        for d in [16, 32, 64, 128] {
            for k in ["fwd_mt2", "bwd_dq_mt2"] {
                want.push((FLASH_PTX, format!("nf_flash_{k}_d{d}")));
            }
        }
        for name in ["nf_flash_fwd_mt2k32_d128", "nf_flash_fwd_k32_d128", "nf_flash_bwd_dq_k32_d128"] {
            want.push((FLASH_PTX, name.into()));
        }
        for d in [64, 128] {
            for k in ["fwd_wg", "bwd_wg", "bwd_dq_wg"] {
                want.push((FLASH_WG_PTX, format!("nf_flash_{k}_d{d}")));
            }
        }
        want.push((FLASH_PTX, "nf_flash_fwd_combine".into()));
        want.push((FLASH_PTX, "nf_flash_bwd_dot".into()));
        want.push((RNG_PTX, "nf_philox_normal_f32".into()));
        want.push((RNG_PTX, "nf_philox_bits".into()));
        let missing: Vec<&String> =
            want.iter().filter(|(ptx, name)| !entries(ptx).contains(name)).map(|(_, n)| n).collect();
        assert!(missing.is_empty(), "kernels missing from their PTX: {missing:?}");
    }
}
