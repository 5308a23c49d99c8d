//! Forward and backward of one step's micro-batches with `shard = "full"`
//! ([`crate::fsdp`] says how): a communication thread owns the collective
//! while the passes run (threads and TCP with `parallel.overlap`), or the
//! gatherer runs the same requests inline on this thread (NCCL, or overlap
//! off); the step's model view gathers the rest units once and each block
//! per use; gradients leave reduce-scattered, as this rank's chunk of every
//! unit.

use std::sync::{mpsc, Arc};
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use nf_model::recompute::BlockGather;
use nf_model::{Batch, BatchDims, LossValues, Objective, StepDraws, WanModel};

use super::micro::{mean_values, sum_values, CommTimes, Micro};
use super::{TrainError, Trainer};
use crate::collective::CollectiveError;
use crate::config::RunConfig;
use crate::fsdp::Gatherer;
use crate::update::Gradients;

/// What the passes read: the skeleton model (names, shapes, config), the
/// objective and config, this rank's batch, and where it is in the run.
struct PassInputs<'a> {
    model: &'a WanModel,
    objective: &'a Objective,
    cfg: &'a RunConfig,
    full: &'a Batch,
    step: u64,
    rank: usize,
    device: &'a Device,
}

/// What the passes leave besides the reduced gradients.
struct Passes {
    local: LossValues,
    draws: StepDraws,
    dims: BatchDims,
    t_fwd: f64,
    t_bwd: f64,
    t_fwd_issue: f64,
}

fn aborted(rank: usize, reason: String) -> CollectiveError {
    CollectiveError::Aborted { rank, op: "shard communication", seq: 0, reason }
}

