//! Gradient buckets reduced while the backward runs (`parallel.overlap`),
//! as PyTorch DDP does: the backward reports each parameter's gradient as
//! soon as it is final (`Losses::backward_with`); once every parameter with
//! values in a bucket has been reported, the bucket is built and its sum
//! over ranks (all-reduce, or reduce-scatter with `shard = "optimizer"`)
//! starts while the backward goes on: on NCCL's communication stream
//! (`collective::StreamReduce`), or on a communication thread that drives
//! the threads and TCP backends.
//! Buckets nobody reported (parameters without a gradient this step: an
//! MCP depth with no valid frame) go after the backward, in bucket order.
//!
//! Correct by construction: each bucket is built from the same gradients
//! by the same code as after the backward, and reduced by the same
//! collective call; only the order in which buckets travel changes, and
//! the CPU backends sum every element in rank order whatever that order.
//! So the parameters after a step are bit-identical with and without
//! overlap (tested on threads and TCP). The order is the backward's, the
//! same on every rank (the graphs have the same structure); the flat space
//! is laid out in that order ([`crate::order`]), so the buckets go in
//! bucket order, one after another as the backward goes
//! (`tests::buckets_in_backward_order_go_progressively_and_in_order`).

use std::collections::HashMap;
use std::sync::mpsc;
use std::time::Instant;

use candle_core::backprop::GradStore;
use candle_core::{Device, Tensor, TensorId};
use nf_model::Losses;

use crate::collective::{CResult, Collective, CollectiveError};
use crate::flat::ParamIndex;
use crate::parallel::{FlatLayout, ShardMode};
use crate::trainer::TrainError;

/// Which buckets each parameter's values fall in, and how many parameters
/// each bucket waits for: built once per run.
pub struct BucketPlan {
    /// Parameter id → (first bucket, last bucket).
    spans: HashMap<TensorId, (usize, usize)>,
    /// Parameters with values in each bucket.
    members: Vec<Vec<TensorId>>,
    /// Parameter id → its values.
    numel: HashMap<TensorId, usize>,
}

impl BucketPlan {
    pub fn new(index: &ParamIndex, layout: &FlatLayout) -> Self {
        let mut members = vec![vec![]; layout.buckets.len()];
        let mut spans = HashMap::new();
        for (id, first, last) in index.bucket_spans(layout) {
            spans.insert(id, (first, last));
            for m in &mut members[first..=last] {
                m.push(id);
            }
        }
        let (ids, _) = index.slots();
        let numel = ids.iter().map(|t| (t.id(), t.elem_count())).collect();
        Self { spans, members, numel }
    }
}

/// The buckets of one backward, reduced over ranks.
pub struct Reduced {
    /// Bucket b, summed over ranks (its chunk with `shard = "optimizer"`).
    pub buckets: Vec<Tensor>,
    /// Buckets handed over while the backward was still running.
    pub early: usize,
    /// Seconds the communication thread spent in collectives.
    pub comm_s: f64,
    /// Seconds the step waited for communication after its backward
    /// (`nf_train_step_comm_wait_seconds`).
    pub wait_s: f64,
}

/// What one overlapped backward reads: the parameters, their buckets, and
/// the sums of the step's earlier micro-batches (gradient accumulation).
pub struct OverlapInputs<'a> {
    pub index: &'a ParamIndex,
    pub layout: &'a FlatLayout,
    pub plan: &'a BucketPlan,
    pub device: &'a Device,
    pub shard: ShardMode,
    /// Bucket b of the earlier micro-batches' summed gradients, added to
    /// this one's before it is reduced (`a + g`, as without overlap).
    pub earlier: Option<Vec<Tensor>>,
}

/// Whether `coll` can reduce while the backward runs: on a stream of its
/// own (NCCL) or from a communication thread (threads, TCP).
pub fn can_overlap(coll: &mut dyn Collective) -> bool {
    coll.stream_reduce().is_some() || coll.overlappable().is_some()
}

/// The backward of `losses` with every bucket reduced by `coll` as soon as
/// its gradients are final: started on the collective's own stream (NCCL),
/// or handed to a communication thread (threads, TCP). `coll` must
/// [`can_overlap`].
pub fn backward_reduced(
    losses: &Losses,
    inp: OverlapInputs<'_>,
    coll: &mut dyn Collective,
) -> Result<Reduced, TrainError> {
    let rank = coll.rank();
    let n = inp.layout.buckets.len();
    let scatter = inp.shard == ShardMode::Optimizer;
    if coll.stream_reduce().is_some() {
        let sr = coll.stream_reduce().expect("checked above");
        let mut failed = None;
        let early = buckets_as_final(losses, inp, &mut |b, t, _| {
            if failed.is_none() {
                failed = sr.start(b, &t, scatter).err();
            }
        })?;
        if let Some(e) = failed {
            return Err(e.into());
        }
        let t_wait = Instant::now();
        let buckets = sr.finish(n)?;
        let wait_s = t_wait.elapsed().as_secs_f64();
        // the host sees only what it waited: the collectives' own time is on the device
        return Ok(Reduced { buckets, early, comm_s: wait_s, wait_s });
    }
    let Some(coll) = coll.overlappable() else {
        return Err(aborted(rank, format!("the {} backend cannot reduce during the backward", coll.backend())).into());
    };
    let (tx, rx) = mpsc::channel::<(usize, Tensor)>();
    std::thread::scope(|s| {
        let comm = std::thread::Builder::new()
            .name("nf-comm".into())
            .spawn_scoped(s, move || communicate(coll, scatter, n, rx))
            .map_err(|e| aborted(rank, format!("starting the communication thread: {e}")))?;
        // a closed channel means the thread failed: its error comes at the join
        let early = buckets_as_final(losses, inp, &mut |b, t, _| {
            let _ = tx.send((b, t));
        });
        drop(tx); // the thread ends after the last bucket
        let t_wait = Instant::now();
        let joined = comm.join().unwrap_or_else(|_| Err(aborted(rank, "the communication thread panicked".into())));
        let wait_s = t_wait.elapsed().as_secs_f64();
        let early = early?;
        let (buckets, comm_s) = joined?;
        Ok(Reduced { buckets, early, comm_s, wait_s })
    })
}

