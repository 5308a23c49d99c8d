//! Arithmetic on the flat space's tensors: squared norms summed in a fixed
//! order, and the cutting and joining of flat vectors into buckets and
//! shards ([`FlatLayout`]).

use candle_core::{DType, Tensor};

use crate::parallel::FlatLayout;

/// `Σ t²` over every element of `t` (f32), as f64. Candle's CUDA `sum_all`
/// reduces with a single thread block (one SM), so the squared norm of a
/// large flat gradient ran on one SM (bench/results/LOG.md). Rows (2¹⁶ values on
/// the CPU, `fused::SUMSQ_ROW` on CUDA) are summed in parallel first, then
/// their sums; the order is fixed, so the
/// result is the same bit for bit on every run of a shape.
pub fn sumsq(t: &Tensor) -> candle_core::Result<f64> {
    sumsq_parts(std::slice::from_ref(t))
}

/// `Σ t²` over every element of every part, as f64, with one transfer to
/// the host: each part's row sums (f32, on the device; rows as in
/// [`sumsq`], then the rest) are summed in f64 in part order, so the result depends
/// only on how the values are cut into parts, never on the run. On CUDA one
/// kernel per part reads it in place (f32 or bf16) into a shared buffer.
pub fn sumsq_parts(parts: &[Tensor]) -> candle_core::Result<f64> {
    #[cfg(feature = "cuda")]
    if let Some(p) = parts.first().filter(|p| nf_model::cuda::enabled_for(p)) {
        use nf_model::cuda::fused::SumsqRows;
        if nf_model::cuda::multi::enabled() {
            if let Some(s) = nf_model::cuda::multi::sumsq_parts(parts)? {
                return Ok(s);
            }
        }
        let rows: usize = parts.iter().map(|p| SumsqRows::rows(p.elem_count())).sum();
        let acc = Tensor::zeros(rows.max(1), DType::F32, p.device())?;
        let mut at = 0;
        for p in parts {
            acc.inplace_op2(&p.flatten_all()?.contiguous()?, &SumsqRows { at })?;
            at += SumsqRows::rows(p.elem_count());
        }
        return Ok(acc.to_vec1::<f32>()?.iter().map(|&x| x as f64).sum());
    }
    let mut partials = Vec::with_capacity(2 * parts.len());
    for t in parts {
        sumsq_partials(t, &mut partials)?;
    }
    sumsq_finish(partials)
}

/// Row sums of squares of `t` (rows of 2^16 values, then the rest), on its device.
fn sumsq_partials(t: &Tensor, out: &mut Vec<Tensor>) -> candle_core::Result<()> {
    const COLS: usize = 1 << 16;
    let t = t.flatten_all()?.to_dtype(DType::F32)?;
    let n = t.elem_count();
    let rows = n / COLS;
    if rows > 0 {
        out.push(t.narrow(0, 0, rows * COLS)?.reshape((rows, COLS))?.sqr()?.sum(1)?);
    }
    if n > rows * COLS {
        out.push(t.narrow(0, rows * COLS, n - rows * COLS)?.sqr()?.sum_keepdim(0)?);
    }
    Ok(())
}

/// The f64 sum, in order, of partial sums from [`sumsq_partials`].
fn sumsq_finish(partials: Vec<Tensor>) -> candle_core::Result<f64> {
    if partials.is_empty() {
        return Ok(0.0);
    }
    Ok(Tensor::cat(&partials, 0)?.to_vec1::<f32>()?.iter().map(|&x| x as f64).sum())
}

/// Rank `r`'s chunk of each padded bucket (views, no copies).
pub fn bucket_chunks(buckets: &[Tensor], layout: &FlatLayout, r: usize) -> candle_core::Result<Vec<Tensor>> {
    buckets.iter().enumerate().map(|(b, t)| t.narrow(0, r * layout.chunk(b), layout.chunk(b))).collect()
}

/// Splits a flat `(N,)` tensor into the layout's padded buckets.
pub fn split_buckets(flat: &Tensor, layout: &FlatLayout) -> candle_core::Result<Vec<Tensor>> {
    layout
        .buckets
        .iter()
        .map(|b| {
            let part = flat.narrow(0, b.start, b.len)?;
            if b.padded > b.len {
                Tensor::cat(&[part, Tensor::zeros(b.padded - b.len, DType::F32, flat.device())?], 0)
            } else {
                Ok(part)
            }
        })
        .collect()
}

/// Joins padded buckets back into the flat `(N,)` tensor.
pub fn join_buckets(buckets: &[Tensor], layout: &FlatLayout) -> candle_core::Result<Tensor> {
    let parts = buckets
        .iter()
        .zip(&layout.buckets)
        .map(|(t, b)| t.narrow(0, 0, b.len))
        .collect::<candle_core::Result<Vec<_>>>()?;
    Tensor::cat(&parts, 0)
}

/// Rank `r`'s shard of a flat `(N,)` tensor: chunk r of every padded bucket, concatenated.
pub fn shard_of(flat: &Tensor, layout: &FlatLayout, r: usize) -> candle_core::Result<Tensor> {
    let buckets = split_buckets(flat, layout)?;
    let parts = buckets
        .iter()
        .enumerate()
        .map(|(b, t)| t.narrow(0, r * layout.chunk(b), layout.chunk(b)))
        .collect::<candle_core::Result<Vec<_>>>()?;
    Tensor::cat(&parts, 0)
}

/// Reassembles the flat `(N,)` tensor from every rank's shard (rank order).
pub fn unshard(shards: &[Tensor], layout: &FlatLayout) -> candle_core::Result<Tensor> {
    let mut buckets = vec![];
    let mut off = 0;
    for b in 0..layout.buckets.len() {
        let k = layout.chunk(b);
        let chunks = shards.iter().map(|s| s.narrow(0, off, k)).collect::<candle_core::Result<Vec<_>>>()?;
        buckets.push(Tensor::cat(&chunks, 0)?);
        off += k;
    }
    join_buckets(&buckets, layout)
}
