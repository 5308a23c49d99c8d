//! Forward and backward of one step's micro-batches (`parallel.accumulate`),
//! their gradients summed into this rank's contribution to the update.
//!
//! Micro-batch m of rank r is the share of rank r·k + m of the
//! accumulation-free world W·k: the loader delivers the rank's streams
//! stream-major, so it is rows m·b..(m+1)·b of the batch, and its draws are
//! keyed by the global index of its first sample. World W × k therefore
//! trains on world W·k's global batches.

use std::time::Instant;

use nf_model::flops::{step_flops, SampleTokens};
use nf_model::{BatchDims, LossValues, StepDraws};

use super::clock::{self, Mark};
use super::{TrainError, Trainer};
use crate::update::Gradients;

/// What the micro-batches of one step leave for the update.
pub(super) struct Micro {
    pub gradients: Gradients,
    /// Loss values, the mean over the micro-batches.
    pub local: LossValues,
    /// Squared L2 norm of this rank's (summed) gradient.
    pub local_sumsq: f64,
    /// The last micro-batch's draws and dims (chunk size and window are the step's).
    pub draws: StepDraws,
    pub dims: BatchDims,
    pub t_fwd: f64,
    pub t_bwd: f64,
    /// Host seconds to issue the forward and the backward, before the
    /// first wait on the device ([`crate::metrics::StepReport::forward_issue_seconds`]).
    pub t_fwd_issue: f64,
    pub t_bwd_issue: f64,
    /// The overlapped reduction's times (`parallel.overlap`), if it ran.
    pub comm: Option<CommTimes>,
}

/// Seconds the communication thread spent in collectives during and after
/// the backward, the seconds the step then waited for it, and how many
/// buckets went while the backward was still running.
#[derive(Clone, Copy, Debug, Default)]
pub(super) struct CommTimes {
    pub busy_s: f64,
    pub wait_s: f64,
    pub early: usize,
}

/// Loss values of two micro-batches of one step, summed (same M, so the
/// same active depths).
pub(super) fn sum_values(mut a: LossValues, b: &LossValues) -> LossValues {
    a.video += b.video;
    a.total += b.total;
    a.action = a.action.zip(b.action).map(|(x, y)| x + y);
    for (x, y) in a.mcp.iter_mut().zip(&b.mcp) {
        *x += y;
    }
    a
}

/// The mean over `k` micro-batches of their summed values (k = 1: as they are).
pub(super) fn mean_values(mut a: LossValues, k: usize) -> LossValues {
    if k > 1 {
        let kf = k as f64;
        a.video /= kf;
        a.total /= kf;
        a.action = a.action.map(|x| x / kf);
        a.mcp.iter_mut().for_each(|x| *x /= kf);
    }
    a
}