/// Runs the backward of `losses`, passing each bucket to `submit` as soon
/// as every parameter with values in it has its final gradient (built, and
/// added to the earlier micro-batches' sum), with how many values' gradients
/// the backward had reported final by then; then the buckets nobody reported,
/// in bucket order. A parameter's gradient leaves the store once every
/// bucket it spans is built. Returns how many went during the backward.
fn buckets_as_final(
    losses: &Losses,
    inp: OverlapInputs<'_>,
    submit: &mut dyn FnMut(usize, Tensor, usize),
) -> Result<usize, TrainError> {
    let OverlapInputs { index, layout, plan, device, shard: _, mut earlier } = inp;
    let n = layout.buckets.len();
    let mut pending: Vec<usize> = plan.members.iter().map(Vec::len).collect();
    let mut sent = vec![false; n];
    let mut build = |b: usize, g: &mut GradStore, sent: &mut [bool]| -> candle_core::Result<Tensor> {
        let mut bucket = index.gradient_bucket(g, layout, b, device)?;
        if let Some(e) = earlier.as_mut() {
            bucket = (&e[b] + &bucket)?;
            e[b] = Tensor::zeros(0, candle_core::DType::F32, device)?; // its memory goes now
        }
        sent[b] = true;
        for id in &plan.members[b] {
            let (first, last) = plan.spans[id];
            if sent[first..=last].iter().all(|&x| x) {
                g.remove_id(*id);
            }
        }
        Ok(bucket)
    };
    let (mut early, mut reported) = (0, 0);
    let mut g = losses.backward_with(&mut |id, g| {
        let Some(&(first, last)) = plan.spans.get(&id) else { return Ok(()) };
        reported += plan.numel[&id];
        for (b, left) in pending.iter_mut().enumerate().take(last + 1).skip(first) {
            *left -= 1;
            if *left == 0 {
                submit(b, build(b, g, &mut sent)?, reported);
                early += 1;
            }
        }
        Ok(())
    })?;
    for b in 0..n {
        if !sent[b] {
            submit(b, build(b, &mut g, &mut sent)?, reported);
        }
    }
    Ok(early)
}

fn aborted(rank: usize, reason: String) -> CollectiveError {
    CollectiveError::Aborted { rank, op: "overlapped reduction", seq: 0, reason }
}

