//! The training loop of one rank: `Trainer::new` is the recipe, `train_step`
//! one step.

use std::io::Write;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, AtomicU8, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use candle_core::{DType, Device, Tensor};
use nf_model::flops::SampleTokens;
use nf_model::{LossValues, Objective, WanModel};

use crate::checkpoint;
use crate::collective::Collective;
use crate::config::{ComputeDtype, RunConfig};
use crate::data::{stream_share, RankData};
use crate::flat::ParamIndex;
use crate::metrics::http::MetricsServer;
use crate::metrics::prom::PromMetrics;
use crate::metrics::{Metrics, NoMetrics, StepReport};
use crate::optim::AdamW;
use crate::parallel::{FlatLayout, Parallelism, ShardMode};
use crate::progress::Progress;
use crate::synth::ensure_synthetic;

pub(crate) mod clock;
mod error;
mod full;
mod micro;
mod save;
pub use error::TrainError;
use micro::Micro;
use save::choose_resume;

/// Why the job should stop at the next step boundary.
#[derive(Debug, Default)]
pub struct StopFlag {
    /// 0 = run, 1 = preempted (SIGTERM: checkpoint, then exit), 2 = stopped (coordinator).
    kind: AtomicU8,
    reason: Mutex<String>,
}

impl StopFlag {
    pub fn preempt(&self, reason: &str) {
        self.set(1, reason)
    }
    pub fn stop(&self, reason: &str) {
        self.set(2, reason)
    }
    fn set(&self, k: u8, reason: &str) {
        if self.kind.compare_exchange(0, k, Ordering::SeqCst, Ordering::SeqCst).is_ok() {
            *self.reason.lock().unwrap_or_else(|p| p.into_inner()) = reason.to_string();
        }
    }
    pub fn kind(&self) -> u8 {
        self.kind.load(Ordering::SeqCst)
    }
    pub fn reason(&self) -> String {
        self.reason.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }
}

/// What a rank is given by its launcher.
pub struct WorkerContext {
    pub parallel: Parallelism,
    pub collective: Box<dyn Collective>,
    pub device: Device,
    /// Steps completed, read by the heartbeat thread.
    pub step_counter: Arc<AtomicU64>,
    pub stop: Arc<StopFlag>,
    /// The rendezvous session's reporter (in a launched job): the trainer
    /// tells the coordinator the address its `/metrics` bound.
    pub reporter: Option<crate::rdzv::Reporter>,
}

/// The end of a run.
#[derive(Clone, Debug)]
pub struct RunSummary {
    pub rank: usize,
    pub steps: u64,
    pub last_losses: Option<LossValues>,
    pub last_checkpoint: Option<PathBuf>,
    pub nonfinite_steps: u64,
}

/// See [`Trainer::held_bytes`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct HeldBytes {
    pub params: usize,
    pub optimizer: usize,
}

/// One step's result.
#[derive(Clone, Debug)]
pub enum StepOutcome {
    Trained(Box<StepReport>),
    /// Skipped on every rank: a loss or gradient was not finite.
    SkippedNonFinite,
}

fn unix_now() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0)
}

/// Fault injection for the fault-tolerance tests (docs/fault-tolerance.md);
/// nothing happens unless the variable is set.
/// `NF_FAULT_NONFINITE=<rank>:<attempt>[,<attempt>...]` makes rank `<rank>`'s
/// local loss NaN in those step attempts. Attempts count every step begun
/// since the run started, skipped ones included (`step + skipped steps so
/// far`, restored on resume): without earlier skips attempt n is step n
/// (0-based), `1:3` skips one step, `1:3,4,5` gives three consecutive
/// non-finite steps. The NaN goes through the real detection path, the
/// all-reduced flag ("3. agree on skipping" in `train_step`). A malformed
/// value is a config error (exit 2).
pub const FAULT_NONFINITE: &str = "NF_FAULT_NONFINITE";

fn fault_nonfinite(rank: usize, attempt: u64) -> Result<bool, TrainError> {
    let Ok(spec) = std::env::var(FAULT_NONFINITE) else { return Ok(false) };
    let bad = || TrainError::Config(format!("{FAULT_NONFINITE}={spec:?}: expected <rank>:<attempt>[,<attempt>...]"));
    let (r, list) = spec.split_once(':').ok_or_else(bad)?;
    let r: usize = r.trim().parse().map_err(|_| bad())?;
    let attempts: Vec<u64> = list.split(',').map(|a| a.trim().parse()).collect::<Result<_, _>>().map_err(|_| bad())?;
    Ok(r == rank && attempts.contains(&attempt))
}

