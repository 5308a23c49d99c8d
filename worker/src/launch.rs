//! Launching ranks: the whole job in one process with ranks as threads
//! (`coordinator launch --cpu --world-size N`), and single-rank runs.
//! Each takes the out_dir lock first (`crate::outdir_lock`): the process
//! for threads and standalone runs, rank 0 for a multi-process job unless
//! its launcher holds it.

use std::sync::atomic::AtomicU64;
use std::sync::Arc;
use std::time::Duration;

use candle_core::Device;

use crate::collective::tcp::{TcpCollective, TcpRoot};
use crate::collective::threads::ThreadGroup;
use crate::collective::{Collective, CollectiveError, Solo};
use crate::config::{Backend, DeviceKind, RunConfig};
use crate::env::LaunchEnv;
use crate::outdir_lock;
use crate::parallel::Parallelism;
use crate::rdzv::Session;
use crate::trainer::{RunSummary, StopFlag, TrainError, Trainer, WorkerContext};

/// Stack size of rank threads: candle's backward walks the graph
/// recursively, and a deep MCP chain makes a deep graph.
pub const RANK_STACK_BYTES: usize = 256 * 1024 * 1024;

/// Applies the run's `[kernels]` switches to this process, before its
/// device is opened (the memory pool's setting is taken then).
pub fn apply_kernels(cfg: &RunConfig) {
    nf_model::kernels::configure(&cfg.kernels);
}

/// The compute device of local rank `local_rank` under `kind`.
pub fn device_for(kind: DeviceKind, local_rank: usize) -> Result<Device, TrainError> {
    match kind {
        DeviceKind::Cpu => Ok(Device::Cpu),
        DeviceKind::Cuda => {
            nf_model::cuda_device(local_rank).map_err(|e| TrainError::Config(format!("CUDA device {local_rank}: {e}")))
        }
        DeviceKind::Auto => Ok(if candle_core::utils::cuda_is_available() {
            nf_model::cuda_device(local_rank)
                .map_err(|e| TrainError::Config(format!("CUDA device {local_rank}: {e}")))?
        } else {
            Device::Cpu
        }),
    }
}

/// Gives each of `ranks` rank threads its share of the cores for candle's
/// CPU kernels (which size their pools from `RAYON_NUM_THREADS`), unless
/// the user chose: with every rank asking for all cores, small tensors spend
/// more time in thread hand-offs than in arithmetic (measured on the tiny
/// preset on 2 cores: bench/results/LOG.md).
pub fn share_cpu_threads(ranks: usize) {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
        std::env::set_var("RAYON_NUM_THREADS", (cores / ranks.max(1)).max(1).to_string());
    }
}

/// Runs the job with `world` ranks as threads of this process (CPU tensors,
/// in-process collectives). `stop` is shared by every rank (SIGTERM sets it).
/// Returns each rank's summary, or the root-cause error: the first failure
/// that is not another rank's abort.
pub fn run_threads(cfg: &RunConfig, world: usize, stop: Arc<StopFlag>) -> Result<Vec<RunSummary>, TrainError> {
    let _lock = outdir_lock::acquire(&cfg.out_dir(), &outdir_lock::Holder::this_process(None, false))?;
    share_cpu_threads(world);
    apply_kernels(cfg);
    let group = ThreadGroup::new(world, Duration::from_millis(cfg.parallel.collective_timeout_ms));
    let mut handles = Vec::with_capacity(world);
    for rank in 0..world {
        let cfg = cfg.clone();
        let member = group.member(rank);
        let group = group.clone();
        let stop = stop.clone();
        let h = std::thread::Builder::new()
            .name(format!("rank-{rank}"))
            .stack_size(RANK_STACK_BYTES)
            .spawn(move || {
                let result = (|| {
                    let parallel = Parallelism::new(rank, world, rank, cfg.parallel.shard)
                        .map_err(|e| TrainError::Config(e.to_string()))?;
                    let ctx = WorkerContext {
                        parallel,
                        collective: Box::new(member),
                        device: Device::Cpu,
                        step_counter: Arc::new(AtomicU64::new(0)),
                        stop,
                        reporter: None,
                    };
                    Trainer::new(&cfg, ctx)?.run()
                })();
                if let Err(e) = &result {
                    group.abort(&format!("rank {rank} failed: {e}"));
                }
                result
            })
            .map_err(|e| TrainError::Config(format!("spawning rank {rank}: {e}")))?;
        handles.push(h);
    }
    let results: Vec<Result<RunSummary, TrainError>> = handles
        .into_iter()
        .map(|h| h.join().unwrap_or_else(|_| Err(TrainError::Config("a rank thread panicked".into()))))
        .collect();
    let is_abort =
        |e: &TrainError| matches!(e, TrainError::Collective(crate::collective::CollectiveError::Aborted { .. }));
    if let Some(e) = results.iter().filter_map(|r| r.as_ref().err()).find(|e| !is_abort(e)) {
        return Err(clone_err(e));
    }
    results.into_iter().collect()
}

