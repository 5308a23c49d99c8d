//! `worker bench` and `worker check-device`: the training-step benchmark
//! of one device (no data loader, no collectives), and the device-vs-CPU
//! correctness check of loss terms and gradients.
//!
//! The benchmark drives the trainer's own step (`Trainer::train_step`) on
//! one in-memory batch: the step's draws, the batch upload, forward,
//! backward, the (world-of-one) reduction, AdamW and the bookkeeping, timed
//! as the trainer reports them — so the bench and `worker train` cannot
//! drift apart. It reports the median over the measured steps, tokens/s,
//! MFU against the card's datasheet peak and against the bf16 (or f32)
//! matmul rate measured in the same process, peak device memory, and —
//! with `--compare-mcp` — the MCP overhead next to its FLOP share.

use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use nf_model::flops::{executed_step_flops, step_flops, SampleTokens};
use nf_model::{Batch, ModelConfig, Objective, ObjectiveConfig, Rng, WanModel};
use serde::Serialize;

use crate::collective::Solo;
use crate::config::{ComputeDtype, DeviceKind, RunConfig};
use crate::flat::ParamIndex;
use crate::metrics::StepReport;
use crate::parallel::{FlatLayout, Parallelism, ShardMode};
use crate::peak::{datasheet_peak_flops, device_name, measure_peak_flops};
use crate::trainer::{StepOutcome, TrainError, Trainer, WorkerContext};

/// Shapes and options of a benchmark run.
#[derive(Clone, Debug)]
pub struct BenchOptions {
    pub model: ModelConfig,
    pub batch: usize,
    pub frames: usize,
    pub height: usize,
    pub width: usize,
    pub chunk_size: usize,
    pub warmup: usize,
    pub steps: usize,
    pub dtype: DType,
    /// After the timed steps, one more step with per-primitive forward timing.
    pub profile_ops: bool,
    /// Activation recomputation per block (`objective.recompute = "blocks"`).
    pub recompute: bool,
    /// With `recompute`: every n-th block recomputed (`objective.recompute_every`).
    pub recompute_every: usize,
}

#[derive(Clone, Debug, Serialize)]
pub struct BenchResult {
    pub preset_layers: usize,
    pub mcp: bool,
    pub recompute: bool,
    pub recompute_every: usize,
    pub batch: usize,
    pub chunk_size: usize,
    pub seq_len: usize,
    pub params: usize,
    /// Medians of the trainer's own step report: the whole step, and its phases.
    pub median_step_s: f64,
    pub median_forward_s: f64,
    pub median_backward_s: f64,
    /// Host time to issue the forward's and the backward's work (see
    /// [`StepReport::forward_issue_seconds`]).
    pub median_forward_issue_s: f64,
    pub median_backward_issue_s: f64,
    /// The gradient exchange (none in a world of one), clipping and AdamW.
    pub median_optimizer_s: f64,
    /// Waiting for the batch on the device (data wait as the trainer reports it).
    pub median_data_wait_s: f64,
    /// Parameter tensors (each is a kernel launch or more in every part).
    pub param_tensors: usize,
    pub tokens_per_s: f64,
    pub train_flops_per_step: f64,
    /// The bf16 (or f32) matmul rate measured in this process: the practical ceiling.
    pub matmul_peak_flops: f64,
    /// Model FLOPs over the measured matmul rate.
    pub mfu: f64,
    pub device_name: String,
    /// The kernel switches the step ran with (`[kernels]`).
    pub kernels: nf_model::KernelConfig,
    /// The card's datasheet dense peak, where known ([`datasheet_peak_flops`]).
    pub datasheet_peak_flops: Option<f64>,
    /// Model FLOPs over the datasheet peak: the MFU other trainers report.
    pub mfu_datasheet: Option<f64>,
    /// What the kernels compute of those FLOPs: attention over live tiles
    /// only, MCP depths with frames at this M only (`flops::executed_step_flops`).
    pub executed_flops_per_step: f64,
    /// Executed FLOPs over the datasheet peak.
    pub mfu_executed_datasheet: Option<f64>,
    /// Device memory in use after the timed steps (driver's view, CUDA).
    pub peak_memory_gib: Option<f64>,
    /// Peaks of the CUDA memory pool over the timed steps (GiB): in use by
    /// tensors and held by the pool, PyTorch's max allocated / max reserved.
    pub pool_peak_gib: Option<(f64, f64)>,
    /// The pool before the timed steps (GiB, in use / held): the peaks of
    /// setup (model and optimizer state built), what is left once setup's
    /// freed memory is trimmed, and the peaks of the warm-up steps — where
    /// held bytes over in-use bytes come from.
    pub pool_stages_gib: Vec<(&'static str, f64, f64)>,
    pub all_step_s: Vec<f64>,
    /// Forward time per primitive of one profiled step: (name, calls, seconds).
    pub forward_profile: Vec<(String, u64, f64)>,
    /// Backward time per op kind of that step (candle's backprop, patched:
    /// `vendor/candle-core/NF-PATCH.md`), slowest first.
    pub backward_profile: Vec<(String, u64, f64)>,
    /// The gradient-norm part of the optimizer phase taken apart on that step.
    pub norm_profile: Option<NormProfile>,
}

fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    s[s.len() / 2]
}