pub struct Trainer {
    cfg: RunConfig,
    par: Parallelism,
    coll: Box<dyn Collective>,
    device: Device,
    model: WanModel,
    objective: Objective,
    index: ParamIndex,
    layout: FlatLayout,
    /// The shard units (`shard = "full"`; `layout` is then their layout and
    /// `model` a skeleton of placeholders: [`crate::fsdp`]).
    fsdp: Option<Arc<crate::fsdp::Units>>,
    /// Which buckets each parameter fills (`parallel.overlap`).
    plan: crate::overlap::BucketPlan,
    opt: AdamW,
    /// Full fp32 parameters after the last update (what `model.safetensors`
    /// holds); `None` when sharded and either the parameters themselves are
    /// f32 (then they hold exactly these values, and a full copy would cost
    /// a model's worth of memory per rank) or this rank is not the primary
    /// (the only one that writes `model.safetensors`).
    full_params: Option<Tensor>,
    data: RankData,
    /// The next step's batch, already on the device (fetched and uploaded
    /// while this step's backward ran).
    next: Option<crate::data::Fetched>,
    /// Pinned buffers the batches are uploaded through (CUDA).
    #[cfg(feature = "cuda")]
    uploader: nf_model::cuda::upload::Uploader,
    step: u64,
    samples_seen: u64,
    tokens_seen: u64,
    nonfinite_total: u64,
    nonfinite_run: u64,
    last_losses: Option<LossValues>,
    last_checkpoint: Option<PathBuf>,
    metrics: Arc<dyn Metrics>,
    _metrics_server: Option<MetricsServer>,
    progress: Progress,
    metrics_log: Option<std::fs::File>,
    train_flops_per_sample: f64,
    peak_flops: f64,
    step_counter: Arc<AtomicU64>,
    stop: Arc<StopFlag>,
    /// The last step's optimizer, from its start to its end on the device,
    /// where the step did not wait for it (`update::defers_step_end`): read
    /// once this step's norm has waited for it.
    last_optimizer: Option<[clock::Mark; 2]>,
}

impl Trainer {
    /// The recipe: rendezvous (done by the launcher) → data → model →
    /// parallelize → optimizer → resume.
    pub fn new(cfg: &RunConfig, ctx: WorkerContext) -> Result<Self, TrainError> {
        Self::build(cfg, ctx, None)
    }

    /// A trainer whose every step trains on `batch` (host tensors) instead
    /// of the configured data: `worker bench` runs the trainer's own step
    /// this way. The run cannot checkpoint (there is no data cursor).
    pub fn on_fixed_batch(cfg: &RunConfig, ctx: WorkerContext, batch: nf_model::Batch) -> Result<Self, TrainError> {
        Self::build(cfg, ctx, Some(batch))
    }