/// A standalone single-rank run on the configured device.
pub fn run_single(cfg: &RunConfig, stop: Arc<StopFlag>) -> Result<RunSummary, TrainError> {
    let _lock = outdir_lock::acquire(&cfg.out_dir(), &outdir_lock::Holder::this_process(None, false))?;
    let ctx = WorkerContext {
        parallel: Parallelism::new(0, 1, 0, cfg.parallel.shard).map_err(|e| TrainError::Config(e.to_string()))?,
        collective: Box::new(Solo),
        device: {
            apply_kernels(cfg);
            device_for(cfg.job.device, 0)?
        },
        step_counter: Arc::new(AtomicU64::new(0)),
        stop,
        reporter: None,
    };
    Trainer::new(cfg, ctx)?.run()
}

/// The address rank 0's TCP collective binds and advertises: loopback when
/// the rendezvous is on loopback (local launches), else all interfaces and
/// `parallel.collective_host` or this host's name.
fn tcp_root_addr(env: &LaunchEnv, host: Option<&str>) -> (String, String) {
    let loopback = env
        .rdzv_endpoint
        .as_deref()
        .is_some_and(|e| e.starts_with("127.") || e.starts_with("localhost") || e.starts_with("[::1]"));
    if loopback {
        ("127.0.0.1:0".into(), "127.0.0.1".into())
    } else {
        let host = host.map(str::to_string).unwrap_or_else(|| env.host.clone());
        ("0.0.0.0:0".into(), host)
    }
}

/// Builds this rank's collective from the rendezvous: rank 0 publishes its
/// bootstrap (TCP address or NCCL id), every rank receives it with `Start`.
/// `started` runs right after `Start` arrives (the coordinator's heartbeat
/// clock starts then), before the collective connects.
fn job_collective(
    run: &RunConfig,
    env: &LaunchEnv,
    session: &Session,
    device: &Device,
    started: &mut dyn FnMut() -> Result<(), TrainError>,
) -> Result<Box<dyn Collective>, TrainError> {
    let timeout = Duration::from_millis(run.parallel.collective_timeout_ms);
    let (rank, world) = (session.rank(), session.world());
    let token = env.job_token.clone().unwrap_or_default();
    let backend = match run.parallel.backend {
        Backend::Auto if device.is_cuda() => Backend::Nccl,
        Backend::Auto | Backend::Threads => Backend::Tcp,
        b => b,
    };
    let boot_err = |e: crate::rdzv::RdzvError| TrainError::Collective(CollectiveError::Bootstrap(e.to_string()));
    match backend {
        Backend::Tcp => {
            let root = if rank == 0 {
                let (bind, host) = tcp_root_addr(env, run.parallel.collective_host.as_deref());
                let root = TcpRoot::bind(&bind)
                    .map_err(|e| TrainError::Collective(CollectiveError::Bootstrap(format!("binding {bind}: {e}"))))?;
                let port = root
                    .local_addr()
                    .map_err(|e| TrainError::Collective(CollectiveError::Bootstrap(e.to_string())))?
                    .port();
                session.send_bootstrap(format!("{host}:{port}").as_bytes()).map_err(boot_err)?;
                Some(root)
            } else {
                None
            };
            let boot = session.wait_start(timeout).map_err(boot_err)?;
            started()?;
            let addr = String::from_utf8(boot)
                .map_err(|_| TrainError::Collective(CollectiveError::Bootstrap("bootstrap is not UTF-8".into())))?;
            let c = match root {
                Some(root) => TcpCollective::accept(root, world, &token, timeout)?,
                None => TcpCollective::connect(&addr, rank, world, &token, timeout)?,
            };
            Ok(Box::new(c))
        }
        Backend::Nccl => crate::collective::nccl_collective(session, device, timeout, started),
        Backend::Threads | Backend::Auto => unreachable!("resolved above"),
    }
}