/// Device memory in use (bytes), from the driver: what candle's pools hold
/// plus the context, the analogue of PyTorch's "reserved".
pub fn device_memory_used(device: &Device) -> Option<u64> {
    #[cfg(feature = "cuda")]
    if let Device::Cuda(_) = device {
        return cudarc::driver::result::mem_get_info().ok().map(|(free, total)| (total - free) as u64);
    }
    let _ = device;
    None
}

/// Restarts the CUDA pool's peaks (no-op elsewhere).
fn reset_pool_peaks(device: &Device) -> candle_core::Result<()> {
    #[cfg(feature = "cuda")]
    if let Device::Cuda(d) = device {
        return nf_model::cuda::pool::reset_high_water(d);
    }
    let _ = device;
    Ok(())
}

/// The CUDA pool's (in use, held) in GiB: its peaks since the last reset
/// (`peaks`), or now. None off CUDA.
fn pool_gib(device: &Device, peaks: bool) -> candle_core::Result<Option<(f64, f64)>> {
    #[cfg(feature = "cuda")]
    if let Device::Cuda(d) = device {
        use nf_model::cuda::pool;
        let (used, held) = if peaks { pool::high_water(d)? } else { pool::current(d)? };
        let gib = |b: u64| b as f64 / (1u64 << 30) as f64;
        return Ok(Some((gib(used), gib(held))));
    }
    let _ = (device, peaks);
    Ok(None)
}

/// A synthetic batch of the benchmark shapes on `device`.
pub fn synthetic_batch(
    cfg: &ModelConfig,
    b: usize,
    f: usize,
    h: usize,
    w: usize,
    device: &Device,
) -> candle_core::Result<Batch> {
    let mut rng = Rng::new(0);
    let c = cfg.latent_channels;
    Ok(Batch {
        latents: Tensor::from_vec(rng.normals_f32(b * c * f * h * w), (b, c, f, h, w), device)?,
        text: cfg
            .has_text()
            .then(|| {
                Tensor::from_vec(
                    rng.normals_f32(b * cfg.text_len * cfg.text_dim),
                    (b, cfg.text_len, cfg.text_dim),
                    device,
                )
            })
            .transpose()?,
        actions: cfg
            .has_actions()
            .then(|| {
                let n = b * f * cfg.actions_per_frame * cfg.action_dim;
                Tensor::from_vec(rng.normals_f32(n), (b, f, cfg.actions_per_frame, cfg.action_dim), device)
            })
            .transpose()?,
    })
}

