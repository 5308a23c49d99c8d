//! GELU(tanh) and the bias add, with its fixed-order column-sum backward.
#![allow(unused_imports)] // the parent's imports, shared by every kernel file

use super::*;

// ---------------------------------------------------------------- GELU

pub struct Gelu;

impl CustomOp1 for Gelu {
    fn name(&self) -> &'static str {
        "nf-gelu-tanh"
    }
    fn cpu_fwd(&self, _: &CpuStorage, _: &Layout) -> Result<(CpuStorage, Shape)> {
        candle_core::bail!("fused GELU runs on CUDA only")
    }
    fn cuda_fwd(&self, x: &CudaStorage, xl: &Layout) -> Result<(CudaStorage, Shape)> {
        if !xl.is_contiguous() {
            candle_core::bail!("fused GELU wants a contiguous input");
        }
        let dev = x.device().clone();
        let n = xl.shape().elem_count();
        let out = with_dtype!(x.dtype(), T, {
            let xs = x.as_cuda_slice::<T>()?.slice(xl.start_offset()..);
            // SAFETY: written in full below (a grid-stride loop over all n values).
            let mut y = unsafe { dev.alloc::<T>(n) }?;
            let f =
                dev.get_or_load_custom_func(&format!("nf_gelu_fwd_{}", suffix(x.dtype())?), "nf_fused", FUSED_PTX)?;
            let mut b = f.builder();
            b.arg(&xs).arg(&mut y).arg(&n);
            // SAFETY: `nf_gelu_fwd_{T}(x, y, n)`: x contiguous (checked), n values each.
            unsafe { b.launch(cfg8(n)) }.w()?;
            CudaStorage::wrap_cuda_slice(y, dev.clone())
        });
        Ok((out, xl.shape().clone()))
    }
    fn bwd(&self, x: &Tensor, _y: &Tensor, dy: &Tensor) -> Result<Option<Tensor>> {
        let dev = cuda_device(x)?;
        let (x, dy) = (x.contiguous()?, dy.to_dtype(x.dtype())?.contiguous()?);
        let n = x.elem_count();
        let dx = with_dtype!(x.dtype(), T, {
            view!(x, T, xv);
            view!(dy, T, dyv);
            // SAFETY: written in full below (a grid-stride loop over all n values).
            let mut dx = unsafe { dev.alloc::<T>(n) }?;
            let f =
                dev.get_or_load_custom_func(&format!("nf_gelu_bwd_{}", suffix(x.dtype())?), "nf_fused", FUSED_PTX)?;
            let mut b = f.builder();
            b.arg(&xv.0).arg(&dyv.0).arg(&mut dx).arg(&n);
            // SAFETY: `nf_gelu_bwd_{T}(x, dy, dx, n)`: x, dy contiguous (above), dy of
            // x's shape and dtype, n values each.
            unsafe { b.launch(cfg8(n)) }.w()?;
            wrap(dx, &dev, x.shape().clone())
        });
        Ok(Some(dx))
    }
}

// ---------------------------------------------------------------- bias add

/// `y = x + b` with `b (D,)` broadcast over the rows of `x (…, D)` (the
/// Linear's bias): one elementwise pass, where candle's broadcast add
/// computes a strided index per element (it took twice the GEMMs' time in the small
/// preset's forward). Backward: `dx = dy`, `db` = column sums of `dy` in
/// f32, in a fixed order.
pub struct BiasAdd;

/// Rows per partial sum of the bias gradient (`BG_ROWS` in fused.cu).
const BG_ROWS: usize = 64;