    fn build(cfg: &RunConfig, ctx: WorkerContext, fixed: Option<nf_model::Batch>) -> Result<Self, TrainError> {
        let WorkerContext { parallel: par, collective: mut coll, device, step_counter, stop, reporter } = ctx;
        cfg.validate().map_err(|e| TrainError::Config(e.to_string()))?;
        // the launch applied them before opening the device (crate::launch::apply_kernels); a trainer
        // built directly (the bench, tests) gets them here
        nf_model::kernels::configure(&cfg.kernels);
        coll.set_reduce_dtype(cfg.parallel.reduce_dtype).map_err(|e| TrainError::Config(e.to_string()))?;
        // which kernel sources this binary's PTX came from (bench/pack-gpu.sh checks it)
        #[cfg(feature = "cuda")]
        if !device.is_cpu() {
            tracing::info!("{}", nf_model::cuda::KERNELS_DIGEST);
        }
        // a kernel path the step is about to take on every parameter, checked bit
        // for bit against the per-tensor kernels first (a broken build fails here,
        // not as a silently wrong run)
        #[cfg(feature = "cuda")]
        if !device.is_cpu() && nf_model::kernels::current().multi_tensor {
            let t0 = Instant::now();
            let n = crate::tools::kernels_check::multi_tensor_self_check(&device)?;
            tracing::info!(
                "multi-tensor optimizer self-check: {n} rows equal to the per-tensor kernels ({:.0} ms)",
                t0.elapsed().as_secs_f64() * 1e3
            );
        }
        let dtype = match (cfg.job.dtype, device.is_cpu()) {
            (ComputeDtype::F32, _) | (ComputeDtype::Auto, true) => DType::F32,
            (ComputeDtype::Bf16, _) | (ComputeDtype::Auto, false) => DType::BF16,
        };
        let ckpt_root = cfg.checkpoint_dir();

        // Which checkpoint we resume from decides the data cursor and state.
        if par.is_primary() {
            for p in checkpoint::clean_partials(&ckpt_root) {
                tracing::warn!("removed incomplete checkpoint {}", p.display());
            }
        }
        let (resume_dir, resumed) = choose_resume(cfg, &par, coll.as_mut())?;
        if let Some(s) = &resumed {
            if s.config_hash != cfg.resume_hash() {
                return Err(TrainError::Resume(format!(
                    "checkpoint {} was written with another model/objective/data/seed config (hash {} vs {}); \
                     point checkpoint.dir elsewhere or set checkpoint.resume = \"none\"",
                    resume_dir.as_ref().unwrap().display(),
                    &s.config_hash[..12],
                    &cfg.resume_hash()[..12]
                )));
            }
        }

        // Data: this rank's streams (the `[synth]` set is made on first use).
        if fixed.is_none() {
            ensure_synthetic(cfg.synth.as_ref(), &cfg.data.urls, coll.as_mut())?;
        }
        let cursor: Option<nf_dataset::DataCursor> = resumed
            .as_ref()
            .map(|s| serde_json::from_value(s.data_cursor.clone()))
            .transpose()
            .map_err(|e| TrainError::Resume(format!("data cursor: {e}")))?;
        let num_streams = match (&cursor, cfg.data.streams) {
            (Some(c), _) => c.num_streams,
            (None, 0) => par.world * cfg.parallel.accumulate,
            (None, v) => v,
        };
        let share = stream_share(num_streams, par.world, par.rank, cfg.parallel.batch_size, cfg.parallel.accumulate)
            .map_err(TrainError::Config)?;
        let data = match fixed {
            Some(b) => RankData::fixed(b),
            None => RankData::open(&cfg.data, &cfg.model, cfg.job.seed, share, cursor.as_ref())?,
        };

        // Model: the same seeded init on every rank; then the null text
        // embedding and, unless this run resumes (the resume below sets the
        // weights), the pretrained backbone of `[init] from` (crate::init).
        let model = WanModel::init(&cfg.model, cfg.job.seed, dtype, &device).map_err(|e| {
            TrainError::from(e).during(format!(
                "building the model ({} layers of width {} and {} MCP depths, {dtype:?}) on {device:?}",
                cfg.model.layers, cfg.model.dim, cfg.model.mcp.depths
            ))
        })?;
        let model = crate::init::prepare_model(cfg, model, resume_dir.as_deref(), par.is_primary(), coll.as_mut())?;
        let objective = Objective::new(&cfg.objective);

        // Parallelize: the flat parameter space (in reverse execution order:
        // crate::order) in buckets, or in shard units (a block each, the rest
        // between them) with shard = full.
        let index = ParamIndex::new(&model.params);
        let units = (par.shard == ShardMode::Full).then(|| Arc::new(crate::fsdp::Units::new(&index)));
        let layout = match &units {
            Some(u) => u.layout(par.world),
            None => FlatLayout::new(index.numel, cfg.parallel.bucket_elems(), par.world)
                .map_err(|e| TrainError::Config(e.to_string()))?,
        };

        // Optimizer: fp32 master weights and moments, full or this rank's shard.
        // (Built once, after the resume check: a fresh state then a restored
        // one would hold two at once.)
        let mut opt = None;

        // Resume: weights, optimizer state, step, counters.
        let mut step = 0;
        let (mut samples_seen, mut tokens_seen, mut nonfinite_total) = (0, 0, 0);
        if let (Some(dir), Some(s)) = (&resume_dir, &resumed) {
            if s.param_fingerprint != index.fingerprint() {
                return Err(TrainError::Resume(format!(
                    "{}: parameter names/shapes differ from this model",
                    dir.display()
                )));
            }
            let (weights, _) = checkpoint::read_tensors(&dir.join("model.safetensors"))?;
            model.params.assign_all(&weights)?;
            let (m, a, v, t) = checkpoint::load_optimizer(dir, s, &layout, par.shard, par.rank, &index)?;
            opt = Some(AdamW::restore(
                &cfg.optimizer,
                m.to_device(&device)?,
                a.to_device(&device)?,
                v.to_device(&device)?,
                t,
            )?);
            step = s.step;
            samples_seen = s.samples_seen;
            tokens_seen = s.tokens_seen;
            nonfinite_total = s.nonfinite_steps;
            if par.is_primary() {
                tracing::info!("resumed from {} at step {step}", dir.display());
            }
        }
        let opt = match opt {
            Some(o) => o,
            None => match par.shard {
                ShardMode::None => AdamW::from_parts(&cfg.optimizer, index.value_parts(), &device),
                ShardMode::Optimizer => crate::flat::shard_of(&index.values(&device)?, &layout, par.rank)
                    .and_then(|shard| AdamW::new(&cfg.optimizer, shard)),
                ShardMode::Full => crate::fsdp::own_chunks(&index, &layout, par.rank, &device)
                    .and_then(|parts| AdamW::from_parts(&cfg.optimizer, parts, &device)),
            }
            .map_err(|e| {
                TrainError::from(e).during(format!(
                    "allocating the optimizer state (f32 master, first and second moments: {:.2} GiB on this rank)",
                    12.0 * index.numel as f64
                        / (1u64 << 30) as f64
                        / if par.shard == ShardMode::None { 1.0 } else { par.world as f64 }
                ))
            })?,
        };
        // shard = full: the full model goes; what stays is its skeleton (one
        // value a parameter) and this rank's chunks in the optimizer
        let (model, index) = if units.is_some() {
            let mut skeleton = WanModel::skeleton(&cfg.model, dtype, &device)?;
            skeleton.null_text = model.null_text.clone();
            drop((model, index));
            let index = ParamIndex::new(&skeleton.params);
            (skeleton, index)
        } else {
            (model, index)
        };
        // setup's transients (the copies the master came from) go back to the
        // driver; a pool that cannot be trimmed only holds more memory
        if let Err(e) = nf_model::release_setup_memory(&device) {
            tracing::warn!("rank {}: {e}; setup's freed memory stays reserved", par.rank);
        }
        step_counter.store(step, Ordering::SeqCst);
        let full_params = match par.shard {
            ShardMode::None => Some(opt.master.clone()),
            ShardMode::Optimizer if crate::update::keeps_joined_master(&par, &index) => Some(index.values(&device)?),
            ShardMode::Optimizer | ShardMode::Full => None,
        };

        // Metrics and console.
        let backend = coll.backend();
        let dev_name = if device.is_cpu() { "cpu".to_string() } else { format!("cuda:{}", par.local_rank) };
        let port = cfg.metrics.port.for_local_rank(par.local_rank).map_err(TrainError::Config)?;
        let (metrics, server): (Arc<dyn Metrics>, Option<MetricsServer>) = if let Some(port) = port {
            let pm = Arc::new(
                PromMetrics::new(par.rank, cfg.model.mcp.depths, cfg.model.has_actions(), backend, &dev_name)
                    .map_err(|e| TrainError::Config(format!("metrics: {e}")))?,
            );
            let addr = format!("{}:{port}", crate::env::bracket_v6(&cfg.metrics.bind));
            let render = pm.clone();
            let srv = MetricsServer::start(&addr, Arc::new(move || render.render())).map_err(|e| {
                TrainError::Config(format!("metrics endpoint {addr} (metrics.port, metrics.bind): {e}"))
            })?;
            // A stable line, whatever RUST_LOG says (docs/observability.md).
            eprintln!("rank {}: metrics listening on {}", par.rank, srv.addr());
            if let Some(r) = &reporter {
                // Training matters more than its scrape target: a lost report is a warning.
                if let Err(e) = r.metrics_addr(srv.addr()) {
                    tracing::warn!("rank {}: cannot report the metrics address to the coordinator: {e}", par.rank);
                }
            }
            (pm, Some(srv))
        } else {
            (Arc::new(NoMetrics), None)
        };
        let out_dir = cfg.out_dir();
        let metrics_log = if par.is_primary() && cfg.job.metrics_log {
            std::fs::create_dir_all(&out_dir).map_err(|e| TrainError::Config(format!("{}: {e}", out_dir.display())))?;
            Some(
                std::fs::OpenOptions::new()
                    .create(true)
                    .append(true)
                    .open(out_dir.join("metrics.jsonl"))
                    .map_err(|e| TrainError::Config(format!("metrics log: {e}")))?,
            )
        } else {
            None
        };
        let peak_flops = match (cfg.metrics.peak_flops, crate::peak::datasheet_peak_flops(&device, dtype)) {
            (p, _) if p > 0.0 => p,
            (_, Some(p)) => p,
            _ => crate::peak::measure_peak_flops(&device, dtype)?,
        };
        let progress = Progress::new(par.is_primary(), step, cfg.job.steps, cfg.job.log_every);
        if par.is_primary() {
            progress.note(&format!(
                "nf-train: world {} ({backend}), {} main + {} MCP parameters, {} per rank x {} micro-batch(es) x {} ranks = global batch {}, {} streams, device {dev_name} {:?}",
                par.world,
                model.main_param_count(),
                model.mcp_param_count(),
                cfg.parallel.batch_size,
                cfg.parallel.accumulate,
                par.world,
                cfg.parallel.batch_size * cfg.parallel.accumulate * par.world,
                num_streams,
                dtype
            ));
        }
        Ok(Self {
            cfg: cfg.clone(),
            par,
            coll,
            device,
            model,
            objective,
            plan: crate::overlap::BucketPlan::new(&index, &layout),
            index,
            layout,
            fsdp: units,
            opt,
            full_params,
            data,
            next: None,
            #[cfg(feature = "cuda")]
            uploader: Default::default(),
            step,
            samples_seen,
            tokens_seen,
            nonfinite_total,
            nonfinite_run: 0,
            last_losses: None,
            last_checkpoint: resume_dir,
            metrics,
            _metrics_server: server,
            progress,
            metrics_log,
            train_flops_per_sample: 0.0,
            peak_flops,
            step_counter,
            stop,
            last_optimizer: None,
        })
    }

