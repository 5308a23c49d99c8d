//! In-place ops: per-row squared norms, and the master written into the parameters.
#![allow(unused_imports)] // the parent's imports, shared by every kernel file

use super::*;

// ---------------------------------------------------------------- squared norms, master -> parameters

/// Values per row of [`sumsq_rows`] (`SUMSQ_ROW` in `optim.cu`): 32 a
/// thread, so a part of 10⁶ values is ~120 blocks, not the 16 that rows of
/// 2¹⁶ made (too few to keep the memory busy, one part after another).
pub const SUMSQ_ROW: usize = 1 << 13;

/// `Σ x²` of each row of [`SUMSQ_ROW`] values of a contiguous f32 or bf16
/// tensor (the last row shorter), read in place, into `acc[at..at + rows]`
/// (f32): `acc.inplace_op2(&x, &SumsqRows { at })`. One pass over the values
/// in a fixed order (the same bits on every run), where a cast, a square and
/// a candle reduction made three; many tensors' rows share one `acc`, so
/// one transfer reads every partial sum.
pub struct SumsqRows {
    pub at: usize,
}

impl SumsqRows {
    /// Rows of a tensor of `n` values.
    pub fn rows(n: usize) -> usize {
        n.div_ceil(SUMSQ_ROW)
    }
}

impl candle_core::InplaceOp2 for SumsqRows {
    fn name(&self) -> &'static str {
        "nf-sumsq-rows"
    }
    fn cpu_fwd(&self, _: &mut CpuStorage, _: &Layout, _: &CpuStorage, _: &Layout) -> Result<()> {
        candle_core::bail!("SumsqRows runs on CUDA only")
    }
    fn cuda_fwd(&self, acc: &mut CudaStorage, al: &Layout, x: &CudaStorage, xl: &Layout) -> Result<()> {
        let n = xl.shape().elem_count();
        let rows = Self::rows(n);
        if !al.is_contiguous()
            || !xl.is_contiguous()
            || acc.dtype() != DType::F32
            || self.at + rows > al.shape().elem_count()
        {
            candle_core::bail!(
                "SumsqRows wants a contiguous f32 accumulator with room for {rows} rows at {} and a contiguous input: accumulator {:?} {:?}",
                self.at,
                al.shape(),
                acc.dtype()
            );
        }
        if rows == 0 {
            return Ok(());
        }
        let dev = acc.device().clone();
        let f = dev.get_or_load_custom_func(&format!("nf_sumsq_rows_{}", suffix(x.dtype())?), "nf_optim", OPTIM_PTX)?;
        let out = acc.as_cuda_slice_mut::<f32>()?;
        let mut out = out.slice_mut(al.start_offset() + self.at..);
        let mut b = f.builder();
        with_dtype!(x.dtype(), T, {
            let xs = x.as_cuda_slice::<T>()?.slice(xl.start_offset()..);
            b.arg(&xs).arg(&n).arg(&mut out);
            let cfg = LaunchConfig { grid_dim: (rows as u32, 1, 1), block_dim: (256, 1, 1), shared_mem_bytes: 0 };
            // SAFETY: `nf_sumsq_rows_{T}(x, n, out)`: x contiguous with n values of T,
            // one block per row (rows = ⌈n / SUMSQ_ROW⌉) reading below n and writing
            // out[row], `out` at `at` of an accumulator checked to have room for rows.
            unsafe { b.launch(cfg) }.w()?;
        });
        Ok(())
    }
}

/// Writes f32 values into a parameter in place (f32 or bf16, converted in
/// the kernel): `param.inplace_op2(&values, &CastInto)`, `values` a
/// contiguous view with the parameter's element count (a slice of the
/// optimizer's master). One pass, where `to_dtype` then `Var::set` made two.
pub struct CastInto;

impl candle_core::InplaceOp2 for CastInto {
    fn name(&self) -> &'static str {
        "nf-cast-into"
    }
    fn cpu_fwd(&self, _: &mut CpuStorage, _: &Layout, _: &CpuStorage, _: &Layout) -> Result<()> {
        candle_core::bail!("CastInto runs on CUDA only")
    }
    fn cuda_fwd(&self, d: &mut CudaStorage, dl: &Layout, s: &CudaStorage, sl: &Layout) -> Result<()> {
        let n = dl.shape().elem_count();
        if !dl.is_contiguous() || !sl.is_contiguous() || sl.shape().elem_count() != n || s.dtype() != DType::F32 {
            candle_core::bail!(
                "CastInto wants a contiguous destination and a contiguous f32 source of its size: destination {:?}, source {:?} {:?}",
                dl.shape(),
                sl.shape(),
                s.dtype()
            );
        }
        if n == 0 {
            return Ok(());
        }
        let dev = d.device().clone();
        let src = s.as_cuda_slice::<f32>()?.slice(sl.start_offset()..);
        let name = format!("nf_cast_from_f32_{}", suffix(d.dtype())?);
        let f = dev.get_or_load_custom_func(&name, "nf_optim", OPTIM_PTX)?;
        let mut b = f.builder();
        with_dtype!(d.dtype(), T, {
            let dst = d.as_cuda_slice_mut::<T>()?;
            let mut dst = dst.slice_mut(dl.start_offset()..);
            b.arg(&mut dst).arg(&src).arg(&n);
            // SAFETY: `nf_cast_from_f32_{T}(dst, src, n)`: both contiguous with n values,
            // src f32 (checked); one thread per value below n.
            unsafe { b.launch(cfg1(n)) }.w()?;
        });
        Ok(())
    }
}