impl CustomOp2 for BiasAdd {
    fn name(&self) -> &'static str {
        "nf-bias-add"
    }
    fn cpu_fwd(&self, _: &CpuStorage, _: &Layout, _: &CpuStorage, _: &Layout) -> Result<(CpuStorage, Shape)> {
        candle_core::bail!("fused bias add runs on CUDA only")
    }
    fn cuda_fwd(&self, x: &CudaStorage, xl: &Layout, b: &CudaStorage, bl: &Layout) -> Result<(CudaStorage, Shape)> {
        let d = *xl.dims().last().unwrap_or(&0);
        if !xl.is_contiguous() || !bl.is_contiguous() || bl.dims() != [d] || x.dtype() != b.dtype() {
            candle_core::bail!(
                "fused bias add wants a contiguous input (…, D) and a bias (D,) of its dtype: input {:?} {:?}, bias {:?} {:?}",
                xl.dims(),
                x.dtype(),
                bl.dims(),
                b.dtype()
            );
        }
        let dev = x.device().clone();
        let n = xl.shape().elem_count();
        let du = d as u32;
        let out = with_dtype!(x.dtype(), T, {
            let xs = x.as_cuda_slice::<T>()?.slice(xl.start_offset()..);
            let bs = b.as_cuda_slice::<T>()?.slice(bl.start_offset()..);
            // SAFETY: written in full below (a thread per value); n = 0: nothing to read.
            let mut y = unsafe { dev.alloc::<T>(n) }?;
            if n > 0 {
                let f =
                    dev.get_or_load_custom_func(&format!("nf_bias_add_{}", suffix(x.dtype())?), "nf_fused", FUSED_PTX)?;
                let mut bld = f.builder();
                bld.arg(&xs).arg(&bs).arg(&mut y).arg(&n).arg(&du);
                // SAFETY: `nf_bias_add_{T}(x, b, y, n, D)`: x contiguous with n values, b
                // contiguous with exactly d of x's dtype (checked), so b[i % d] is in range.
                unsafe { bld.launch(cfg1(n)) }.w()?;
            }
            CudaStorage::wrap_cuda_slice(y, dev.clone())
        });
        Ok((out, xl.shape().clone()))
    }
    fn bwd(&self, _x: &Tensor, b: &Tensor, _y: &Tensor, dy: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        Ok((Some(dy.clone()), Some(bias_grad(dy, b)?)))
    }
}

/// Column sums of `part (rows, d)` f32, in a fixed order (`nf_colsum_rows`).
pub(super) fn colsum_rows(dev: &CudaDevice, part: &CudaSlice<f32>, rows: usize, d: usize) -> Result<CudaSlice<f32>> {
    // SAFETY: written in full below: thread row 0 stores out[c] for each c < d.
    let mut out = unsafe { dev.alloc::<f32>(d) }?;
    let f = dev.get_or_load_custom_func("nf_colsum_rows", "nf_fused", FUSED_PTX)?;
    let (ri, di) = (rows as i32, d as i32);
    let mut b = f.builder();
    b.arg(part).arg(&mut out).arg(&ri).arg(&di);
    let cfg = LaunchConfig { grid_dim: (d.div_ceil(32) as u32, 1, 1), block_dim: (32, 8, 1), shared_mem_bytes: 0 };
    // SAFETY: `nf_colsum_rows(part, out, R, D)`: both callers pass `part` with
    // rows·d f32 (the RMSNorm backward's blocks·d, `bias_grad`'s chunks·d),
    // written by the launch before, on the same stream; `out` has d.
    unsafe { b.launch(cfg) }.w()?;
    Ok(out)
}

/// The gradient of a bias `b (D,)` added to the rows of `y`: the column
/// sums of `dy (…, D)` in f32, in a fixed order (partial sums of
/// [`BG_ROWS`] rows, then their sum), in `b`'s dtype.
pub(crate) fn bias_grad(dy: &Tensor, b: &Tensor) -> Result<Tensor> {
    let dev = cuda_device(dy)?;
    let d = b.elem_count();
    let dyc = dy.contiguous()?;
    let rows = dyc.elem_count() / d.max(1);
    let chunks = rows.div_ceil(BG_ROWS).max(1);
    let mut part = dev.alloc_zeros::<f32>(chunks * d)?;
    let (ni, di) = (rows as i32, d as i32);
    with_dtype!(dyc.dtype(), T, {
        view!(dyc, T, dyv);
        let f =
            dev.get_or_load_custom_func(&format!("nf_bias_grad_part_{}", suffix(dyc.dtype())?), "nf_fused", FUSED_PTX)?;
        let mut bld = f.builder();
        bld.arg(&dyv.0).arg(&mut part).arg(&ni).arg(&di);
        let cfg = LaunchConfig {
            grid_dim: (d.div_ceil(THREADS as usize) as u32, chunks as u32, 1),
            block_dim: (THREADS, 1, 1),
            shared_mem_bytes: 0,
        };
        // SAFETY: `nf_bias_grad_part_{T}(dy, part, N, D)`: dy contiguous (above) with
        // rows·d values (d = b's length: dy is the gradient of a (…, d) output of
        // `BiasAdd` or `LinearBias`); block (x, c) writes part[c·d + col], col < d,
        // inside the chunks·d zeros.
        unsafe { bld.launch(cfg) }.w()?;
    });
    wrap(colsum_rows(&dev, &part, chunks, d)?, &dev, d).to_dtype(b.dtype())
}
