//! `worker check-kernels` (feature `cuda`): each fused CUDA kernel against
//! the composite candle implementation of the same function, forward and
//! backward, on fresh random inputs — relative errors ‖a − b‖/‖b‖ — and
//! the time of both (fwd+bwd, median of 10 after warm-up) at the small
//! preset's shapes.
//!
//! One row type ([`Row`]) and one runner ([`run`]) over a table of
//! sections, each a file: attention, norms (and the other fused ops),
//! timings, and the optimizer and pool.

use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use nf_model::cuda::flash::{
    flash_attention, flash_attention_split, flash_attention_tiled, FlashMask, KvSplits, QueryRows,
};
use nf_model::cuda::fused::{BiasAdd, Gated, Gelu, GroupIndex, LnMod, RmsRope};
use nf_model::cuda::gemm::LinearBias;
use nf_model::mask::{BlockMask, SequenceLayout};
use nf_model::ops;
use nf_model::Rng;

pub(super) fn randn(rng: &mut Rng, shape: &[usize], dev: &Device, dt: DType) -> candle_core::Result<Tensor> {
    let n: usize = shape.iter().product();
    Tensor::from_vec(rng.normals_f32(n), shape, dev)?.to_dtype(dt)
}

pub(super) fn rel(a: &Tensor, b: &Tensor) -> candle_core::Result<f64> {
    let a = a.to_dtype(DType::F64)?;
    let b = b.to_dtype(DType::F64)?;
    let num = (&a - &b)?.sqr()?.sum_all()?.to_scalar::<f64>()?;
    let den = b.sqr()?.sum_all()?.to_scalar::<f64>()?;
    Ok((num / den.max(1e-300)).sqrt())
}

/// Median seconds of `f` over 10 device-synchronised runs after 3 warm-up runs.
pub(crate) fn time_it(dev: &Device, mut f: impl FnMut() -> candle_core::Result<()>) -> candle_core::Result<f64> {
    for _ in 0..3 {
        f()?;
    }
    dev.synchronize()?;
    let mut ts = vec![];
    for _ in 0..10 {
        let t0 = Instant::now();
        f()?;
        dev.synchronize()?;
        ts.push(t0.elapsed().as_secs_f64());
    }
    ts.sort_by(f64::total_cmp);
    Ok(ts[ts.len() / 2])
}

/// A row of the report.
pub struct Row {
    pub what: String,
    pub err: f64,
    pub tol: f64,
    pub fused_ms: f64,
    pub composite_ms: f64,
}

impl Row {
    /// A correctness row (no timings).
    pub fn untimed(what: impl Into<String>, err: f64, tol: f64) -> Row {
        Row { what: what.into(), err, tol, fused_ms: 0.0, composite_ms: 0.0 }
    }
}

/// The tags of a standard-mode pass's queries: the noisy video and action
/// tokens of `layout`'s last chunk of `m` frames (240 + 32 at the small preset).
pub(super) fn last_chunk_queries(layout: &SequenceLayout, m: usize) -> Vec<nf_model::mask::TokenTag> {
    let last = layout.frames - m..layout.frames;
    let mut q = nf_model::mask::frame_tags(last.clone(), layout.video_per_frame, m, false, true);
    q.extend(nf_model::mask::frame_tags(last, layout.actions_per_frame, m, true, true));
    q
}

/// Token → group map for `runs` consecutive groups of `run` tokens.
pub(super) fn groups(runs: &[usize], dev: &Device) -> candle_core::Result<(GroupIndex, Tensor)> {
    let mut rg = vec![];
    let mut gs = vec![0u32];
    for (g, &r) in runs.iter().enumerate() {
        rg.extend(std::iter::repeat_n(g as u32, r));
        gs.push(rg.len() as u32);
    }
    let l = rg.len();
    let row_group = Tensor::from_vec(rg, l, dev)?;
    let group_start = Tensor::from_vec(gs, runs.len() + 1, dev)?;
    Ok((GroupIndex { row_group: row_group.clone(), group_start, groups: runs.len() }, row_group))
}

pub(super) fn nf_worker_optim_cfg() -> crate::optim::OptimizerConfig {
    crate::optim::OptimizerConfig { weight_decay: 0.1, ..Default::default() }
}

/// Every check and timing, in order, into `rows` (kept when a later one fails).
mod attention;
mod norms;
mod optim;
mod timings;

/// A section of the report: its rows appended to `rows`, drawing its inputs from `rng`.
type Section = fn(&mut Rng, &Device, &mut Vec<Row>) -> candle_core::Result<()>;

/// The sections, in report order (they draw from one generator in this order).
const SECTIONS: [(&str, Section); 8] = [
    ("flash attention", attention::rows),
    ("fused norms, modulation, linear, recompute, multi-tensor optimizer, bf16", norms::rows),
    ("timings at the small preset's shapes", timings::rows),
    ("memory pool", optim::pool_section),
    ("multi-tensor optimizer timings", optim::multi_timing_rows),
    ("128-query flash tiles (kernels.flash_mt2)", attention::tall_section),
    ("wgmma flash kernels (kernels.flash_wgmma)", attention::wgmma_section),
    ("32-key flash tiles at D = 128 (kernels.flash_k32)", attention::k32_section),
];

/// The multi-tensor optimizer's bit-equality rows (check-kernels' own: the
/// one-launch AdamW, norm and write-back against the per-tensor kernels) on
/// `dev`, for a run about to train with them: Err naming the first row that
/// fails. A few hundred thousand values, well under a second.
pub fn multi_tensor_self_check(dev: &Device) -> candle_core::Result<usize> {
    let mut rows = vec![];
    optim::multi_rows(&mut Rng::new(2026), dev, &mut rows)?;
    if let Some(r) = rows.iter().find(|r| !(r.err.is_finite() && r.err <= r.tol)) {
        candle_core::bail!(
            "the multi-tensor optimizer failed its self-check on this device: {} = {:e}, tolerance {:e} \
             (kernels.multi_tensor = false, or NF_MULTI_TENSOR=0, trains with the per-tensor kernels)",
            r.what,
            r.err,
            r.tol
        );
    }
    Ok(rows.len())
}

/// Every check and timing, in order, into `rows` (kept when a later one
/// fails); with `only` non-empty, the sections whose name contains one of
/// its strings (an unknown one is an error naming the sections).
pub fn run(dev: &Device, rows: &mut Vec<Row>, only: &[String]) -> candle_core::Result<()> {
    let picked = |name: &str| only.is_empty() || only.iter().any(|o| name.contains(o.as_str()));
    if let Some(o) = only.iter().find(|o| !SECTIONS.iter().any(|(name, _)| name.contains(o.as_str()))) {
        let names: Vec<&str> = SECTIONS.iter().map(|(name, _)| *name).collect();
        candle_core::bail!("check-kernels --only {o:?}: no section's name contains it; the sections: {names:?}");
    }
    let mut rng = Rng::new(2026);
    for (name, section) in SECTIONS.into_iter().filter(|(name, _)| picked(name)) {
        section(&mut rng, dev, rows).map_err(|e| candle_core::Error::Msg(format!("check-kernels, {name}: {e}")))?;
    }
    Ok(())
}
