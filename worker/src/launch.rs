//! Launching ranks: the whole job in one process with ranks as threads
//! (`coordinator launch --cpu --world-size N`), and single-rank runs.

use std::sync::atomic::AtomicU64;
use std::sync::Arc;
use std::time::Duration;

use candle_core::Device;

use crate::collective::threads::ThreadGroup;
use crate::collective::Solo;
use crate::config::{DeviceKind, RunConfig};
use crate::parallel::Parallelism;
use crate::trainer::{RunSummary, StopFlag, TrainError, Trainer, WorkerContext};

/// Stack size of rank threads: candle's backward walks the graph
/// recursively, and a deep MCP chain makes a deep graph.
pub const RANK_STACK_BYTES: usize = 256 * 1024 * 1024;

/// The compute device of local rank `local_rank` under `kind`.
pub fn device_for(kind: DeviceKind, local_rank: usize) -> Result<Device, TrainError> {
    match kind {
        DeviceKind::Cpu => Ok(Device::Cpu),
        DeviceKind::Cuda => Device::new_cuda(local_rank).map_err(|e| TrainError::Config(format!("CUDA device {local_rank}: {e}"))),
        DeviceKind::Auto => Ok(if candle_core::utils::cuda_is_available() {
            Device::new_cuda(local_rank).map_err(|e| TrainError::Config(format!("CUDA device {local_rank}: {e}")))?
        } else {
            Device::Cpu
        }),
    }
}

/// Runs the job with `world` ranks as threads of this process (CPU tensors,
/// in-process collectives). `stop` is shared by every rank (SIGTERM sets it).
/// Returns each rank's summary, or the root-cause error: the first failure
/// that is not another rank's abort.
pub fn run_threads(cfg: &RunConfig, world: usize, stop: Arc<StopFlag>) -> Result<Vec<RunSummary>, TrainError> {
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
                    let parallel = Parallelism::new(rank, world, rank, cfg.parallel.shard).map_err(|e| TrainError::Config(e.to_string()))?;
                    let ctx = WorkerContext {
                        parallel,
                        collective: Box::new(member),
                        device: Device::Cpu,
                        step_counter: Arc::new(AtomicU64::new(0)),
                        stop,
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
    let results: Vec<Result<RunSummary, TrainError>> =
        handles.into_iter().map(|h| h.join().unwrap_or_else(|_| Err(TrainError::Config("a rank thread panicked".into())))).collect();
    let is_abort = |e: &TrainError| matches!(e, TrainError::Collective(crate::collective::CollectiveError::Aborted { .. }));
    if let Some(e) = results.iter().filter_map(|r| r.as_ref().err()).find(|e| !is_abort(e)) {
        return Err(clone_err(e));
    }
    results.into_iter().collect()
}

/// A standalone single-rank run on the configured device.
pub fn run_single(cfg: &RunConfig, stop: Arc<StopFlag>) -> Result<RunSummary, TrainError> {
    let ctx = WorkerContext {
        parallel: Parallelism::new(0, 1, 0, cfg.parallel.shard).map_err(|e| TrainError::Config(e.to_string()))?,
        collective: Box::new(Solo),
        device: device_for(cfg.job.device, 0)?,
        step_counter: Arc::new(AtomicU64::new(0)),
        stop,
    };
    Trainer::new(cfg, ctx)?.run()
}

/// Errors are not Clone (they wrap I/O and tensor errors); the root cause
/// is re-created with its message and exit class.
fn clone_err(e: &TrainError) -> TrainError {
    match e {
        TrainError::Config(m) => TrainError::Config(m.clone()),
        TrainError::Data(m) => TrainError::Data(m.clone()),
        TrainError::NonFinite { count, step, limit } => TrainError::NonFinite { count: *count, step: *step, limit: *limit },
        TrainError::Preempted { step, reason } => TrainError::Preempted { step: *step, reason: reason.clone() },
        TrainError::Stopped { step, reason } => TrainError::Stopped { step: *step, reason: reason.clone() },
        TrainError::Resume(m) => TrainError::Resume(m.clone()),
        TrainError::Collective(c) => TrainError::Collective(crate::collective::CollectiveError::Bootstrap(c.to_string())),
        other => TrainError::Config(other.to_string()),
    }
}