/// The run config the benchmark's trainer runs: the options' model and
/// shapes, M and the window fixed, a world of one, no data, no checkpoints.
pub fn bench_run_config(o: &BenchOptions, device: &Device) -> RunConfig {
    let mut cfg = RunConfig { model: o.model.clone(), ..RunConfig::default() };
    cfg.objective.mcp_loss_weights.truncate(o.model.mcp.depths);
    (cfg.objective.chunk_size_min, cfg.objective.chunk_size_max) = (o.chunk_size, o.chunk_size);
    (cfg.objective.window_min, cfg.objective.window_max) = (BENCH_WINDOW, BENCH_WINDOW);
    if o.recompute {
        cfg.objective.recompute = nf_model::Recompute::Blocks;
        cfg.objective.recompute_every = o.recompute_every.max(1);
    }
    cfg.parallel.batch_size = o.batch;
    cfg.job.seed = 0;
    cfg.job.steps = (o.warmup + o.steps) as u64;
    cfg.job.log_every = u64::MAX;
    cfg.job.metrics_log = false;
    cfg.job.dtype = if o.dtype == DType::F32 { ComputeDtype::F32 } else { ComputeDtype::Bf16 };
    cfg.job.device = if device.is_cpu() { DeviceKind::Cpu } else { DeviceKind::Cuda };
    cfg.job.out_dir = std::env::temp_dir().join(format!("nf-bench-{}", std::process::id())).display().to_string();
    cfg.checkpoint.resume = crate::checkpoint::Resume::None;
    cfg.checkpoint.save_final = false;
    cfg.metrics.port = crate::config::MetricsPort::Off;
    cfg.kernels = nf_model::kernels::current();
    cfg
}

/// The attention window (block-id units) of every benchmark step: wide
/// enough to cover every sequence the presets make (no window cut).
pub const BENCH_WINDOW: usize = 64;

