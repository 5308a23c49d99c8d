//! The fused AdamW step.
#![allow(unused_imports)] // the parent's imports, shared by every kernel file

use super::*;

// ---------------------------------------------------------------- AdamW

/// The CUDA side of [`crate::adamw::AdamWStep`]: one thread per element of
/// `state = [master | exp_avg | exp_avg_sq]` (3n f32, in place), gradient `g`
/// (k values, f32 or bf16: a gradient straight from candle's store needs no
/// f32 copy) for the elements `op.offset..op.offset + k`.
pub(crate) fn adamw_step(
    op: &crate::adamw::AdamWStep,
    s: &mut CudaStorage,
    sl: &Layout,
    g: &CudaStorage,
    gl: &Layout,
) -> Result<()> {
    let (n, k) = op.check(sl, gl)?;
    let kernel = match (s.dtype(), g.dtype()) {
        (DType::F32, DType::F32) => "nf_adamw_f32",
        (DType::F32, DType::BF16) => "nf_adamw_bf16g",
        (sd, gd) => {
            candle_core::bail!("fused AdamW wants an f32 state and an f32 or bf16 gradient, got {sd:?} and {gd:?}")
        }
    };
    if k == 0 {
        return Ok(());
    }
    let dev = s.device().clone();
    let off = sl.start_offset();
    let st = s.as_cuda_slice_mut::<f32>()?;
    let mut st = st.slice_mut(off..);
    let f = dev.get_or_load_custom_func(kernel, "nf_optim", OPTIM_PTX)?;
    let mut b = f.builder();
    let (g32, g16);
    b.arg(&mut st);
    if g.dtype() == DType::F32 {
        g32 = g.as_cuda_slice::<f32>()?.slice(gl.start_offset()..);
        b.arg(&g32);
    } else {
        g16 = g.as_cuda_slice::<bf16>()?.slice(gl.start_offset()..);
        b.arg(&g16);
    }
    b.arg(&n).arg(&op.offset).arg(&k).arg(&op.lr).arg(&op.b1).arg(&op.b2).arg(&op.eps).arg(&op.wd);
    b.arg(&op.bc1).arg(&op.bc2).arg(&op.gscale);
    // SAFETY: `nf_adamw_{f32,bf16g}`'s arguments (n, offset, k as size_t).
    // `op.check` verified a contiguous 3n f32 state and a contiguous gradient of k
    // with offset + k ≤ n, and the match above its dtype: thread i < k touches
    // state[offset + i] (+ n, + 2n) and g[i] only.
    unsafe { b.launch(cfg1(k)) }.w()?;
    Ok(())
}