    pub fn step(&self) -> u64 {
        self.step
    }

    /// The next batch from this rank's data, its tensors on the device
    /// (through pinned buffers on CUDA, so the copy is queued without a stall).
    fn fetch_to_device(&mut self) -> Result<crate::data::Fetched, TrainError> {
        let mut f = self.data.fetch()?;
        f.batch = match &self.device {
            #[cfg(feature = "cuda")]
            Device::Cuda(d) => f.batch.map_tensors(|slot, t| self.uploader.upload(slot, t, d))?,
            dev => f.batch.to_device(dev)?,
        };
        Ok(f)
    }

    /// Fetches and uploads the next step's batch now (called once this
    /// step's work is queued on the device, so it overlaps that work).
    pub(super) fn prefetch(&mut self) -> Result<(), TrainError> {
        if self.next.is_none() {
            self.next = Some(self.fetch_to_device()?);
        }
        Ok(())
    }

    pub fn model(&self) -> &WanModel {
        &self.model
    }

    /// The bytes this rank keeps between steps in parameters (the model's
    /// parameter tensors) and optimizer state (master and moments), each
    /// storage counted once ([`crate::flat::storage_bytes`]): with `shard =
    /// "full"` 1/world of the optimizer state and one value a parameter.
    pub fn held_bytes(&self) -> HeldBytes {
        let vars = self.model.params.vars();
        HeldBytes {
            params: crate::flat::storage_bytes(vars.iter().map(|(_, v)| v.as_tensor())),
            optimizer: crate::flat::storage_bytes([&self.opt.master, &self.opt.m, &self.opt.v]),
        }
    }