/// Runs the benchmark on `device`: the trainer's own `train_step` (draws,
/// upload, forward, backward, reduction, AdamW, bookkeeping) on one
/// in-memory batch, timed step by step as the trainer reports it.
pub fn run_bench(o: &BenchOptions, device: &Device) -> Result<BenchResult, TrainError> {
    let cfg = &o.model;
    device.synchronize()?;
    reset_pool_peaks(device)?; // setup's peaks are this run's (--compare-mcp runs two)
    let run = bench_run_config(o, device);
    let batch = synthetic_batch(cfg, o.batch, o.frames, o.height, o.width, &Device::Cpu)?;
    let ctx = WorkerContext {
        parallel: Parallelism::new(0, 1, 0, ShardMode::None).map_err(|e| TrainError::Config(e.to_string()))?,
        collective: Box::new(Solo),
        device: device.clone(),
        step_counter: Default::default(),
        stop: Default::default(),
        reporter: None,
    };
    let mut pool_stages_gib = vec![];
    let mut stage = |name: &'static str, read: Option<(f64, f64)>| {
        read.into_iter().for_each(|(u, h)| pool_stages_gib.push((name, u, h)))
    };
    let mut trainer = Trainer::on_fixed_batch(&run, ctx, batch.clone())?;
    device.synchronize()?;
    stage("setup, peak", pool_gib(device, true)?);
    stage("after trimming", pool_gib(device, false)?);
    reset_pool_peaks(device)?;
    let tok = SampleTokens::new(cfg, o.frames, o.height, o.width);
    let flops = step_flops(cfg, &tok, 1.0).training() * o.batch as f64;
    let executed =
        executed_step_flops(cfg, o.frames, o.height, o.width, o.chunk_size, BENCH_WINDOW).training() * o.batch as f64;
    let peak = measure_peak_flops(device, o.dtype)?;
    let mut reports = vec![];
    for i in 0..o.warmup + o.steps {
        if i == o.warmup {
            device.synchronize()?;
            stage("warm-up, peak", pool_gib(device, true)?);
            reset_pool_peaks(device)?;
        }
        match trainer.train_step()? {
            (StepOutcome::Trained(r), _) if i >= o.warmup => reports.push(*r),
            (StepOutcome::Trained(_), _) => {}
            (StepOutcome::SkippedNonFinite, _) => {
                return Err(TrainError::Data(format!("bench step {i}: non-finite loss or gradient")))
            }
        }
    }
    let pool_peak_gib = pool_gib(device, true)?;
    let (mut forward_profile, mut backward_profile, mut norm_profile) = (vec![], vec![], None);
    if o.profile_ops {
        let model = trainer.model();
        let obj = Objective::new(&run.objective);
        let dev_batch = batch.to_device(device)?;
        let dims = dev_batch.dims(cfg)?;
        let d = obj.sample_draws(model, &dims, 0, 999, 0)?;
        nf_model::ops::profile::enable(true);
        let _ = nf_model::ops::profile::take();
        let l = obj.forward_train(model, &dev_batch, &d)?;
        nf_model::ops::profile::enable(false);
        forward_profile = nf_model::ops::profile::take().into_iter().map(|(n, c, s)| (n.to_string(), c, s)).collect();
        candle_core::backprop::profile::enable(true);
        let _ = candle_core::backprop::profile::take();
        let g = l.backward();
        candle_core::backprop::profile::enable(false);
        let mut g = g?;
        drop(l);
        backward_profile = candle_core::backprop::profile::take();
        backward_profile.sort_by(|a, b| b.2.total_cmp(&a.2));
        let index = ParamIndex::new(&model.params);
        let layout = FlatLayout::new(index.numel, 25 * 1024 * 1024 / 4, 1).expect("world 1");
        norm_profile = Some(profile_norm(&index, &mut g, &layout, device)?);
    }
    let col = |f: fn(&StepReport) -> f64| reports.iter().map(f).collect::<Vec<_>>();
    let ts = col(|r| r.step_seconds);
    let med = median(&ts);
    let model = trainer.model();
    let datasheet = datasheet_peak_flops(device, o.dtype);
    Ok(BenchResult {
        forward_profile,
        backward_profile,
        norm_profile,
        preset_layers: cfg.layers,
        mcp: cfg.mcp_enabled(),
        recompute: o.recompute,
        recompute_every: if o.recompute { o.recompute_every.max(1) } else { 0 },
        batch: o.batch,
        chunk_size: o.chunk_size,
        seq_len: tok.seq_len(),
        params: model.params.num_elements(),
        median_step_s: med,
        median_forward_s: median(&col(|r| r.forward_seconds)),
        median_backward_s: median(&col(|r| r.backward_seconds)),
        median_forward_issue_s: median(&col(|r| r.forward_issue_seconds)),
        median_backward_issue_s: median(&col(|r| r.backward_issue_seconds)),
        median_optimizer_s: median(&col(|r| r.optimizer_seconds + r.allreduce_seconds)),
        median_data_wait_s: median(&col(|r| r.data_wait_seconds)),
        param_tensors: model.params.len(),
        tokens_per_s: (o.batch * tok.seq_len()) as f64 / med,
        train_flops_per_step: flops,
        matmul_peak_flops: peak,
        mfu: flops / med / peak,
        device_name: device_name(device),
        kernels: run.kernels,
        datasheet_peak_flops: datasheet,
        mfu_datasheet: datasheet.map(|p| flops / med / p),
        executed_flops_per_step: executed,
        mfu_executed_datasheet: datasheet.map(|p| executed / med / p),
        peak_memory_gib: device_memory_used(device).map(|b| b as f64 / (1u64 << 30) as f64),
        pool_peak_gib,
        pool_stages_gib,
        all_step_s: ts,
    })
}

/// The gradient norm of the world-1 optimizer phase taken apart on one step
/// (device-synchronised between the pieces).
#[derive(Clone, Debug, Default, Serialize)]
pub struct NormProfile {
    /// Gradient parts (parameters, split at bucket ends).
    pub parts: usize,
    /// Gradients that were strided views (each copied as it was taken), and their values.
    pub strided_parts: usize,
    pub strided_values: usize,
    /// The squared norm.
    pub sumsq: f64,
    /// Seconds of each piece: taking the parts out of the store (the
    /// strided copies included), the parts' squared norm (as the switch
    /// says, and on CUDA part by part and multi-tensor), and the floor — as
    /// many values in one tensor.
    pub times_s: Vec<(String, f64)>,
}

