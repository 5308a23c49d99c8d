//! RMSNorm over the full width, split into heads, with RoPE.
#![allow(unused_imports)] // the parent's imports, shared by every kernel file

use super::elementwise::colsum_rows;
use super::*;

// ---------------------------------------------------------------- RMSNorm (+ RoPE)

pub struct RmsRope {
    pub eps: f32,
    pub head_dim: usize,
    pub seq: usize,
    /// cos, sin `(L, Dh/2)` f32 contiguous, or None (no rotation).
    pub rope: Option<(Tensor, Tensor)>,
    stats: Mutex<Option<Tensor>>,
}

impl RmsRope {
    pub fn new(eps: f64, head_dim: usize, seq: usize, rope: Option<(Tensor, Tensor)>) -> Self {
        Self { eps: eps as f32, head_dim, seq, rope, stats: Mutex::new(None) }
    }
    fn tables(&self, dev: &candle_core::cuda_backend::CudaDevice) -> Result<(Tensor, Tensor, i32)> {
        match &self.rope {
            Some((c, s)) => Ok((c.to_dtype(DType::F32)?.contiguous()?, s.to_dtype(DType::F32)?.contiguous()?, 1)),
            None => {
                let z = Tensor::zeros(1, DType::F32, &candle_core::Device::Cuda(dev.clone()))?;
                Ok((z.clone(), z, 0))
            }
        }
    }
}

/// Rows per block of the RMSNorm backward: enough blocks to fill the card
/// (~512, four 4-warp blocks per SM of an H100 at D = 3072's 48 KiB of dw
/// slices), 4 to 32 rows each. A fixed 32 left wan5b's 2176 rows of q (B = 1)
/// 68 blocks for 132 SMs, and the backward several times slower than the
/// forward (`--profile-ops`; bench/results/LOG.md).
fn rms_bwd_rows(n: usize) -> usize {
    (n / 512).clamp(4, 32)
}

impl CustomOp2 for RmsRope {
    fn name(&self) -> &'static str {
        "nf-rmsnorm-rope"
    }
    fn cpu_fwd(&self, _: &CpuStorage, _: &Layout, _: &CpuStorage, _: &Layout) -> Result<(CpuStorage, Shape)> {
        candle_core::bail!("fused RMSNorm + RoPE runs on CUDA only")
    }
    fn cuda_fwd(&self, x: &CudaStorage, xl: &Layout, w: &CudaStorage, wl: &Layout) -> Result<(CudaStorage, Shape)> {
        if !xl.is_contiguous() || x.dtype() != w.dtype() {
            candle_core::bail!("fused RMSNorm wants contiguous x with w of the same dtype");
        }
        let dev = x.device().clone();
        let d = *xl.dims().last().unwrap();
        let n = xl.shape().elem_count() / d;
        let (cs, sn, use_rope) = self.tables(&dev)?;
        view!(cs, f32, csv);
        view!(sn, f32, snv);
        // SAFETY: written in full below: lane 0 of each row's warp stores its rstd.
        let mut rstd = unsafe { dev.alloc::<f32>(n) }?;
        let (ni, li, di, dhi) = (n as i32, self.seq as i32, d as i32, self.head_dim as i32);
        let out = with_dtype!(x.dtype(), T, {
            let xs = x.as_cuda_slice::<T>()?.slice(xl.start_offset()..);
            let ws = w.as_cuda_slice::<T>()?.slice(wl.start_offset()..);
            // SAFETY: written in full below: each row's warp stores the row, 8 values or
            // a pair at a time (d is even: `ModelConfig::validate`).
            let mut y = unsafe { dev.alloc::<T>(n * d) }?;
            let f =
                dev.get_or_load_custom_func(&format!("nf_rms_rope_fwd_{}", suffix(x.dtype())?), "nf_fused", FUSED_PTX)?;
            let mut b = f.builder();
            b.arg(&xs).arg(&ws).arg(&csv.0).arg(&snv.0).arg(&mut y).arg(&mut rstd);
            b.arg(&ni).arg(&li).arg(&di).arg(&dhi).arg(&use_rope).arg(&self.eps);
            // SAFETY: `nf_rms_rope_fwd_{T}`'s arguments; x contiguous, w of its dtype
            // (checked). Not checked here: w has d values (the contiguous (D,) norm
            // weight, `ops::rms_norm_heads`), and with RoPE the tables are
            // (seq, head_dim / 2) (`tables` makes them contiguous f32, `RopeTable::new` a
            // row per position; the kernel reads row r % seq, column < head_dim / 2).
            // Without RoPE the 1-value dummies are never read.
            unsafe { b.launch(rows_cfg(n)) }.w()?;
            CudaStorage::wrap_cuda_slice(y, dev.clone())
        });
        *self.stats.lock().unwrap_or_else(|p| p.into_inner()) = Some(wrap(rstd, &dev, n));
        Ok((out, xl.shape().clone()))
    }
    fn bwd(&self, x: &Tensor, w: &Tensor, _y: &Tensor, dy: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let Some(rstd) = self.stats.lock().unwrap_or_else(|p| p.into_inner()).clone() else {
            candle_core::bail!("RMSNorm backward without its forward")
        };
        let dev = cuda_device(x)?;
        let (x, w, dy) = (x.contiguous()?, w.contiguous()?, dy.to_dtype(x.dtype())?.contiguous()?);
        let (n, d) = dims_rows_d(&x)?;
        let (cs, sn, use_rope) = self.tables(&dev)?;
        view!(cs, f32, csv);
        view!(sn, f32, snv);
        view!(rstd, f32, rv);
        let rows = rms_bwd_rows(n);
        let blocks = n.div_ceil(rows);
        // SAFETY: written in full below: every block, rows or none, stores its row.
        let mut part = unsafe { dev.alloc::<f32>(blocks * d) }?; // every block writes its row
        let (ni, li, di, dhi, rpb) = (n as i32, self.seq as i32, d as i32, self.head_dim as i32, rows as i32);
        let dx = with_dtype!(x.dtype(), T, {
            view!(x, T, xv);
            view!(w, T, wv);
            view!(dy, T, dyv);
            // SAFETY: written in full below: the blocks' row ranges cover all n rows,
            // and each row's warp stores all d.
            let mut dx = unsafe { dev.alloc::<T>(n * d) }?;
            let f =
                dev.get_or_load_custom_func(&format!("nf_rms_rope_bwd_{}", suffix(x.dtype())?), "nf_fused", FUSED_PTX)?;
            let cfg = LaunchConfig {
                grid_dim: (blocks as u32, 1, 1),
                block_dim: (THREADS, 1, 1),
                shared_mem_bytes: (4 * d * 4) as u32, // a dw slice per warp
            };
            let mut b = f.builder();
            b.arg(&xv.0).arg(&wv.0).arg(&csv.0).arg(&snv.0).arg(&dyv.0).arg(&rv.0).arg(&mut dx).arg(&mut part);
            b.arg(&ni).arg(&li).arg(&di).arg(&dhi).arg(&use_rope).arg(&rpb);
            // SAFETY: `nf_rms_rope_bwd_{T}`'s arguments; x, w, dy contiguous (above), dy
            // of x's shape and dtype, rstd the n values this op's forward saved, tables
            // as in the forward; the shared memory is the kernel's 4·d f32.
            unsafe { b.launch(cfg) }.w()?;
            wrap(dx, &dev, x.shape().clone())
        });
        let dw = colsum_rows(&dev, &part, blocks, d)?;
        Ok((Some(dx), Some(wrap(dw, &dev, d).to_dtype(w.dtype())?)))
    }
}
