//! Multi-tensor kernels: one launch over many tensors, for the optimizer
//! phase of a world of one, which reads candle's gradient store in place —
//! one part per parameter tensor (~600 on small), where a kernel launch per
//! part in each of the squared norm, the AdamW step and the write-back made
//! that phase host-bound: many times what the AdamW kernel takes over the
//! same values in one launch (bench/results/LOG.md). PyTorch's fused AdamW
//! (`multi_tensor_apply`) does the same.
//!
//! Each launch takes the parts' device addresses and their cumulative
//! offsets as two small device arrays; a block finds its part by a binary
//! search over the offsets. Every element's arithmetic (and every row sum's
//! order) is the per-part kernel's, so the results are the same bits
//! (`check-kernels` rows). On by default: on a device every row passed and
//! the step was faster at every benchmarked shape (bench/results/LOG.md);
//! `NF_MULTI_TENSOR=0` steps part by part.

use candle_core::backend::BackendStorage;
use candle_core::cuda_backend::cudarc::driver::{CudaSlice, CudaStream, DevicePtr, LaunchConfig, PushKernelArg};
use candle_core::cuda_backend::{CudaDevice, CudaStorage, WrapErr};
use candle_core::{CpuStorage, DType, InplaceOp1, Layout, Result, Storage, Tensor};
use half::bf16;

use super::{cuda_device, OPTIM_PTX, THREADS};
use crate::adamw::AdamWStep;

static FORCED: std::sync::atomic::AtomicU8 = std::sync::atomic::AtomicU8::new(0);

/// Whether the optimizer phase uses these kernels: `kernels.multi_tensor`,
/// unless [`force`]d.
pub fn enabled() -> bool {
    match FORCED.load(std::sync::atomic::Ordering::Relaxed) {
        1 => false,
        2 => true,
        _ => crate::kernels::current().multi_tensor,
    }
}

/// Overrides the switch for this process (`None`: the configured one), so
/// `check-kernels` can run both paths on the same values.
pub fn force(on: Option<bool>) {
    FORCED.store(on.map_or(0, |b| 1 + b as u8), std::sync::atomic::Ordering::Relaxed);
}

/// The device address of a contiguous CUDA tensor's first value, and its dtype.
fn address(t: &Tensor, stream: &CudaStream) -> Result<(u64, DType)> {
    let (st, l) = t.storage_and_layout();
    if !l.is_contiguous() {
        candle_core::bail!("multi-tensor kernels want contiguous tensors, got a {:?} view", t.shape());
    }
    let Storage::Cuda(cs) = &*st else { candle_core::bail!("multi-tensor kernels want CUDA tensors") };
    let (base, size) = match cs.dtype() {
        DType::F32 => (cs.as_cuda_slice::<f32>()?.device_ptr(stream).0, 4),
        DType::BF16 => (cs.as_cuda_slice::<bf16>()?.device_ptr(stream).0, 2),
        d => candle_core::bail!("multi-tensor kernels take f32 or bf16 tensors, not {d:?}"),
    };
    Ok((base + (l.start_offset() * size) as u64, cs.dtype()))
}

/// The parts' addresses and cumulative `ends` (`[0, n0, n0 + n1, …]`) on the
/// device, and their common dtype; None when the dtypes differ or one is
/// neither f32 nor bf16 (the caller then takes the per-part path).
struct PartList {
    ptrs: CudaSlice<u64>,
    offs: CudaSlice<u64>,
    np: i32,
    dtype: DType,
}

