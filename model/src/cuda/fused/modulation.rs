//! LayerNorm + adaLN modulate, and the gated residual, per group of tokens.
#![allow(unused_imports)] // the parent's imports, shared by every kernel file

use super::*;

// ---------------------------------------------------------------- LN + modulate

pub struct LnMod {
    pub ish: i32,
    pub isc: i32,
    pub eps: f32,
    pub seq: usize,
    pub idx: GroupIndex,
    stats: Mutex<Option<(Tensor, Tensor)>>,
}

impl LnMod {
    pub fn new(ish: usize, isc: usize, eps: f64, seq: usize, idx: GroupIndex) -> Self {
        Self { ish: ish as i32, isc: isc as i32, eps: eps as f32, seq, idx, stats: Mutex::new(None) }
    }
}

impl CustomOp2 for LnMod {
    fn name(&self) -> &'static str {
        "nf-ln-modulate"
    }
    fn cpu_fwd(&self, _: &CpuStorage, _: &Layout, _: &CpuStorage, _: &Layout) -> Result<(CpuStorage, Shape)> {
        candle_core::bail!("fused LN-modulate runs on CUDA only")
    }
    fn cuda_fwd(&self, x: &CudaStorage, xl: &Layout, e: &CudaStorage, el: &Layout) -> Result<(CudaStorage, Shape)> {
        if !xl.is_contiguous() || !el.is_contiguous() || e.dtype() != DType::F32 {
            candle_core::bail!("fused LN-modulate wants contiguous x and f32 e");
        }
        let dev = x.device().clone();
        let dims = xl.dims();
        let d = *dims.last().unwrap();
        let n = xl.shape().elem_count() / d;
        let es = e.as_cuda_slice::<f32>()?.slice(el.start_offset()..);
        let rg = self.idx.row_group.clone();
        view!(rg, u32, rgv);
        // SAFETY: written in full below: one warp per row (`rows_cfg`, ⌈n/4⌉ blocks
        // of 4), whose lane 0 stores the row's mean.
        let mut mean = unsafe { dev.alloc::<f32>(n) }?;
        // SAFETY: as `mean`: lane 0 of each row's warp stores its rstd.
        let mut rstd = unsafe { dev.alloc::<f32>(n) }?;
        let (ni, li, gi, di) = (n as i32, self.seq as i32, self.idx.groups as i32, d as i32);
        let out = with_dtype!(x.dtype(), T, {
            let xs = x.as_cuda_slice::<T>()?.slice(xl.start_offset()..);
            // SAFETY: written in full below: each row's warp stores all d values.
            let mut y = unsafe { dev.alloc::<T>(n * d) }?;
            let f =
                dev.get_or_load_custom_func(&format!("nf_ln_mod_fwd_{}", suffix(x.dtype())?), "nf_fused", FUSED_PTX)?;
            let mut b = f.builder();
            b.arg(&xs).arg(&es).arg(&rgv.0).arg(&mut y).arg(&mut mean).arg(&mut rstd);
            b.arg(&ni).arg(&li).arg(&gi).arg(&di).arg(&self.ish).arg(&self.isc).arg(&self.eps);
            // SAFETY: `nf_ln_mod_fwd_{T}`'s arguments; x contiguous with n rows of d, e
            // contiguous f32 (checked). Not checked here, and what the indexing needs: e
            // is (B, G, 6, D) with B = n / seq, row_group has seq entries below G, and
            // ish, isc < 6. `ops::ln_modulate_mod` passes a `BlockMod` with its own
            // `GroupMap` (Σ runs = x's dim 1) and slots 0..5; `ops::layer_norm_affine` a
            // (B, 1, 6, D) e with one group of all L tokens.
            unsafe { b.launch(rows_cfg(n)) }.w()?;
            CudaStorage::wrap_cuda_slice(y, dev.clone())
        });
        *self.stats.lock().unwrap_or_else(|p| p.into_inner()) = Some((wrap(mean, &dev, n), wrap(rstd, &dev, n)));
        Ok((out, xl.shape().clone()))
    }
    fn bwd(&self, x: &Tensor, e: &Tensor, _y: &Tensor, dy: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let Some((mean, rstd)) = self.stats.lock().unwrap_or_else(|p| p.into_inner()).clone() else {
            candle_core::bail!("LN-modulate backward without its forward")
        };
        let dev = cuda_device(x)?;
        let (x, e, dy) = (x.contiguous()?, e.contiguous()?, dy.to_dtype(x.dtype())?.contiguous()?);
        let (n, d) = dims_rows_d(&x)?;
        let bsz = n / self.seq;
        let (ni, li, gi, di) = (n as i32, self.seq as i32, self.idx.groups as i32, d as i32);
        view!(e, f32, ev);
        view!(mean, f32, mv);
        view!(rstd, f32, rv);
        let rg = self.idx.row_group.clone();
        let gs = self.idx.group_start.clone();
        view!(rg, u32, rgv);
        view!(gs, u32, gsv);
        let mut de = dev.alloc_zeros::<f32>(e.elem_count())?;
        let dx = with_dtype!(x.dtype(), T, {
            view!(x, T, xv);
            view!(dy, T, dyv);
            // SAFETY: written in full below (one warp per row, every column).
            let mut dx = unsafe { dev.alloc::<T>(n * d) }?;
            let sfx = suffix(x.dtype())?;
            let f = dev.get_or_load_custom_func(&format!("nf_ln_mod_bwd_dx_{sfx}"), "nf_fused", FUSED_PTX)?;
            let mut b = f.builder();
            b.arg(&xv.0).arg(&ev.0).arg(&rgv.0).arg(&dyv.0).arg(&mv.0).arg(&rv.0).arg(&mut dx);
            b.arg(&ni).arg(&li).arg(&gi).arg(&di).arg(&self.isc);
            // SAFETY: `nf_ln_mod_bwd_dx_{T}`'s arguments; x, e, dy contiguous (above), dy
            // of x's shape and dtype, mean / rstd the n values this op's forward saved;
            // e, row_group and isc fit as in the forward (same op, same operands).
            unsafe { b.launch(rows_cfg(n)) }.w()?;
            let f = dev.get_or_load_custom_func(&format!("nf_ln_mod_bwd_de_{sfx}"), "nf_fused", FUSED_PTX)?;
            let mut b = f.builder();
            b.arg(&xv.0).arg(&dyv.0).arg(&mv.0).arg(&rv.0).arg(&gsv.0).arg(&mut de);
            b.arg(&li).arg(&gi).arg(&di).arg(&self.ish).arg(&self.isc);
            // SAFETY: `nf_ln_mod_bwd_de_{T}`'s arguments. Block (x, g, b) reads rows
            // b·seq + l, l in group_start[g]..group_start[g + 1] (`GroupMap`: G + 1
            // non-decreasing offsets ending at seq), columns below d, and writes slots
            // ish / isc of `de` (e's B·G·6·D zeros).
            unsafe { b.launch(group_cfg(bsz, self.idx.groups, d)) }.w()?;
            wrap(dx, &dev, x.shape().clone())
        });
        Ok((Some(dx), Some(wrap(de, &dev, e.shape().clone()))))
    }
}