    /// The FLOP/s MFU is reported against: `metrics.peak_flops`, or the
    /// matmul rate measured at start-up.
    pub fn peak_flops(&self) -> f64 {
        self.peak_flops
    }

    /// One training step (see the module docs of `optim` and `parallel`).
    pub fn train_step(&mut self) -> Result<(StepOutcome, bool), TrainError> {
        let t0 = Instant::now();
        let (rank, world) = (self.par.rank, self.par.world);

        // 1. this rank's batch (`accumulate` micro-batches, stream-major),
        // on the device: fetched and uploaded during the last step's
        // backward, or now (the first step)
        let mut fetched = match self.next.take() {
            Some(f) => f,
            None => self.fetch_to_device()?,
        };
        self.data.consume(&mut fetched);
        let t_data = t0.elapsed().as_secs_f64() + fetched.loader_wait.as_secs_f64();
        let full = fetched.batch;

        // 2. forward and backward of each micro-batch, gradients summed
        let k = self.cfg.parallel.accumulate;
        let Micro { gradients, mut local, local_sumsq, draws, dims, t_fwd, t_bwd, t_fwd_issue, t_bwd_issue, comm } =
            self.forward_backward(&full)?;
        let tokens_per_sample =
            SampleTokens::new(&self.model.cfg, dims.frames, dims.height, dims.width).seq_len() as u64;

        // 3. agree on skipping / stopping, and average the loss values (one small reduction)
        let t3 = Instant::now();
        if fault_nonfinite(rank, self.step + self.nonfinite_total)? {
            local.total = f64::NAN;
        }
        let bad = !(local.total.is_finite() && local_sumsq.is_finite());
        let mut v = vec![
            bad as u8 as f64,
            (self.stop.kind() > 0) as u8 as f64,
            local.video,
            local.action.unwrap_or(0.0),
            local.total,
        ];
        v.extend(&local.mcp);
        let agg = self.coll.all_reduce_f64(&v)?;
        let stop = agg[1] > 0.0;
        if agg[0] > 0.0 {
            self.nonfinite_total += 1;
            self.nonfinite_run += 1;
            self.metrics.nonfinite_step();
            tracing::warn!(
                "step {}: non-finite loss or gradient on {} rank(s) (this rank: loss {}, grad sumsq {}); skipped on every rank",
                self.step,
                agg[0],
                local.total,
                local_sumsq
            );
            if self.nonfinite_run >= self.cfg.job.max_nonfinite_steps {
                return Err(TrainError::NonFinite {
                    count: self.nonfinite_run,
                    step: self.step,
                    limit: self.cfg.job.max_nonfinite_steps,
                });
            }
            return Ok((StepOutcome::SkippedNonFinite, stop));
        }
        self.nonfinite_run = 0;
        let wf = world as f64;
        let losses = LossValues {
            video: agg[2] / wf,
            action: local.action.map(|_| agg[3] / wf),
            total: agg[4] / wf,
            mcp: agg[5..].iter().map(|x| x / wf).collect(),
            mcp_active: local.mcp_active.clone(),
        };

        // 4–5. gradients exchanged, clipped, AdamW, parameters back into the model
        let lr = self.cfg.optimizer.lr_at(self.step);
        let agree_s = t3.elapsed().as_secs_f64();
        let mut ctx = crate::update::UpdateCtx {
            coll: &mut *self.coll,
            par: &self.par,
            layout: &self.layout,
            index: &self.index,
        };
        // the last step's optimizer ran before this step's norm was read
        let last_opt_s = self.last_optimizer.take().map(|[a, b]| a.seconds_to(&b));
        let o0 = clock::Mark::now(&self.device);
        let up = crate::update::apply(&mut ctx, &mut self.opt, gradients, self.cfg.optimizer.grad_clip, lr)
            .map_err(|e| e.during(format!("step {}, gradient exchange and optimizer", self.step + 1)))?;
        nf_model::memtrace(&self.device, "after the optimizer");
        self.full_params = up.full_params;
        // communication: the collectives' time (the overlapped ones ran
        // during the backward), and what the step waited for it
        let comm = comm.unwrap_or_default();
        let grad_norm = up.grad_norm;
        let t_opt = if crate::update::defers_step_end(&self.par) && !self.device.is_cpu() {
            self.last_optimizer = Some([o0, clock::Mark::now(&self.device)]);
            last_opt_s.unwrap_or(up.opt_s)
        } else {
            up.opt_s
        };
        let t_comm = agree_s + up.comm_s + comm.busy_s;
        let t_comm_wait = agree_s + up.comm_s + comm.wait_s;

        // 6. bookkeeping
        self.step += 1;
        self.step_counter.store(self.step, Ordering::SeqCst);
        let global_samples = (dims.batch * k * world) as u64;
        self.samples_seen += global_samples;
        self.tokens_seen += global_samples * tokens_per_sample;
        let step_seconds = t0.elapsed().as_secs_f64();
        let mfu = (self.peak_flops > 0.0)
            .then(|| self.train_flops_per_sample * (dims.batch * k) as f64 / step_seconds / self.peak_flops);
        let report = StepReport {
            step: self.step,
            losses: Some(losses.clone()),
            samples: global_samples,
            tokens: global_samples * tokens_per_sample,
            step_seconds,
            data_wait_seconds: t_data,
            forward_seconds: t_fwd,
            backward_seconds: t_bwd,
            forward_issue_seconds: t_fwd_issue,
            backward_issue_seconds: t_bwd_issue,
            allreduce_seconds: t_comm,
            comm_wait_seconds: t_comm_wait,
            optimizer_seconds: t_opt,
            grad_norm,
            learning_rate: lr,
            mfu,
            chunk_size: draws.chunk_size,
        };
        self.metrics.step(&report);
        self.metrics.data_skipped(&self.data.skipped_rows());
        self.progress.update(self.step, &losses, report.tokens as f64 / step_seconds, draws.chunk_size);
        if let Some(f) = &mut self.metrics_log {
            let line = serde_json::json!({
                "step": self.step, "losses": losses, "lr": lr, "grad_norm": grad_norm,
                "chunk_size": draws.chunk_size, "window": draws.window, "samples": self.samples_seen,
                "tokens": self.tokens_seen, "step_seconds": step_seconds, "data_wait_seconds": t_data,
                "forward_seconds": t_fwd, "backward_seconds": t_bwd, "allreduce_seconds": t_comm,
                "forward_issue_seconds": t_fwd_issue, "backward_issue_seconds": t_bwd_issue,
                "comm_wait_seconds": t_comm_wait, "overlapped_buckets": comm.early,
                "optimizer_seconds": t_opt, "mfu": mfu, "unix": unix_now(),
                "rss_bytes": proc_status_bytes("VmRSS:"), "peak_rss_bytes": proc_status_bytes("VmHWM:"),
            });
            let _ = writeln!(f, "{line}");
        }
        self.last_losses = Some(losses);
        Ok((StepOutcome::Trained(Box::new(report)), stop))
    }