impl PartList {
    fn new(dev: &CudaDevice, parts: &[&Tensor], offs: Vec<u64>) -> Result<Option<Self>> {
        let stream = dev.cuda_stream();
        let mut ptrs = Vec::with_capacity(parts.len());
        let mut dtype = None;
        for p in parts {
            if !matches!(p.dtype(), DType::F32 | DType::BF16) {
                return Ok(None); // the per-part path converts other dtypes
            }
            let (a, d) = address(p, &stream)?;
            if *dtype.get_or_insert(d) != d {
                return Ok(None);
            }
            ptrs.push(a);
        }
        let Some(dtype) = dtype else { return Ok(None) };
        Ok(Some(Self {
            ptrs: stream.clone_htod(&ptrs).w()?,
            offs: stream.clone_htod(&offs).w()?,
            np: parts.len() as i32,
            dtype,
        }))
    }
}

/// Values per thread in one tile of the multi-tensor AdamW (`MULTI_PER` in `optim.cu`).
const MULTI_PER: usize = 8;

fn cfg(blocks: usize, threads: u32) -> LaunchConfig {
    LaunchConfig { grid_dim: (blocks.max(1) as u32, 1, 1), block_dim: (threads, 1, 1), shared_mem_bytes: 0 }
}

/// `Σ x²` of every part in one launch: the same row sums, in the same
/// order, as one [`super::fused::SumsqRows`] launch per part, then summed in
/// f64 in part order on the host. None when the parts' dtypes differ.
pub fn sumsq_parts(parts: &[Tensor]) -> Result<Option<f64>> {
    use super::fused::SumsqRows;
    let Some(first) = parts.first() else { return Ok(Some(0.0)) };
    let dev = cuda_device(first)?;
    let mut rowb = vec![0u64];
    let mut lens = Vec::with_capacity(parts.len());
    for p in parts {
        lens.push(p.elem_count() as u64);
        rowb.push(rowb.last().copied().unwrap_or(0) + SumsqRows::rows(p.elem_count()) as u64);
    }
    let rows = *rowb.last().unwrap_or(&0) as usize;
    if rows == 0 {
        return Ok(Some(0.0));
    }
    let flat: Vec<Tensor> = parts.iter().map(|p| p.flatten_all()?.contiguous()).collect::<Result<_>>()?;
    let Some(list) = PartList::new(&dev, &flat.iter().collect::<Vec<_>>(), rowb)? else { return Ok(None) };
    let stream = dev.cuda_stream();
    let len = stream.clone_htod(&lens).w()?;
    let mut out = dev.alloc_zeros::<f32>(rows)?;
    let f = dev.get_or_load_custom_func(
        &format!("nf_sumsq_rows_multi_{}", super::fused::suffix(list.dtype)?),
        "nf_optim",
        OPTIM_PTX,
    )?;
    let mut b = f.builder();
    b.arg(&list.ptrs).arg(&len).arg(&list.offs).arg(&list.np).arg(&mut out);
    // 256 threads, as the per-part launch: the same reduction tree, the same bits
    // SAFETY: `nf_sumsq_rows_multi_{T}(ptr, len, rowb, np, out)`. `flat` keeps
    // every part alive and contiguous to the end of this function (after
    // `clone_dtoh` below has synchronised); `list.ptrs` are their first values'
    // addresses, all of the dtype the kernel is named for. `len` and `list.offs`
    // (= rowb) are computed from those parts, so block r of part p reads below
    // len[p]; `out` has one f32 per row (one block per row).
    unsafe { b.launch(cfg(rows, 256)) }.w()?;
    let host = stream.clone_dtoh(&out).w()?;
    Ok(Some(host.iter().map(|&x| x as f64).sum()))
}

/// The AdamW step over gradient parts `(offset, g)` that cover the packed
/// state's master `0..n` in order, in one launch (`state.inplace_op1`);
/// with `dst`, each new master value also goes into its parameter.
struct AdamWMulti<'a> {
    op: &'a AdamWStep,
    list: PartList,
    dst: Option<PartList>,
    n: usize,
}