fn profile_norm(
    index: &ParamIndex,
    g: &mut candle_core::backprop::GradStore,
    layout: &FlatLayout,
    device: &Device,
) -> candle_core::Result<NormProfile> {
    let mut times_s = vec![];
    let mut timed = |what: &str, f: &mut dyn FnMut() -> candle_core::Result<()>| -> candle_core::Result<()> {
        device.synchronize()?;
        let t = Instant::now();
        f()?;
        device.synchronize()?;
        times_s.push((what.to_string(), t.elapsed().as_secs_f64()));
        Ok(())
    };
    let (mut taken, mut sumsq) = (None, 0.0);
    timed("taking the parts (strided copies included)", &mut || {
        taken = Some(index.take_gradient_parts(g, layout, device)?);
        Ok(())
    })?;
    let taken = taken.expect("timed ran the closure");
    let dense = &taken.parts;
    timed("squared norm of the parts", &mut || {
        sumsq = taken.sumsq()?;
        Ok(())
    })?;
    // the same parts part by part and in one launch
    #[cfg(feature = "cuda")]
    if device.is_cuda() {
        for (on, what) in [(false, "part by part"), (true, "multi-tensor")] {
            nf_model::cuda::multi::force(Some(on));
            let r = timed(&format!("squared norm of the parts, {what}"), &mut || {
                crate::flat::sumsq_parts(dense).map(|_| ())
            });
            nf_model::cuda::multi::force(None);
            r?;
        }
    }
    let whole = Tensor::zeros(
        dense.iter().map(|p| p.elem_count()).sum::<usize>(),
        dense.first().map_or(DType::F32, |p| p.dtype()),
        device,
    )?;
    timed("squared norm of as many values in one tensor", &mut || crate::flat::sumsq(&whole).map(|_| ()))?;
    Ok(NormProfile {
        parts: dense.len(),
        strided_parts: taken.strided.0,
        strided_values: taken.strided.1,
        sumsq,
        times_s,
    })
}

/// One row of the device check.
#[derive(Clone, Debug, Serialize)]
pub struct CheckRow {
    pub what: String,
    pub rel_err: f64,
    pub tol: f64,
    pub ok: bool,
}

