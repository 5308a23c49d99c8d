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
//! same on every rank (the graphs have the same structure).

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
        Self { spans, members }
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
        let early = buckets_as_final(losses, inp, &mut |b, t| {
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
        let early = buckets_as_final(losses, inp, &mut |b, t| {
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
/// added to the earlier micro-batches' sum), then the buckets nobody
/// reported, in bucket order. A parameter's gradient leaves the store once
/// every bucket it spans is built. Returns how many went during the backward.
fn buckets_as_final(
    losses: &Losses,
    inp: OverlapInputs<'_>,
    submit: &mut dyn FnMut(usize, Tensor),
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
    let mut early = 0;
    let mut g = losses.backward_with(&mut |id, g| {
        let Some(&(first, last)) = plan.spans.get(&id) else { return Ok(()) };
        for (b, left) in pending.iter_mut().enumerate().take(last + 1).skip(first) {
            *left -= 1;
            if *left == 0 {
                submit(b, build(b, g, &mut sent)?);
                early += 1;
            }
        }
        Ok(())
    })?;
    for b in 0..n {
        if !sent[b] {
            submit(b, build(b, &mut g, &mut sent)?);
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