impl InplaceOp1 for AdamWMulti<'_> {
    fn name(&self) -> &'static str {
        "nf-adamw-multi"
    }
    fn cpu_fwd(&self, _: &mut CpuStorage, _: &Layout) -> Result<()> {
        candle_core::bail!("the multi-tensor AdamW runs on CUDA only")
    }
    fn cuda_fwd(&self, s: &mut CudaStorage, sl: &Layout) -> Result<()> {
        if !sl.is_contiguous() || s.dtype() != DType::F32 || sl.shape().elem_count() != 3 * self.n {
            candle_core::bail!(
                "multi-tensor AdamW wants the packed f32 state of 3·{} values, got {:?} {:?}",
                self.n,
                sl.shape(),
                s.dtype()
            );
        }
        let dev = s.device().clone();
        let st = s.as_cuda_slice_mut::<f32>()?;
        let mut st = st.slice_mut(sl.start_offset()..);
        let g = if self.list.dtype == DType::BF16 { "bf16g" } else { "f32" };
        let name = match &self.dst {
            None => format!("nf_adamw_multi_{g}"),
            Some(d) => format!("nf_adamw_multi_w_{g}_{}", super::fused::suffix(d.dtype)?),
        };
        let f = dev.get_or_load_custom_func(&name, "nf_optim", OPTIM_PTX)?;
        let o = self.op;
        let mut b = f.builder();
        b.arg(&mut st).arg(&self.list.ptrs).arg(&self.list.offs).arg(&self.list.np);
        if let Some(d) = &self.dst {
            b.arg(&d.ptrs).arg(&d.offs).arg(&d.np);
        }
        b.arg(&self.n);
        b.arg(&o.lr).arg(&o.b1).arg(&o.b2).arg(&o.eps).arg(&o.wd).arg(&o.bc1).arg(&o.bc2).arg(&o.gscale);
        // one tile of MULTI_PER values a thread per block (the kernel strides over the grid, so this sizes the work, not the coverage)
        // SAFETY: `nf_adamw_multi[_w]_*`'s arguments in order (the three destination
        // arguments only for the `_w` kernel, i.e. with `dst`); the state is a
        // contiguous 3n f32 (checked above). The kernel reads gradient part p at
        // ptr[p] + (i − off[p]) for i in off[p]..off[p + 1]: in range when the parts
        // tile 0..n in order with their lengths, which this op does not check —
        // `adamw_parts_into`'s one caller, `Optimizer::step_parts_into`
        // (worker/src/optim.rs), bails unless they do. It writes parameter q at
        // dptr[q] + (i − doff[q]) only with `dst`, which `adamw_parts_into` sets only
        // after `covering` found the parameters contiguous and covering 0..n exactly.
        // The caller holds the parts and parameters for the call, and memory freed
        // after it is reused only in stream order (`cuda`'s module doc).
        unsafe { b.launch(cfg(self.n.div_ceil(THREADS as usize * MULTI_PER), THREADS)) }.w()?;
        Ok(())
    }
}

/// One AdamW launch over every part (`op.offset` unused: the parts' own
/// offsets place them). Ok(false) when the parts' dtypes differ or a part
/// is not contiguous (the caller steps part by part).
pub fn adamw_parts(state: &Tensor, parts: &[(usize, Tensor)], op: &AdamWStep) -> Result<bool> {
    Ok(adamw_parts_into(state, parts, op, None)?.is_some())
}

