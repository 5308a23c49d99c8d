//! CUDA-graph capture of a closure's launches, replayed without the host.
//!
//! A denoising pass over one chunk is ~40 launches a block, ~500 a pass: at
//! a few hundred tokens the GPU finishes each kernel before the host has
//! queued the next, so the pass costs what the launches cost
//! (BENCHMARKS.md, "Generation"). A graph records the launches once
//! (`cuStreamBeginCapture` on candle's stream, thread-local mode), and one
//! `cuGraphLaunch` replays them all.
//!
//! What a captured closure may do, and what [`capture`] ensures:
//! - **No host copies.** Candle's host-to-device uploads (a strided
//!   layout's dims and strides, small constants) are served from its
//!   content-keyed cache while the guard [`capture`] holds is alive; one the
//!   cache has not seen is an error ("CUDA graph capture missing cached host
//!   data"), so the closure must have run once eagerly under the same guard
//!   ([`HtodCache`]) first. A copy to the host is an error too.
//! - **Buffers by address.** The graph reads and writes the addresses it
//!   saw. Inputs and outputs are tensors that outlive the graph (the
//!   caller's static buffers, written in place with `Var::set` between
//!   launches); every tensor the closure makes is allocated by the graph
//!   (stream-ordered allocations become graph memory nodes) and must be
//!   dropped before the closure returns, so that its free is captured too.
//!   The graph is instantiated with auto-free-on-launch, so a leaked
//!   allocation cannot make a relaunch fail.
//! - **Always ends.** The capture ends whatever the closure returns, so an
//!   error leaves the stream usable (the half-recorded graph is discarded).

use candle_core::cuda_backend::cudarc::driver::{sys, CudaGraph};
use candle_core::cuda_backend::{CudaDevice, CudaGraphHtodCacheGuard};
use candle_core::{Result, Tensor};

use super::cuda_device;

/// Candle's content-keyed cache of small host-to-device uploads, on while
/// this lives (nestable): the eager warm-up of a closure runs under it so
/// that [`capture`] finds every upload the closure makes.
pub struct HtodCache(#[allow(dead_code)] CudaGraphHtodCacheGuard);

impl HtodCache {
    pub fn on(dev: &CudaDevice) -> Self {
        Self(dev.enable_cuda_graph_htod_cache())
    }
}

/// An instantiated graph on candle's stream of its device.
pub struct Graph {
    graph: CudaGraph,
}

impl std::fmt::Debug for Graph {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Graph")
    }
}

impl Graph {
    /// Replays the recorded launches (queued; the host does not wait).
    pub fn launch(&self) -> Result<()> {
        self.graph.launch().map_err(|e| candle_core::Error::Msg(format!("cuGraphLaunch: {e:?}")))
    }
}

/// Records every launch `body` makes on `dev`'s stream into a graph
/// (nothing runs), then instantiates it; see the module doc for what
/// `body` may do.
pub fn capture(dev: &CudaDevice, body: impl FnOnce() -> Result<()>) -> Result<Graph> {
    let _cache = HtodCache::on(dev);
    let stream = dev.cuda_stream();
    let wrap = |what: &str, e: candle_core::cuda_backend::cudarc::driver::DriverError| {
        candle_core::Error::Msg(format!("CUDA graph {what}: {e:?}"))
    };
    stream
        .begin_capture(sys::CUstreamCaptureMode::CU_STREAM_CAPTURE_MODE_THREAD_LOCAL)
        .map_err(|e| wrap("begin capture", e))?;
    let recorded = body();
    let ended = stream.end_capture(sys::CUgraphInstantiate_flags::CUDA_GRAPH_INSTANTIATE_FLAG_AUTO_FREE_ON_LAUNCH);
    // cudarc keeps the error of a call it could not return one from (a
    // buffer's free while capturing) and fails the next call with it: a
    // failed recording must not fail the host launches that follow it
    let kept = stream.context().check_err();
    recorded?;
    kept.map_err(|e| wrap("capture", e))?;
    match ended.map_err(|e| wrap("end capture / instantiate", e))? {
        Some(graph) => Ok(Graph { graph }),
        None => candle_core::bail!("CUDA graph capture recorded nothing"),
    }
}

/// [`capture`] on the device of `t`.
pub fn capture_on(t: &Tensor, body: impl FnOnce() -> Result<()>) -> Result<Graph> {
    capture(&cuda_device(t)?, body)
}