/// One rank of a multi-process job (after `Session::join`).
pub fn run_in_job(
    run: &RunConfig,
    env: &LaunchEnv,
    session: &Session,
    stop: Arc<StopFlag>,
) -> Result<RunSummary, TrainError> {
    let _lock = match session.rank() {
        0 => outdir_lock::acquire_in_job(
            &run.out_dir(),
            env.job_token.as_deref().unwrap_or_default(),
            outdir_lock::SAME_JOB_WAIT,
        )?,
        _ => None,
    };
    apply_kernels(run);
    let device = device_for(run.job.device, env.local_rank)?;
    if device.is_cpu() {
        // the ranks of this host share its cores, as rank threads do (else
        // each process sizes its pool to every core: 2.4x slower steps, tiny, 2 cores)
        share_cpu_threads(env.local_world);
    }
    let step_counter = Arc::new(AtomicU64::new(0));
    let mut heartbeats = None;
    let mut start_heartbeats = || -> Result<(), TrainError> {
        let s2 = stop.clone();
        heartbeats = Some(
            session
                .heartbeats_with(
                    step_counter.clone(),
                    Duration::from_millis(run.parallel.heartbeat_interval_ms),
                    move |why| s2.stop(why),
                )
                .map_err(|e| TrainError::Collective(CollectiveError::Bootstrap(e.to_string())))?,
        );
        Ok(())
    };
    let collective = job_collective(run, env, session, &device, &mut start_heartbeats)?;
    let _heartbeats = heartbeats;
    let parallel = Parallelism::new(session.rank(), session.world(), env.local_rank, run.parallel.shard)
        .map_err(|e| TrainError::Config(e.to_string()))?;
    let ctx = WorkerContext { parallel, collective, device, step_counter, stop, reporter: Some(session.reporter()) };
    Trainer::new(run, ctx)?.run()
}

/// Errors are not Clone (they wrap I/O and tensor errors); the root cause
/// is re-created with its message and exit class.
fn clone_err(e: &TrainError) -> TrainError {
    match e {
        TrainError::Config(m) => TrainError::Config(m.clone()),
        TrainError::Data(m) => TrainError::Data(m.clone()),
        TrainError::NonFinite { count, step, limit } => {
            TrainError::NonFinite { count: *count, step: *step, limit: *limit }
        }
        TrainError::Preempted { step, reason } => TrainError::Preempted { step: *step, reason: reason.clone() },
        TrainError::Stopped { step, reason } => TrainError::Stopped { step: *step, reason: reason.clone() },
        TrainError::Resume(m) => TrainError::Resume(m.clone()),
        TrainError::Collective(c) => {
            TrainError::Collective(crate::collective::CollectiveError::Bootstrap(c.to_string()))
        }
        TrainError::Checkpoint(c) => TrainError::Checkpoint(c.duplicate()),
        TrainError::OutDirLocked(l) => TrainError::OutDirLocked(l.clone()),
        other => TrainError::Config(other.to_string()),
    }
}
