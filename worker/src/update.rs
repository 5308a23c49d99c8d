//! The data-parallel update of one step, after backward: the gradient
//! buckets summed over ranks (all-reduce, or reduce-scatter with `shard =
//! "optimizer"`), the global norm and its clip, AdamW on the fp32 master,
//! and the new values back into the model's parameters (all-gathered when
//! sharded). With `shard = "full"` the gradients come reduce-scattered
//! already (per unit, during the backward: [`crate::fsdp`]) and the
//! parameters stay sharded: the update is the norm and AdamW on the chunks.
//!
//! Memory: each reduced bucket replaces the local one, AdamW steps bucket by
//! bucket at its offset in the packed state, and gathered buckets go
//! straight into the parameters, so no whole-length gradient or parameter
//! copy is ever made (bench/results/LOG.md, "Memory: what made world 2 of small fit").

use std::time::Instant;

use candle_core::Tensor;

use crate::collective::Collective;
use crate::flat::{bucket_chunks, join_buckets, sumsq_parts, GradientParts, ParamIndex};
use crate::optim::{clip_scale, AdamW};
use crate::parallel::{FlatLayout, Parallelism, ShardMode};
use crate::trainer::TrainError;

/// What an update did.
pub struct Applied {
    /// Global L2 norm of the rank-mean gradient, before clipping.
    pub grad_norm: f64,
    /// The full f32 parameters when the model's own do not hold them exactly
    /// (see `Trainer::full_params`).
    pub full_params: Option<Tensor>,
    /// Seconds in collectives (exchange and all-gather) and in the rest.
    pub comm_s: f64,
    pub opt_s: f64,
}

/// This rank's gradients, as an update takes them.
pub enum Gradients {
    /// Taken into f32 buckets (padded, in layout order): the sum of this
    /// rank's gradients over `micro_batches` micro-batches (gradient
    /// accumulation; 1 without). The mean over every micro-batch of every
    /// rank rides in the AdamW step's gradient scale.
    Buckets { sums: Vec<Tensor>, micro_batches: usize },
    /// The buckets already summed over ranks by the overlapped reduction
    /// (`crate::overlap`): what the exchange below would have made of
    /// `Buckets`, bit for bit.
    Reduced { buckets: Vec<Tensor>, micro_batches: usize },
    /// Taken out of candle's store as they are, with their squared norm
    /// ([`GradientParts::sumsq`]): a world of one has nothing to exchange
    /// and steps from the parts, reading each gradient in place, so no f32
    /// copy of any gradient is made (with bf16 gradients: 2 bytes a
    /// parameter after backward instead of 4, and no conversion pass).
    Parts { parts: GradientParts, sumsq: f64 },
}

/// The scalars of [`step_from_parts`]: the gradient's scale (clipping and
/// the mean's divisor), the learning rate, and whether the step may write
/// the parameters in the same pass.
#[derive(Clone, Copy, Debug)]
pub struct PartsStep {
    pub grad_scale: f64,
    pub lr: f64,
    pub write_params: bool,
}

/// What an update reads besides the gradients and the optimizer: the
/// collective, the parallel settings, the flat layout of the buckets and
/// the parameter index.
pub struct UpdateCtx<'a> {
    pub coll: &'a mut dyn Collective,
    pub par: &'a Parallelism,
    pub layout: &'a FlatLayout,
    pub index: &'a ParamIndex,
}