impl Trainer {
    /// Forward and backward of each of the step's `accumulate` micro-batches
    /// of `full` (this rank's batch on the device), gradients summed.
    pub(super) fn forward_backward(&mut self, full: &nf_model::Batch) -> Result<Micro, TrainError> {
        if self.fsdp.is_some() {
            return self.forward_backward_full(full);
        }
        let dev = self.device.clone();
        let (rank, world, k) = (self.par.rank, self.par.world, self.cfg.parallel.accumulate);
        let b_micro = full.latents.dim(0)? / k;
        let (mut t_fwd_issue, mut t_bwd_issue) = (0.0, 0.0);
        // each micro-batch's start, forward end and backward end (and the host's
        // wait for an overlapped reduction before that end, not the backward's),
        // timed and its loss values read once the device has run them (the
        // norm's read below)
        let mut marks: Vec<([Mark; 3], f64)> = Vec::with_capacity(k);
        let mut pending = Vec::with_capacity(k);
        let mut gradients = None;
        let mut last = None;
        let mut comm = None;
        for m in 0..k {
            let b = if k == 1 { full.clone() } else { full.narrow(m * b_micro, b_micro)? };
            let d = b.dims(&self.model.cfg)?;
            if self.train_flops_per_sample == 0.0 {
                let tok = SampleTokens::new(&self.model.cfg, d.frames, d.height, d.width);
                self.train_flops_per_sample = step_flops(&self.model.cfg, &tok, 1.0).training();
            }
            let first = ((rank * k + m) * d.batch) as u64;
            let dr = self.objective.sample_draws(&self.model, &d, self.cfg.job.seed, self.step, first)?;
            let what = |phase: &str| {
                let tokens = SampleTokens::new(&self.model.cfg, d.frames, d.height, d.width).seq_len();
                format!("step {}, {phase} of micro-batch {m} ({} samples × {tokens} tokens)", self.step + 1, d.batch)
            };
            let m0 = Mark::now(&dev);
            let t1 = Instant::now();
            let losses = self
                .objective
                .forward_train(&self.model, &b, &dr)
                .and_then(|l| {
                    t_fwd_issue += t1.elapsed().as_secs_f64();
                    if clock::sync_forward() {
                        dev.synchronize()?;
                    }
                    Ok(l)
                })
                .map_err(|e| TrainError::from(e).during(what("forward")))?;
            let m1 = Mark::now(&dev);
            nf_model::memtrace(&dev, "after forward");
            let t2 = Instant::now();
            let mut reduction_wait = 0.0;
            pending.push(losses.pending_values());
            if m + 1 == k && world > 1 && self.cfg.parallel.overlap && crate::overlap::can_overlap(&mut *self.coll) {
                // the last micro-batch's buckets reduced while its backward runs
                let earlier = match gradients.take() {
                    Some(Gradients::Buckets { sums, .. }) => Some(sums),
                    _ => None,
                };
                let inp = crate::overlap::OverlapInputs {
                    index: &self.index,
                    layout: &self.layout,
                    plan: &self.plan,
                    device: &dev,
                    shard: self.par.shard,
                    earlier,
                };
                let r = crate::overlap::backward_reduced(&losses, inp, &mut *self.coll)
                    .map_err(|e| e.during(what("backward and overlapped reduction")))?;
                drop(losses);
                // the overlapped backward has no wait of its own before the reduction's
                t_bwd_issue += t2.elapsed().as_secs_f64() - r.wait_s;
                reduction_wait = r.wait_s;
                comm = Some(CommTimes { busy_s: r.comm_s, wait_s: r.wait_s, early: r.early });
                gradients = Some(Gradients::Reduced { buckets: r.buckets, micro_batches: m + 1 });
                self.prefetch()?;
            } else {
                let mut grads = losses.backward().map_err(|e| TrainError::from(e).during(what("backward")))?;
                nf_model::memtrace(&dev, "after backward (gradient store)");
                if m + 1 == k {
                    // the backward is queued: the next batch's fetch and upload overlap it
                    self.prefetch()?;
                }
                drop(losses); // what the released backward left of the graph goes before the gradients are copied
                              // A world of one without accumulation takes its gradients out of
                              // candle's store as they are (no f32 copy of any gradient) for both
                              // the norm and the step; otherwise they go into f32 buckets, summed
                              // over the micro-batches. The store goes then, with what else it held.
                let mut issued = None; // the norm's read waits for the device
                gradients = Some(if world == 1 && k == 1 {
                    let parts = self.index.take_gradient_parts(&mut grads, &self.layout, &dev)?;
                    issued = Some(t2.elapsed().as_secs_f64());
                    let s = parts.sumsq()?;
                    Gradients::Parts { parts, sumsq: s }
                } else {
                    let buckets = self.index.take_gradient_buckets(&mut grads, &self.layout, &dev)?;
                    let sums = match gradients.take() {
                        Some(Gradients::Buckets { sums, .. }) => {
                            sums.iter().zip(&buckets).map(|(a, g)| a + g).collect::<candle_core::Result<Vec<_>>>()?
                        }
                        _ => buckets,
                    };
                    Gradients::Buckets { sums, micro_batches: m + 1 }
                });
                drop(grads);
                t_bwd_issue += issued.unwrap_or(t2.elapsed().as_secs_f64());
                nf_model::memtrace(&dev, "after backward (gradients taken)");
            }
            marks.push(([m0, m1, Mark::now(&dev)], reduction_wait));
            last = Some((dr, d));
        }
        let (gradients, (draws, dims)) = (gradients.expect("accumulate ≥ 1"), last.expect("accumulate ≥ 1"));
        let local_sumsq = match &gradients {
            Gradients::Parts { sumsq, .. } => *sumsq,
            Gradients::Buckets { sums, .. } => crate::flat::sumsq_parts(sums)?,
            // already summed over ranks: finite exactly when every rank's was
            Gradients::Reduced { buckets, .. } => crate::flat::sumsq_parts(buckets)?,
        };
        // the norm's read waited for every micro-batch's backward
        let t_fwd = marks.iter().map(|([a, b, _], _)| a.seconds_to(b)).sum();
        let t_bwd = marks.iter().map(|([_, b, c], wait)| (b.seconds_to(c) - wait).max(0.0)).sum();
        let mut local: Option<LossValues> = None;
        for p in &pending {
            let values = p.read()?;
            local = Some(match local.take() {
                None => values,
                Some(acc) => sum_values(acc, &values),
            });
        }
        Ok(Micro {
            gradients,
            local: mean_values(local.expect("accumulate ≥ 1"), k),
            local_sumsq,
            draws,
            dims,
            t_fwd,
            t_bwd,
            t_fwd_issue,
            t_bwd_issue,
            comm,
        })
    }
}
