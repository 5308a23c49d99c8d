//! `coordinator launch --cpu --world-size N`: the whole job in this
//! process, ranks as threads with CPU tensors and in-memory collectives
//! (`nf_worker::launch::run_threads`). SIGTERM/SIGINT make every rank stop
//! at the next step boundary and checkpoint; the exit code is the root
//! cause's (`nf_worker::exit::Exit`), 0 when every rank finished.

use std::sync::Arc;

use nf_worker::{RunConfig, StopFlag};

/// Runs `cfg` with `world` rank threads; returns the process exit code.
pub async fn run(cfg: RunConfig, world: usize) -> i32 {
    let stop = Arc::new(StopFlag::default());
    spawn_preempt_on_signal(stop.clone());
    tracing::info!("running {world} ranks as threads of this process (CPU)");
    match tokio::task::spawn_blocking(move || nf_worker::launch::run_threads(&cfg, world, stop)).await {
        Ok(Ok(summaries)) => {
            let steps = summaries.first().map_or(0, |s| s.steps);
            tracing::info!("all {world} ranks finished ({steps} steps)");
            0
        }
        Ok(Err(e)) => {
            tracing::error!("job failed: {e}");
            e.exit().code()
        }
        Err(e) => {
            tracing::error!("the rank threads' supervisor panicked: {e}");
            nf_worker::exit::Exit::Failure.code()
        }
    }
}

/// SIGTERM / SIGINT → `stop.preempt`: a run checkpoints at its next step
/// boundary and stops (`launch --cpu`'s rank threads, `coordinator study`).
/// Needs a tokio runtime.
pub fn spawn_preempt_on_signal(stop: Arc<StopFlag>) {
    use tokio::signal::unix::{signal, SignalKind};
    for (kind, name) in [(SignalKind::terminate(), "SIGTERM"), (SignalKind::interrupt(), "SIGINT")] {
        let stop = stop.clone();
        if let Ok(mut s) = signal(kind) {
            tokio::spawn(async move {
                if s.recv().await.is_some() {
                    tracing::warn!("received {name}: every rank checkpoints at the next step boundary and stops");
                    stop.preempt(&format!("coordinator received {name}"));
                }
            });
        }
    }
}