/// [`adamw_parts`], and with `params` (the parameters and the master
/// offsets they hold, covering the master in order: [`cast_into_parts`]'s
/// arguments) the new values written into them in the same pass, as
/// `cast_into_parts` would write them. None, and nothing done, when the
/// gradient parts cannot go in one launch; else whether the parameters
/// were written (not when they are not one contiguous dtype covering the
/// master exactly: then the step alone).
pub fn adamw_parts_into(
    state: &Tensor,
    parts: &[(usize, Tensor)],
    op: &AdamWStep,
    params: Option<(&[&Tensor], &[usize])>,
) -> Result<Option<bool>> {
    let n = state.elem_count() / 3;
    if parts.is_empty() || parts.iter().any(|(_, g)| !g.is_contiguous()) {
        return Ok(None);
    }
    let mut offs: Vec<u64> = parts.iter().map(|(o, _)| *o as u64).collect();
    offs.push(n as u64);
    let dev = cuda_device(state)?;
    let Some(list) = PartList::new(&dev, &parts.iter().map(|(_, g)| g).collect::<Vec<_>>(), offs)? else {
        return Ok(None);
    };
    let covering = |(ps, at): (&[&Tensor], &[usize])| {
        let mut next = 0;
        let ok = ps.len() == at.len()
            && ps.iter().zip(at).all(|(p, &o)| {
                let fits = o == next && p.is_contiguous();
                next += p.elem_count();
                fits
            });
        ok && !ps.is_empty() && next == n
    };
    let dst = match params.filter(|&p| covering(p)) {
        None => None,
        Some((ps, at)) => {
            let mut offs: Vec<u64> = at.iter().map(|&o| o as u64).collect();
            offs.push(n as u64);
            PartList::new(&dev, ps, offs)?
        }
    };
    let written = dst.is_some();
    state.inplace_op1(&AdamWMulti { op, list, dst, n })?;
    Ok(Some(written))
}

/// The master's values `src (N,)` f32 into every parameter in one launch:
/// `params[i]` (contiguous, one dtype) holds elements `offsets[i]..` of the
/// master, in order, covering it. Ok(false) when the dtypes differ.
pub fn cast_into_parts(params: &[&Tensor], offsets: &[usize], src: &Tensor) -> Result<bool> {
    let n = src.elem_count();
    if params.is_empty() || src.dtype() != DType::F32 || !src.is_contiguous() {
        return Ok(false);
    }
    // The kernel writes parameter p at its own offsets i − off[p] for i in
    // off[p]..off[p + 1]: in range only if the offsets are the parameters'
    // cumulative lengths from 0 and end at n. A wrong list is a caller's bug:
    // an error, never a write past a parameter's end.
    if offsets.len() != params.len() {
        candle_core::bail!("cast_into_parts: {} offsets for {} parameters", offsets.len(), params.len());
    }
    let mut at = 0usize;
    for (i, (p, &o)) in params.iter().zip(offsets).enumerate() {
        if o != at {
            candle_core::bail!("cast_into_parts: parameter {i} starts at {o}, the parameters before it end at {at}");
        }
        at += p.elem_count();
    }
    if at != n {
        candle_core::bail!("cast_into_parts: the parameters hold {at} values, the master {n}");
    }
    let mut offs: Vec<u64> = offsets.iter().map(|&o| o as u64).collect();
    offs.push(n as u64);
    let dev = cuda_device(src)?;
    let Some(list) = PartList::new(&dev, params, offs)? else { return Ok(false) };
    let stream = dev.cuda_stream();
    let (sa, _) = address(src, &stream)?;
    let f = dev.get_or_load_custom_func(
        &format!("nf_cast_from_f32_multi_{}", super::fused::suffix(list.dtype)?),
        "nf_optim",
        OPTIM_PTX,
    )?;
    let mut b = f.builder();
    b.arg(&list.ptrs).arg(&list.offs).arg(&list.np).arg(&sa).arg(&n);
    // SAFETY: `nf_cast_from_f32_multi_{T}(ptr, off, np, src, n)`: `src` is a
    // contiguous f32 of n values (checked), `sa` its first value's address, and
    // the parameters are contiguous and of the one dtype the kernel is named for
    // (`PartList::new`). The kernel writes parameter p at ptr[p] + (i − off[p])
    // for i in off[p]..off[p + 1] (off[np] = n): in range because `offsets` were
    // checked above to be the parameters' cumulative element counts from 0,
    // one per parameter, ending at n.
    unsafe { b.launch(cfg(n.div_ceil(THREADS as usize), THREADS)) }.w()?;
    Ok(true)
}