/// Loss terms and every parameter's gradient on `device` (in `dtype`)
/// against the CPU f32 path, for the reference case of
/// `nf_model::explicit`; relative errors `‖a − b‖ / ‖b‖`.
pub fn check_device(device: &Device, dtype: DType, tol: f64) -> nf_model::Result<Vec<CheckRow>> {
    let obj = Objective::new(&ObjectiveConfig::default());
    let (cpu_model, batch, draws) = nf_model::explicit::reference_case(1, true, 5)?;
    let cfg = cpu_model.cfg.clone();
    let dev_model = WanModel::init(&cfg, 3, dtype, device)?;
    let dbatch = batch.to_device(device)?;
    let mut ddraws = draws.clone();
    let mv = |d: &mut nf_model::NoiseDraw| -> candle_core::Result<()> {
        d.noise = d.noise.to_device(device)?;
        Ok(())
    };
    mv(&mut ddraws.video)?;
    if let Some(h) = ddraws.history.as_mut() {
        mv(h)?;
    }
    if let Some(a) = ddraws.action.as_mut() {
        mv(a)?;
    }
    for m in ddraws.mcp.iter_mut() {
        mv(m)?;
    }
    let lc = obj.forward_train(&cpu_model, &batch, &draws)?;
    let ld = obj.forward_train(&dev_model, &dbatch, &ddraws)?;
    let (vc, vd) = (lc.values()?, ld.values()?);
    let mut rows = vec![];
    let rel = |a: f64, b: f64| (a - b).abs() / b.abs().max(1e-12);
    rows.push(("loss.video".to_string(), rel(vd.video, vc.video)));
    rows.push(("loss.action".to_string(), rel(vd.action.unwrap_or(0.0), vc.action.unwrap_or(0.0))));
    for (k, (a, b)) in vd.mcp.iter().zip(&vc.mcp).enumerate() {
        rows.push((format!("loss.mcp{}", k + 1), rel(*a, *b)));
    }
    rows.push(("loss.total".to_string(), rel(vd.total, vc.total)));
    let gc = lc.backward()?;
    let gd = ld.backward()?;
    // Pass/fail on the relative error of all gradients together; the worst
    // single tensor is reported too, among tensors whose gradient is not
    // negligible (a key bias has a ~zero true gradient, so its relative error
    // is noise).
    let mut worst = ("".to_string(), 0.0f64);
    let mut missing = vec![];
    let (mut num_all, mut den_all) = (0f64, 0f64);
    let mut per: Vec<(String, f64, f64)> = vec![];
    for ((name, vcpu), (_, vdev)) in cpu_model.params.vars().iter().zip(dev_model.params.vars().iter()) {
        let (Some(a), Some(b)) = (gd.get(vdev.as_tensor()), gc.get(vcpu.as_tensor())) else {
            missing.push(name.clone());
            continue;
        };
        let a = host(a)?;
        let num = (&a - b)?.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
        let den = b.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
        num_all += num;
        den_all += den;
        per.push((name.clone(), num, den));
    }
    let biggest = per.iter().map(|p| p.2).fold(0f64, f64::max);
    for (name, num, den) in &per {
        if *den >= 1e-4 * biggest {
            let e = (num / den).sqrt();
            if e > worst.1 {
                worst = (name.clone(), e);
            }
        }
    }
    rows.push(("grad (all parameters)".to_string(), (num_all / den_all.max(1e-30)).sqrt()));
    let mut out: Vec<CheckRow> =
        rows.into_iter().map(|(what, e)| CheckRow { what, rel_err: e, tol, ok: e <= tol }).collect();
    out.push(step_twice(&obj, &dev_model, &dbatch, &ddraws, vd.total, &gd)?);
    out.push(CheckRow {
        what: format!("grad, worst non-negligible tensor ({}) — informational", worst.0),
        rel_err: worst.1,
        tol,
        ok: true,
    });
    if !missing.is_empty() {
        out.push(CheckRow {
            what: format!("gradients missing on the device: {missing:?}"),
            rel_err: f64::INFINITY,
            tol,
            ok: false,
        });
    }
    out.extend(check_rollouts(&cfg, device, dtype, tol)?);
    Ok(out)
}

/// The same step on the device again (a new graph, the same inputs and
/// draws): its loss and every parameter's gradient against the first
/// run's, bit for bit. With the default kernels (the deterministic flash
/// backward) the largest difference must be 0; with `kernels.atomic_dq` on
/// it is reported, not judged (the atomic dQ may add in another order).
fn step_twice(
    obj: &Objective,
    model: &WanModel,
    batch: &Batch,
    draws: &nf_model::StepDraws,
    total: f64,
    grads: &candle_core::backprop::GradStore,
) -> nf_model::Result<CheckRow> {
    let again = obj.forward_train(model, batch, draws)?;
    let mut diff = (again.values()?.total - total).abs();
    let g2 = again.backward()?;
    for (_, v) in model.params.vars().iter() {
        if let (Some(a), Some(b)) = (grads.get(v.as_tensor()), g2.get(v.as_tensor())) {
            diff = diff.max(max_abs_diff(a, b)?);
        }
    }
    let atomic = nf_model::kernels::current().atomic_dq;
    Ok(CheckRow {
        what: format!(
            "the device step twice: loss and every gradient, max |Δ| (kernels.atomic_dq = {atomic}{})",
            if atomic { ", informational" } else { "" }
        ),
        rel_err: diff,
        tol: 0.0,
        ok: atomic || diff == 0.0,
    })
}

/// `t` as f32 on the host, for comparing a device's result with another.
fn host(t: &Tensor) -> candle_core::Result<Tensor> {
    t.to_dtype(DType::F32)?.to_device(&Device::Cpu)
}