/// AdamW straight from a world of one's gradient parts (the gradients read
/// in place, bf16 included, so no f32 bucket is built); part `b` of the
/// master is bucket `b`'s `len(b)` values (its real values, then zeros: a
/// world-of-one shard holds the bucket's padding). The same AdamW bits as
/// stepping the taken buckets. With `write_params` (the master holds the
/// parameters at their own offsets: `shard = "none"`), the step also
/// writes the new values into the parameters where it can in the same
/// pass ([`AdamW::step_parts_into`]): true when it did.
pub fn step_from_parts(
    opt: &mut AdamW,
    index: &ParamIndex,
    grads: GradientParts,
    layout: &FlatLayout,
    len: impl Fn(usize) -> usize,
    step: PartsStep,
) -> candle_core::Result<bool> {
    let PartsStep { grad_scale, lr, write_params } = step;
    let dev = opt.master.device().clone();
    if grads.per_bucket.len() != layout.buckets.len() {
        candle_core::bail!(
            "gradient parts of {} buckets for a layout of {}",
            grads.per_bucket.len(),
            layout.buckets.len()
        );
    }
    let mut parts = vec![];
    let mut off = 0;
    for (b, (bk, ps)) in layout.buckets.iter().zip(grads.buckets()).enumerate() {
        let k = len(b);
        if k < bk.len {
            candle_core::bail!("part {b} of the master has {k} values, fewer than its bucket's {}", bk.len);
        }
        for p in ps {
            let n = p.elem_count();
            parts.push((off, p.clone()));
            off += n;
        }
        if k > bk.len {
            parts.push((off, Tensor::zeros(k - bk.len, candle_core::DType::F32, &dev)?));
            off += k - bk.len;
        }
    }
    drop(grads); // the parts hold each gradient now
    let slots = index.slots();
    opt.step_parts_into(&parts, grad_scale, lr, write_params.then_some((slots.0.as_slice(), slots.1.as_slice())))
}

/// Applies this rank's gradients at rate `lr`.
pub fn apply(
    ctx: &mut UpdateCtx<'_>,
    opt: &mut AdamW,
    grads: Gradients,
    grad_clip: f64,
    lr: f64,
) -> Result<Applied, TrainError> {
    let (par, layout, index) = (ctx.par, ctx.layout, ctx.index);
    let t0 = Instant::now();
    let world = par.world;
    // the number of micro-batch gradients summed into each value: the mean's divisor
    let mut wf = world as f64;
    // a part of the optimizer's master: a full bucket's real values, or this
    // rank's chunk of it (the shard includes the padding, zero in both)
    let part_len = |b: usize| match par.shard {
        ShardMode::None => layout.buckets[b].len,
        ShardMode::Optimizer | ShardMode::Full => layout.chunk(b),
    };
    let solo = world == 1;
    let mut reduced = false;
    let mut buckets = match grads {
        Gradients::Buckets { sums, micro_batches } => {
            wf *= micro_batches.max(1) as f64;
            sums
        }
        Gradients::Reduced { buckets, micro_batches } => {
            wf *= micro_batches.max(1) as f64;
            reduced = true;
            buckets
        }
        Gradients::Parts { parts, sumsq } => {
            if !solo {
                return Err(candle_core::Error::Msg(format!(
                    "unexchanged gradient parts on a world of {world}: they must go as buckets"
                ))
                .into());
            }
            let t1 = Instant::now();
            let grad_norm = sumsq.sqrt();
            let own_offsets = par.shard == ShardMode::None;
            let step = PartsStep { grad_scale: clip_scale(grad_norm, grad_clip), lr, write_params: own_offsets };
            let written = step_from_parts(opt, index, parts, layout, part_len, step)?;
            let (full_params, gather_s) = finish(ctx, opt, solo, written)?;
            return Ok(Applied {
                grad_norm,
                full_params,
                comm_s: gather_s,
                opt_s: t1.elapsed().as_secs_f64() - gather_s,
            });
        }
    };
    // Summed over ranks bucket by bucket (full buckets, or this rank's chunk
    // of each); the mean's 1/world rides in the AdamW step's gradient scale.
    if !solo && !reduced {
        for bk in buckets.iter_mut() {
            *bk = match par.shard {
                ShardMode::None => ctx.coll.all_reduce_sum(bk)?,
                ShardMode::Optimizer | ShardMode::Full => ctx.coll.reduce_scatter_sum(bk)?,
            };
        }
    }
    // The squared norm is summed chunk by chunk in rank order in both modes,
    // so shard = none and shard = optimizer clip identically, bit for bit
    // (the sum over ranks is of the rank-summed gradient: ÷ world²).
    let sumsq = match par.shard {
        ShardMode::None => {
            let mut s = 0.0;
            for r in 0..world {
                s += sumsq_parts(&bucket_chunks(&buckets, layout, r)?)?;
            }
            s
        }
        ShardMode::Optimizer | ShardMode::Full if solo => sumsq_parts(&buckets)?,
        ShardMode::Optimizer | ShardMode::Full => ctx.coll.all_reduce_f64(&[sumsq_parts(&buckets)?])?[0],
    } / (wf * wf);
    let mut comm_s = t0.elapsed().as_secs_f64();

    let t1 = Instant::now();
    let grad_norm = sumsq.sqrt();
    let scale = clip_scale(grad_norm, grad_clip);
    let mut parts = Vec::with_capacity(buckets.len());
    let mut off = 0;
    for (b, bk) in buckets.into_iter().enumerate() {
        let k = part_len(b);
        parts.push((off, bk.narrow(0, 0, k)?));
        off += k;
    }
    opt.step_parts(&parts, scale / wf, lr)?; // ÷ 1 is exact: a world of one keeps its bits
    drop(parts);
    let (full_params, gather_s) = finish(ctx, opt, solo, false)?;
    comm_s += gather_s;
    Ok(Applied { grad_norm, full_params, comm_s, opt_s: t1.elapsed().as_secs_f64() - gather_s })
}

