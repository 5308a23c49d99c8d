//! The step's normals written by the device (`kernels/rng.cu`): the values
//! of [`crate::philox::Span`], without a host draw or a copy.

use candle_core::cuda_backend::cudarc::driver::{LaunchConfig, PushKernelArg};
use candle_core::cuda_backend::{CudaDevice, WrapErr};
use candle_core::{Result, Tensor};

use super::{wrap, RNG_PTX, THREADS};
use crate::philox::Span;

fn launch_cfg(span: &Span) -> LaunchConfig {
    let blocks = (span.samples * span.per_sample.div_ceil(4)).div_ceil(THREADS as usize);
    // grid-stride: a few waves of the card are enough
    LaunchConfig { grid_dim: (blocks.clamp(1, 65_535) as u32, 1, 1), block_dim: (THREADS, 1, 1), shared_mem_bytes: 0 }
}

fn run(span: &Span, dev: &CudaDevice, kernel: &str, out_len: usize, f32_out: bool) -> Result<Tensor> {
    let f = dev.get_or_load_custom_func(kernel, "nf_rng", RNG_PTX)?;
    let (klo, khi) = (span.key[0], span.key[1]);
    let (first, samples, per) = (span.first_sample, span.samples as u64, span.per_sample as u64);
    if f32_out {
        // SAFETY: written in full by the launch below (every j < per_sample of every sample).
        let mut out = unsafe { dev.alloc::<f32>(out_len.max(1)) }?;
        let mut b = f.builder();
        b.arg(&mut out).arg(&klo).arg(&khi).arg(&first).arg(&samples).arg(&per);
        // SAFETY: `nf_philox_normal_f32(float*, unsigned, unsigned, u64, u64, u64)`; it
        // writes out[s·per + j] for s < samples, j < per: out_len = samples · per here.
        unsafe { b.launch(launch_cfg(span)) }.w()?;
        Ok(wrap(out, dev, out_len.max(1)).narrow(0, 0, out_len)?)
    } else {
        // SAFETY: written in full by the launch below (4 words per block of every sample).
        let mut out = unsafe { dev.alloc::<u32>(out_len.max(1)) }?;
        let mut b = f.builder();
        b.arg(&mut out).arg(&klo).arg(&khi).arg(&first).arg(&samples).arg(&per);
        // SAFETY: `nf_philox_bits(unsigned*, unsigned, unsigned, u64, u64, u64)`; it writes
        // 4 · ceil(per / 4) words per sample: out_len, as `bits` computes it.
        unsafe { b.launch(launch_cfg(span)) }.w()?;
        Ok(wrap(out, dev, out_len.max(1)).narrow(0, 0, out_len)?)
    }
}

/// The span's normals, `(samples · per_sample,)` f32 on the device.
pub fn normals(span: &Span, dev: &CudaDevice) -> Result<Tensor> {
    run(span, dev, "nf_philox_normal_f32", span.len(), true)
}

/// The span's raw Philox words, as [`Span::bits_host`].
pub fn bits(span: &Span, dev: &CudaDevice) -> Result<Tensor> {
    run(span, dev, "nf_philox_bits", span.samples * span.per_sample.div_ceil(4) * 4, false)
}