    /// Trains to `job.steps`, checkpointing every `checkpoint.every` steps.
    pub fn run(mut self) -> Result<RunSummary, TrainError> {
        let every = self.cfg.checkpoint.every;
        let mut last_saved = self.step;
        while self.step < self.cfg.job.steps {
            let (_, stop) = self.train_step()?;
            if every > 0 && self.step.is_multiple_of(every) && self.step != last_saved {
                self.save_checkpoint()?;
                last_saved = self.step;
            }
            if stop {
                let kind = self.coll.all_reduce_f64(&[(self.stop.kind() == 1) as u8 as f64])?[0];
                let reason = self.stop.reason();
                if kind > 0.0 {
                    if self.step != last_saved {
                        self.save_checkpoint()?;
                    }
                    self.progress.finish();
                    return Err(TrainError::Preempted { step: self.step, reason });
                }
                return Err(TrainError::Stopped { step: self.step, reason });
            }
        }
        if self.cfg.checkpoint.save_final && self.step != last_saved {
            self.save_checkpoint()?;
        }
        self.progress.finish();
        Ok(RunSummary {
            rank: self.par.rank,
            steps: self.step,
            last_losses: self.last_losses.clone(),
            last_checkpoint: self.last_checkpoint.clone(),
            nonfinite_steps: self.nonfinite_total,
        })
    }
}

/// A `kB` field of `/proc/self/status` (`VmRSS:` resident now, `VmHWM:` the
/// peak) in bytes; `None` where there is no procfs.
fn proc_status_bytes(field: &str) -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with(field))?;
    line[field.len()..].trim().trim_end_matches("kB").trim().parse::<u64>().ok().map(|kb| kb * 1024)
}