/// Whether the step ends without waiting for its optimizer: a world of one
/// with unsharded state (the next step's kernels follow on the same
/// stream), unless `NF_SYNC_STEP_END=1`. Sharded and multi-rank steps keep
/// the wait: their gathers and reductions run on other streams.
pub fn defers_step_end(par: &Parallelism) -> bool {
    par.world == 1 && par.shard == ShardMode::None && !crate::trainer::clock::sync_step_end()
}

/// Whether a sharded rank keeps the joined f32 master after each update
/// (`Trainer::full_params`, what `model.safetensors` holds): f32 parameters
/// are the master values exactly; others (bf16 on a GPU) need the copy, on
/// the rank that writes checkpoints only — a joined copy on every rank cost
/// a model's f32 worth of memory and a full-length concatenation each step.
pub fn keeps_joined_master(par: &Parallelism, index: &ParamIndex) -> bool {
    !index.all_f32() && par.is_primary()
}

/// The new values into the model's parameters (all-gathered when sharded):
/// the full f32 parameters where the model's own do not hold them exactly,
/// and the seconds spent gathering. `written`: the step already wrote them.
fn finish(
    ctx: &mut UpdateCtx<'_>,
    opt: &AdamW,
    solo: bool,
    written: bool,
) -> Result<(Option<Tensor>, f64), TrainError> {
    let (par, layout, index) = (ctx.par, ctx.layout, ctx.index);
    let mut gather_s = 0.0; // the all-gather counts as communication
    let full_params = match par.shard {
        ShardMode::None => {
            if !written {
                index.assign(&opt.master)?;
            }
            Some(opt.master.clone())
        }
        ShardMode::Optimizer => {
            let tg = Instant::now();
            let mut off = 0;
            let mut gathered = Vec::with_capacity(layout.buckets.len());
            for b in 0..layout.buckets.len() {
                let k = layout.chunk(b);
                let mine = opt.master.narrow(0, off, k)?;
                gathered.push(if solo { mine } else { ctx.coll.all_gather(&mine)? });
                off += k;
            }
            gather_s = tg.elapsed().as_secs_f64();
            index.assign_buckets(&gathered, layout)?;
            if !keeps_joined_master(par, index) {
                None
            } else {
                Some(join_buckets(&gathered, layout)?)
            }
        }
        // nothing to gather: the next step's per-unit gathers read the new master chunks
        ShardMode::Full => None,
    };
    if !defers_step_end(par) {
        opt.master.device().synchronize()?;
    }
    Ok((full_params, gather_s))
}