/// Relative L2 error of `a` against `b`.
fn rel_l2(a: &Tensor, b: &Tensor) -> candle_core::Result<f64> {
    let (a, b) = (host(a)?, host(b)?);
    let num = (&a - &b)?.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
    let den = b.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
    Ok((num / den.max(1e-30)).sqrt())
}

/// KV-cached rollouts on the device (the fused blocks, flash attention over
/// `[cache ; chunk]`, the cache in the model's dtype) against the same
/// rollouts on the CPU in f32, whose cached path equals a full recomputation
/// (`model/tests/sample_cache.rs`): standard and parallel mode with CFG, and
/// world-action mode. A rollout chains its Euler steps and commits, so its
/// tolerance is 3× the step's.
fn check_rollouts(
    cfg: &nf_model::ModelConfig,
    device: &Device,
    dtype: DType,
    tol: f64,
) -> nf_model::Result<Vec<CheckRow>> {
    use nf_model::sample::{generate, Conditioning, Mode, SampleConfig};
    let cpu = WanModel::init(cfg, 3, DType::F32, &Device::Cpu)?;
    let dev = WanModel::init(cfg, 3, dtype, device)?;
    let randn = |shape: &[usize], seed: u64| crate::tools::gen_bench::randn(shape, seed, &Device::Cpu);
    let (b, h, w, m) = (2, 8, 8, 2);
    let context = randn(&[b, cfg.latent_channels, 2 * m, h, w], 70)?;
    let text = cfg.has_text().then(|| randn(&[b, cfg.text_len, cfg.text_dim], 71)).transpose()?;
    let actions =
        cfg.has_actions().then(|| randn(&[b, 8 * m, cfg.actions_per_frame, cfg.action_dim], 72)).transpose()?;
    let on = |t: &Option<Tensor>| t.as_ref().map(|t| t.to_device(device)).transpose();
    let mut rows = vec![];
    for (what, mode, given) in [
        ("standard", Mode::Standard, true),
        ("parallel", Mode::Parallel, true),
        ("world-action", Mode::Parallel, false),
    ] {
        let sc = SampleConfig { chunk_size: m, steps: 4, mode, cfg_scale: Some(3.0), ..SampleConfig::default() };
        let acts = if given { actions.clone() } else { None };
        let cc = Conditioning { text: text.clone(), actions: acts.clone() };
        let cd = Conditioning { text: on(&text)?, actions: on(&acts)? };
        let want = generate(&cpu, &sc, &context, &cc, 3)?;
        let got = generate(&dev, &sc, &context.to_device(device)?, &cd, 3)?;
        let mut err = rel_l2(&got.latents, &want.latents)?;
        if let (Some(a), Some(b)) = (&got.actions, &want.actions) {
            err = err.max(rel_l2(a, b)?);
        }
        let rtol = 3.0 * tol;
        rows.push(CheckRow {
            what: format!("cached rollout, {what} mode with CFG, 3 chunks (device vs CPU f32)"),
            rel_err: err,
            tol: rtol,
            ok: err <= rtol,
        });
        if device.is_cuda() {
            // the replayed graph launches the host's kernels on buffers of the same shapes: the same bits
            let host = generate(
                &dev,
                &SampleConfig { cuda_graphs: false, ..sc.clone() },
                &context.to_device(device)?,
                &cd,
                3,
            )?;
            let diff = max_abs_diff(&got.latents, &host.latents)?;
            let replayed = got.counts.replayed;
            let want = got.counts.trajectories * (sc.steps - 1);
            rows.push(CheckRow {
                what: format!(
                    "CUDA-graph rollout = host launches, {what} mode with CFG (max |Δ|; {replayed} of {want} passes replayed{})",
                    got.graph_error.as_ref().map(|e| format!("; not recorded: {e}")).unwrap_or_default()
                ),
                rel_err: diff,
                tol: 0.0,
                ok: diff == 0.0 && replayed == want && host.counts.replayed == 0,
            });
        }
    }
    Ok(rows)
}