// ---------------------------------------------------------------- gated residual

pub struct Gated {
    pub ig: i32,
    pub seq: usize,
    pub idx: GroupIndex,
}

impl CustomOp3 for Gated {
    fn name(&self) -> &'static str {
        "nf-gated-residual"
    }
    fn cpu_fwd(
        &self,
        _: &CpuStorage,
        _: &Layout,
        _: &CpuStorage,
        _: &Layout,
        _: &CpuStorage,
        _: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        candle_core::bail!("fused gated residual runs on CUDA only")
    }
    fn cuda_fwd(
        &self,
        x: &CudaStorage,
        xl: &Layout,
        y: &CudaStorage,
        yl: &Layout,
        e: &CudaStorage,
        el: &Layout,
    ) -> Result<(CudaStorage, Shape)> {
        if !xl.is_contiguous() || !yl.is_contiguous() || !el.is_contiguous() || x.dtype() != y.dtype() {
            candle_core::bail!("fused gated residual wants contiguous x, y of one dtype");
        }
        let dev = x.device().clone();
        let d = *xl.dims().last().unwrap();
        let n = xl.shape().elem_count() / d;
        let es = e.as_cuda_slice::<f32>()?.slice(el.start_offset()..);
        let rg = self.idx.row_group.clone();
        view!(rg, u32, rgv);
        let (ni, li, gi, di) = (n as i32, self.seq as i32, self.idx.groups as i32, d as i32);
        let out = with_dtype!(x.dtype(), T, {
            let xs = x.as_cuda_slice::<T>()?.slice(xl.start_offset()..);
            let ys = y.as_cuda_slice::<T>()?.slice(yl.start_offset()..);
            // SAFETY: written in full below (a grid-stride loop over all n·d values).
            let mut o = unsafe { dev.alloc::<T>(n * d) }?;
            let f =
                dev.get_or_load_custom_func(&format!("nf_gated_fwd_{}", suffix(x.dtype())?), "nf_fused", FUSED_PTX)?;
            let mut b = f.builder();
            b.arg(&xs).arg(&ys).arg(&es).arg(&rgv.0).arg(&mut o).arg(&ni).arg(&li).arg(&gi).arg(&di).arg(&self.ig);
            // SAFETY: `nf_gated_fwd_{T}`'s arguments; x, y, e contiguous, x and y of one
            // dtype, e f32 (checked). Not checked here: y has x's n·d values and e,
            // row_group, ig fit as for LN-modulate; `ops::gated_residual_mod` passes the
            // branch output (x's shape), the block's `BlockMod` and a slot below 6.
            unsafe { b.launch(cfg8(n * d)) }.w()?;
            CudaStorage::wrap_cuda_slice(o, dev.clone())
        });
        Ok((out, xl.shape().clone()))
    }
    fn bwd(
        &self,
        x: &Tensor,
        y: &Tensor,
        e: &Tensor,
        _out: &Tensor,
        dout: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let dev = cuda_device(x)?;
        let (y, e, dout) = (y.contiguous()?, e.contiguous()?, dout.to_dtype(x.dtype())?.contiguous()?);
        let (n, d) = dims_rows_d(&y)?;
        let bsz = n / self.seq;
        let (ni, li, gi, di) = (n as i32, self.seq as i32, self.idx.groups as i32, d as i32);
        view!(e, f32, ev);
        let rg = self.idx.row_group.clone();
        let gs = self.idx.group_start.clone();
        view!(rg, u32, rgv);
        view!(gs, u32, gsv);
        let mut de = dev.alloc_zeros::<f32>(e.elem_count())?;
        let dy = with_dtype!(x.dtype(), T, {
            view!(dout, T, dv);
            view!(y, T, yv);
            let sfx = suffix(x.dtype())?;
            // SAFETY: written in full below (a grid-stride loop over all n·d values).
            let mut dy = unsafe { dev.alloc::<T>(n * d) }?;
            let f = dev.get_or_load_custom_func(&format!("nf_gated_bwd_dy_{sfx}"), "nf_fused", FUSED_PTX)?;
            let mut b = f.builder();
            b.arg(&dv.0).arg(&ev.0).arg(&rgv.0).arg(&mut dy).arg(&ni).arg(&li).arg(&gi).arg(&di).arg(&self.ig);
            // SAFETY: `nf_gated_bwd_dy_{T}`'s arguments; dout contiguous with x's shape
            // and dtype (above); e, row_group and ig fit as in the forward.
            unsafe { b.launch(cfg8(n * d)) }.w()?;
            let f = dev.get_or_load_custom_func(&format!("nf_gated_bwd_de_{sfx}"), "nf_fused", FUSED_PTX)?;
            let mut b = f.builder();
            b.arg(&dv.0).arg(&yv.0).arg(&gsv.0).arg(&mut de).arg(&li).arg(&gi).arg(&di).arg(&self.ig);
            // SAFETY: `nf_gated_bwd_de_{T}`'s arguments; the group ranges of LN-modulate's
            // `de` over dout and y (contiguous, n·d each), writing slot ig of `de`.
            unsafe { b.launch(group_cfg(bsz, self.idx.groups, d)) }.w()?;
            wrap(dy, &dev, y.shape().clone())
        });
        Ok((Some(dout.clone()), Some(dy), Some(wrap(de, &dev, e.shape().clone()))))
    }
}