/// The communication thread: reduces each bucket it receives, in the order
/// received, until the channel closes; then every bucket must have come.
fn communicate(
    coll: &mut (dyn Collective + Send),
    scatter: bool,
    n: usize,
    rx: mpsc::Receiver<(usize, Tensor)>,
) -> CResult<(Vec<Tensor>, f64)> {
    let mut out: Vec<Option<Tensor>> = vec![None; n];
    let mut busy = 0.0;
    for (b, bucket) in rx {
        let t = Instant::now();
        out[b] = Some(if scatter { coll.reduce_scatter_sum(&bucket)? } else { coll.all_reduce_sum(&bucket)? });
        busy += t.elapsed().as_secs_f64();
    }
    let rank = coll.rank();
    let buckets = out
        .into_iter()
        .enumerate()
        .map(|(b, t)| {
            t.ok_or_else(|| aborted(rank, format!("bucket {b} of {n} was never handed to the communication thread")))
        })
        .collect::<CResult<Vec<_>>>()?;
    Ok((buckets, busy))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::order::FlatOrder;
    use nf_model::Recompute;

    /// One backward of the tiny preset at `layers` main layers with
    /// `buckets` buckets laid out in `order`: when each bucket was handed
    /// over, as (bucket, values whose gradients were final by then), in the
    /// order handed; how many went during the backward; the values.
    fn handed(
        order: FlatOrder,
        layers: usize,
        buckets: usize,
        recompute: Recompute,
    ) -> (Vec<(usize, usize)>, usize, usize) {
        let (model, losses) = crate::order::tests::tiny_losses(layers, 1, (recompute, 1));
        let index = ParamIndex::with_order(&model.params, order);
        let layout = FlatLayout::new(index.numel, index.numel.div_ceil(buckets), 1).unwrap();
        let plan = BucketPlan::new(&index, &layout);
        let inp = OverlapInputs {
            index: &index,
            layout: &layout,
            plan: &plan,
            device: &Device::Cpu,
            shard: ShardMode::None,
            earlier: None,
        };
        let mut log = vec![];
        let early = buckets_as_final(&losses, inp, &mut |b, _, done| log.push((b, done))).unwrap();
        assert_eq!(log.len(), layout.buckets.len());
        (log, early, index.numel)
    }

    /// The communication `log`'s buckets leave after the backward when
    /// they are reduced one at a time in the order handed, each taking
    /// `ratio` × its values' share of the backward (`coordinator plan`'s
    /// overlap model: finishᵢ = max(readyᵢ, finishᵢ₋₁) + tᵢ, ready ∝ values
    /// final), as a fraction of the backward.
    fn exposed(log: &[(usize, usize)], layout: &FlatLayout, ratio: f64) -> f64 {
        let n = layout.numel as f64;
        let mut finish = 0.0f64;
        for &(b, ready) in log {
            finish = finish.max(ready as f64 / n) + ratio * layout.buckets[b].len as f64 / n;
        }
        (finish - 1.0).max(0.0)
    }

    /// Buckets in reverse execution order are handed over one after
    /// another as the backward goes, in bucket order, each about when its
    /// own values' gradients are final; so the communication left after the
    /// backward is close to the least possible, the last bucket's. Progress
    /// is counted in values whose gradients are final (what `coordinator
    /// plan` takes readiness to be proportional to). Tiny preset at 30 main
    /// layers (Wan's count: `blocks.1` sorts beside `blocks.10`..`blocks.19`),
    /// 1.81 M values in 16 buckets, stored and recomputed activations.
    ///
    /// Measured (stored activations): in backward order bucket 0 went at
    /// 6.5 % of the backward, then one every ~6 %, 1 of 16 in its last 5 %;
    /// reduced one at a time at a communication cost of 1× the backward
    /// (0.5×), 8.7 % (3.1 %) of the backward stays exposed (recomputed
    /// blocks: 7.2 %), against a floor of 6.25 % (3.1 %), the last bucket.
    /// In sorted-name order the first bucket went at 19 %, in the order 9,
    /// 8, 7, 6, 4, 3, 2, 1, 12, 11, 10, 5, 14, 13, 0, 15, with 4 of 16 in
    /// the last 5 % (the MCP blocks and projections
    /// share buckets with the condition and patch embedders, final last;
    /// `blocks.1` with `blocks.10`), and 27.8 % (9.9 %) stayed exposed:
    /// 3.2× as much. (At 64 buckets: 4.1 % against 10.3 % at 1×.)
    #[test]
    fn buckets_in_backward_order_go_progressively_and_in_order() {
        for recompute in [Recompute::None, Recompute::Blocks] {
            let (log, early, values) = handed(FlatOrder::Backward, 30, 16, recompute);
            let (old, old_early, _) = handed(FlatOrder::SortedName, 30, 16, recompute);
            let layout = FlatLayout::new(values, values.div_ceil(16), 1).unwrap();
            let pct = |l: &[(usize, usize)]| l.iter().map(|&(b, r)| (b, 100 * r / values)).collect::<Vec<_>>();
            let (x, x_old) = (exposed(&log, &layout, 1.0), exposed(&old, &layout, 1.0));
            eprintln!(
                "{recompute:?}, {values} values; (bucket, % of values final when handed) in backward order: {:?}, \
                 exposed {x:.3}; sorted names: {:?}, exposed {x_old:.3}",
                pct(&log),
                pct(&old)
            );
            let n = log.len();
            assert_eq!((early, old_early), (n, n), "{recompute:?}: every bucket went during the backward");
            assert_eq!(log.iter().map(|&(b, _)| b).collect::<Vec<_>>(), (0..n).collect::<Vec<_>>(), "{recompute:?}");
            // the first bucket long before the end, few waiting for it
            let late = |l: &[(usize, usize)]| l.iter().filter(|&&(_, r)| 20 * r >= 19 * values).count();
            assert!(8 * log[0].1 < values, "{recompute:?}: first bucket at {} of {values}", log[0].1);
            assert!(late(&log) <= 2, "{recompute:?}: {} buckets waited for the last 5 %", late(&log));
            let floor = layout.buckets[n - 1].len as f64 / values as f64;
            assert!(x < 1.5 * floor, "{recompute:?}: exposed {x:.3} of the backward, floor {floor:.3}");
            // the old layout: the first bucket later, more at the end, more exposed
            let first_old = old.iter().map(|&(_, r)| r).min().unwrap();
            assert!(first_old > 2 * log[0].1, "{recompute:?}: sorted names' first bucket at {first_old}");
            assert!(late(&old) > late(&log), "{recompute:?}: sorted names: {} buckets at the end", late(&old));
            assert!(
                x_old > 2.0 * x,
                "{recompute:?}: exposed {x_old:.3} in sorted-name order, {x:.3} in backward order"
            );
        }
    }
}