/// Largest |a − b| over every element (f32 on the host).
fn max_abs_diff(a: &Tensor, b: &Tensor) -> candle_core::Result<f64> {
    Ok((host(a)? - host(b)?)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()? as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The device check's rows run on any device: on the CPU (f32) against
    /// itself every row holds, the step-twice row included, whose two runs
    /// build their graphs anew (on the CPU a run is bit-identical).
    #[test]
    fn the_device_check_runs_against_itself_on_the_cpu() {
        let rows = check_device(&Device::Cpu, DType::F32, 1e-5).unwrap();
        let twice = rows.iter().find(|r| r.what.starts_with("the device step twice")).expect("a step-twice row");
        assert!(twice.ok && twice.rel_err == 0.0 && twice.what.contains("atomic_dq = false"), "{twice:?}");
        assert!(rows.iter().all(|r| r.ok), "{rows:?}");
    }

    /// `--profile-ops` times the forward by primitive and the backward by op
    /// kind, and leaves both profilers off afterwards; the timed steps are
    /// the trainer's, and their phases fit inside the step.
    #[test]
    fn profiled_step_names_forward_primitives_and_backward_ops() {
        let o = BenchOptions {
            model: ModelConfig::tiny(),
            batch: 1,
            frames: 4,
            height: 4,
            width: 4,
            chunk_size: 2,
            warmup: 0,
            steps: 2,
            dtype: DType::F32,
            profile_ops: true,
            recompute: false,
            recompute_every: 1,
        };
        let r = run_bench(&o, &Device::Cpu).unwrap();
        let names = |p: &[(String, u64, f64)]| p.iter().map(|(n, _, _)| n.clone()).collect::<Vec<_>>();
        assert!(names(&r.forward_profile).contains(&"attention".to_string()), "forward: {:?}", r.forward_profile);
        let mm = r
            .backward_profile
            .iter()
            .find(|(n, _, _)| n == "matmul")
            .unwrap_or_else(|| panic!("backward: {:?}", r.backward_profile));
        assert!(mm.1 > 0 && mm.2 >= 0.0);
        assert!(r.backward_profile.windows(2).all(|w| w[0].2 >= w[1].2), "slowest first");
        assert_eq!(r.all_step_s.len(), 2);
        let phases = r.median_forward_s + r.median_backward_s + r.median_optimizer_s;
        assert!(phases > 0.0 && r.median_forward_s <= r.median_step_s, "{r:?}");
        // issuing is part of its phase, and on the CPU (no queue) nearly all of it
        assert!(r.median_forward_issue_s > 0.5 * r.median_forward_s, "{r:?}");
        assert!(r.median_forward_issue_s <= r.median_forward_s && r.median_backward_issue_s <= r.median_backward_s);
        assert_eq!(r.chunk_size, 2);
        assert_eq!((r.device_name.as_str(), r.datasheet_peak_flops), ("cpu", None));
        assert_eq!(
            r.param_tensors,
            nf_model::WanModel::init(&o.model, 0, DType::F32, &Device::Cpu).unwrap().params.len()
        );
        // the gradient norm taken apart: every parameter tensor (or more, split at buckets), none strided here, a positive norm
        let np = r.norm_profile.as_ref().expect("--profile-ops takes the norm apart");
        assert!(np.parts >= r.param_tensors && np.strided_parts == 0, "{np:?}");
        let t =
            |k: &str| np.times_s.iter().find(|(n, _)| n == k).map(|(_, v)| *v).unwrap_or_else(|| panic!("{k}: {np:?}"));
        assert!(np.sumsq > 0.0 && t("squared norm of the parts") > 0.0);
        // off again: a plain backward records nothing
        let x = candle_core::Var::new(&[1f32, 2.0], &Device::Cpu).unwrap();
        let _ = x.as_tensor().sqr().unwrap().sum_all().unwrap().backward().unwrap();
        assert!(candle_core::backprop::profile::take().is_empty());
    }
}