impl Trainer {
    /// [`Self::forward_backward`] with `shard = "full"`.
    pub(super) fn forward_backward_full(&mut self, full: &Batch) -> Result<Micro, TrainError> {
        let units = self.fsdp.clone().expect("shard = full has units");
        let layout = Arc::new(self.layout.clone());
        let chunks = crate::fsdp::master_chunks(&self.opt.master, &layout)?;
        let dev = self.device.clone();
        let (rank, k) = (self.par.rank, self.cfg.parallel.accumulate);
        if self.train_flops_per_sample == 0.0 {
            let d = full.narrow(0, full.latents.dim(0)? / k)?.dims(&self.model.cfg)?;
            let tok = nf_model::flops::SampleTokens::new(&self.model.cfg, d.frames, d.height, d.width);
            self.train_flops_per_sample = nf_model::flops::step_flops(&self.model.cfg, &tok, 1.0).training();
        }
        let inp = PassInputs {
            model: &self.model,
            objective: &self.objective,
            cfg: &self.cfg,
            full,
            step: self.step,
            rank,
            device: &dev,
        };
        let dtype = self.model.dtype();
        let cfg = &inp.model.cfg;
        // overlap on a backend a thread can drive: the communication thread;
        // else (NCCL, overlap off) the same requests run inline, in order
        let threaded = self.cfg.parallel.overlap && self.coll.overlappable().is_some();
        let (passes, served, wait_s, reduced) = if !threaded {
            let coll = std::mem::replace(&mut self.coll, Box::new(crate::collective::Solo));
            let g = Arc::new(Gatherer::inline(units, layout.clone(), cfg, dtype, &dev, coll, chunks));
            let passes = run_passes(&g, &inp, dtype);
            let (wait_s, _) = g.close();
            let (coll, served) = g.finish().expect("an inline gatherer is finished once, on its thread");
            self.coll = coll;
            let (served, reduced) = match served {
                Ok((s, r)) => (Ok(s), r),
                Err(e) => (Err(e), 0),
            };
            (passes, Some(served), wait_s, reduced)
        } else {
            let coll = self.coll.overlappable().expect("checked");
            std::thread::scope(|s| {
                let (req_tx, req_rx) = mpsc::channel();
                let (rep_tx, rep_rx) = mpsc::channel();
                let comm = std::thread::Builder::new()
                    .name("nf-shard".into())
                    .spawn_scoped(s, move || crate::fsdp::serve(coll, chunks, req_rx, rep_tx));
                let comm = match comm {
                    Ok(c) => c,
                    Err(e) => {
                        let e = aborted(rank, format!("starting the shard communication thread: {e}"));
                        return (Err(e.into()), None, 0.0, 0);
                    }
                };
                let g = Arc::new(Gatherer::new(units, layout.clone(), cfg, dtype, &dev, req_tx, rep_rx));
                let passes = run_passes(&g, &inp, dtype);
                let (mut wait_s, reduced) = g.close();
                drop(g);
                let t = Instant::now();
                let served =
                    comm.join().unwrap_or_else(|_| Err(aborted(rank, "the communication thread panicked".into())));
                wait_s += t.elapsed().as_secs_f64();
                (passes, Some(served), wait_s, reduced)
            })
        };
        // a failed collective is the cause; the passes only saw the thread stop
        let (served, p) = match (served, passes) {
            (Some(Err(e)), _) => return Err(e.into()),
            (_, Err(e)) => return Err(e),
            (Some(Ok(s)), Ok(p)) => (s, p),
            (None, Ok(_)) => unreachable!("the passes ran only with a communication side"),
        };
        self.prefetch()?;
        let buckets = served
            .grads
            .into_iter()
            .enumerate()
            .map(|(u, g)| match g {
                Some(g) => Ok(g),
                None => Tensor::zeros(self.layout.chunk(u), DType::F32, &dev),
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        let local_sumsq = crate::flat::sumsq_parts(&buckets)?;
        Ok(Micro {
            gradients: Gradients::Reduced { buckets, micro_batches: k },
            local: p.local,
            local_sumsq,
            draws: p.draws,
            dims: p.dims,
            t_fwd: p.t_fwd,
            t_bwd: p.t_bwd,
            t_fwd_issue: p.t_fwd_issue,
            // the backward's gradients are reduce-scattered as they are final: no separate issue time
            t_bwd_issue: p.t_bwd,
            comm: Some(CommTimes { busy_s: served.busy_s, wait_s, early: reduced }),
        })
    }
}

/// The step's micro-batches over the model view of `g`'s gathers.
fn run_passes(g: &Arc<Gatherer>, inp: &PassInputs<'_>, dtype: DType) -> Result<Passes, TrainError> {
    let (model, dev) = (inp.model, inp.device);
    let k = inp.cfg.parallel.accumulate;
    // 1. the rest units, gathered once for the step (and the first block's gather started)
    let rest = g.rest_units();
    for &u in &rest {
        g.prefetch_unit(u)?;
    }
    if let Some(b) = model.blocks.first() {
        g.prefetch(b.name())?;
    }
    // the placeholders as they are (variables: no copy), then the gathered rest over them
    let mut tensors: std::collections::HashMap<String, Tensor> =
        model.params.vars().into_iter().map(|(n, v)| (n, v.as_tensor().clone())).collect();
    let mut rest_params = Vec::with_capacity(rest.len());
    for &u in &rest {
        let full = g.fetch(u)?;
        let views = g.views(u, &full)?;
        rest_params.push((u, views.iter().map(|(_, t)| t.clone()).collect::<Vec<_>>()));
        tensors.extend(views);
    }
    let gather: Arc<dyn BlockGather> = g.clone();
    let mut view = WanModel::view(&model.cfg, tensors, dtype, dev, gather)?;
    view.null_text = model.null_text.clone();

    // 2. each micro-batch: forward (blocks gathered per use), backward
    // (blocks gathered again, their gradients reduce-scattered as they are
    // final), then the rest units' gradients reduce-scattered
    let b_micro = inp.full.latents.dim(0)? / k;
    let (mut t_fwd, mut t_bwd, mut t_fwd_issue) = (0.0, 0.0, 0.0);
    let mut local: Option<LossValues> = None;
    let mut last = None;
    for m in 0..k {
        let b = if k == 1 { inp.full.clone() } else { inp.full.narrow(m * b_micro, b_micro)? };
        let d = b.dims(&view.cfg)?;
        let first = ((inp.rank * k + m) * d.batch) as u64;
        let dr = inp.objective.sample_draws(&view, &d, inp.cfg.job.seed, inp.step, first)?;
        let what = |phase: &str| format!("step {}, {phase} of micro-batch {m} (shard = full)", inp.step + 1);
        let t1 = Instant::now();
        let losses = inp
            .objective
            .forward_train(&view, &b, &dr)
            .and_then(|l| {
                t_fwd_issue += t1.elapsed().as_secs_f64();
                Ok(dev.synchronize().map(|()| l)?)
            })
            .map_err(|e| TrainError::from(e).during(what("forward")))?;
        t_fwd += t1.elapsed().as_secs_f64();
        let t2 = Instant::now();
        let values = losses.values()?;
        let mut grads = losses.backward().map_err(|e| TrainError::from(e).during(what("backward")))?;
        drop(losses);
        for (u, params) in &rest_params {
            g.reduce_unit(*u, params.iter().map(|p| grads.remove(p)).collect())?;
        }
        drop(grads);
        t_bwd += t2.elapsed().as_secs_f64();
        local = Some(match local.take() {
            None => values,
            Some(acc) => sum_values(acc, &values),
        });
        last = Some((dr, d));
    }
    let (draws, dims) = last.expect("accumulate ≥ 1");
    Ok(Passes { local: mean_values(local.expect("accumulate ≥ 1"), k), draws, dims, t_fwd, t_bwd, t_fwd_issue })
}
