//! A denoising trajectory whose passes replay a CUDA graph
//! ([`crate::cuda::graph`]; `SampleConfig::cuda_graphs`, a CUDA model).
//!
//! Within one trajectory every pass has the same shapes and reads the same
//! cache, RoPE table and mask; only the noisy latents and the time
//! conditioning change. So the first step runs eagerly (under candle's
//! upload cache, which also loads every kernel and fills every lazily made
//! device tensor of the trajectory), then the same pass is recorded once
//! over static buffers — the latents `x` (and the next chunk's `x_next` in
//! parallel mode), the time conditioning `temb (1, D)` and `proj (1, 6, D)`
//! in, the guided velocities out — and each later step writes its inputs
//! into those buffers (device copies) and launches the graph. The time
//! conditioning and the Euler update stay outside, launched from the host:
//! a handful of launches a step against a pass's ~500.
//!
//! The recorded pass launches the eager pass's kernels on buffers of the
//! same shapes and layouts, so a replayed rollout is the eager one bit for
//! bit (`worker check-device` checks it on a GPU). If the graph cannot be
//! recorded, the error is kept (`Generated::graph_error`) and the rollout
//! goes on from the host; the results are the same.

use candle_core::{Tensor, Var};

use super::Rollout;
use crate::error::Result;
use crate::layers::TimeCond;

/// A trajectory's recorded pass and its static buffers.
pub(super) struct Replay {
    #[cfg(feature = "cuda")]
    graph: crate::cuda::graph::Graph,
    x: Var,
    x_next: Option<Var>,
    temb: Var,
    proj: Var,
    v: Var,
    v_next: Option<Var>,
}

impl std::fmt::Debug for Replay {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Replay")
    }
}

/// A zeroed variable shaped (and typed, and placed) like `t`, to be written in place.
#[cfg(feature = "cuda")]
fn like(t: &Tensor) -> candle_core::Result<Var> {
    Var::zeros(t.shape(), t.dtype(), t.device())
}

/// Writes `src` into the buffer `dst` (a device copy, queued).
fn put(dst: &Var, src: &Tensor) -> candle_core::Result<()> {
    dst.set(src)
}

/// The buffer as an input: the same storage, no autograd.
fn view(v: &Var) -> Tensor {
    v.as_tensor().detach()
}

impl Rollout<'_> {
    /// Whether this rollout's trajectories replay CUDA graphs: asked for,
    /// on a CUDA model, and not switched off for the process by
    /// `NF_NO_CUDA_GRAPHS` (set to anything; for runs that call the sampler
    /// in-process, as `coordinator study` does). Once a recording has
    /// failed (`graph_error`), `denoise` runs every later pass from the host.
    pub(super) fn graphs_wanted(&self) -> bool {
        cfg!(feature = "cuda")
            && self.cfg.cuda_graphs
            && std::env::var_os("NF_NO_CUDA_GRAPHS").is_none()
            // the op profiler synchronises the device around each primitive: no capture can hold that
            && !crate::ops::profile::enabled()
            && self.model.device().is_cuda()
            && self.cfg.steps >= 3
    }

    /// One denoising pass of a trajectory that replays graphs: the first
    /// (`replay` None) runs eagerly and records the graph into `replay`;
    /// the later ones launch it. Returns the guided velocities, as
    /// [`Self::velocity`] does; the replayed ones are views of the output
    /// buffers, valid until the next launch.
    pub(super) fn replayed_velocity(
        &mut self,
        replay: &mut Option<Replay>,
        x: &Tensor,
        x_next: Option<&Tensor>,
        sigma: f64,
    ) -> Result<(Tensor, Option<Tensor>)> {
        let two = self.check_pass(x, x_next)?;
        let tc = self.time_condition(sigma)?;
        let out = match replay {
            Some(r) => {
                put(&r.x, x)?;
                if let (Some(b), Some(xn)) = (&r.x_next, x_next) {
                    put(b, xn)?;
                }
                put(&r.temb, &tc.temb)?;
                put(&r.proj, &tc.proj)?;
                r.launch()?;
                self.counts.replayed += 1;
                (view(&r.v), r.v_next.as_ref().map(view))
            }
            None => {
                let out = self.warm_pass(x, x_next, &tc, two)?;
                match self.record(x, x_next, &tc, &out, two) {
                    Ok(r) => *replay = Some(r),
                    Err(e) => self.graph_error = Some(format!("{e}")),
                }
                out
            }
        };
        self.counts.main_denoise += 1;
        self.counts.mcp_denoise += out.1.is_some() as usize;
        Ok(out)
    }

    /// The eager first pass, under the upload cache the recording needs.
    fn warm_pass(
        &mut self,
        x: &Tensor,
        x_next: Option<&Tensor>,
        tc: &TimeCond,
        two: bool,
    ) -> Result<(Tensor, Option<Tensor>)> {
        #[cfg(feature = "cuda")]
        let _cache = match self.model.device() {
            candle_core::Device::Cuda(d) => Some(crate::cuda::graph::HtodCache::on(d)),
            _ => None,
        };
        self.pass(x, x_next, tc, two)
    }

    /// Records the pass over static buffers shaped like this one's inputs
    /// and outputs `out`.
    #[cfg(feature = "cuda")]
    fn record(
        &mut self,
        x: &Tensor,
        x_next: Option<&Tensor>,
        tc: &TimeCond,
        out: &(Tensor, Option<Tensor>),
        two: bool,
    ) -> Result<Replay> {
        let bufs = (like(x)?, x_next.map(like).transpose()?, like(&tc.temb)?, like(&tc.proj)?);
        let outs = (like(&out.0)?, out.1.as_ref().map(like).transpose()?);
        let graph = crate::cuda::graph::capture_on(x, || {
            let tc = TimeCond { temb: view(&bufs.2), proj: view(&bufs.3) };
            let xn = bufs.1.as_ref().map(view);
            let (v, vn) = self.pass(&view(&bufs.0), xn.as_ref(), &tc, two).map_err(candle_core::Error::wrap)?;
            put(&outs.0, &v)?;
            if let (Some(b), Some(vn)) = (&outs.1, &vn) {
                put(b, vn)?;
            }
            Ok(())
        })?;
        Ok(Replay { graph, x: bufs.0, x_next: bufs.1, temb: bufs.2, proj: bufs.3, v: outs.0, v_next: outs.1 })
    }

    #[cfg(not(feature = "cuda"))]
    fn record(
        &mut self,
        _x: &Tensor,
        _x_next: Option<&Tensor>,
        _tc: &TimeCond,
        _out: &(Tensor, Option<Tensor>),
        _two: bool,
    ) -> Result<Replay> {
        Err(crate::error::ModelError::Input("CUDA graphs need the `cuda` feature".into()))
    }
}

impl Replay {
    #[cfg(feature = "cuda")]
    fn launch(&self) -> candle_core::Result<()> {
        self.graph.launch()
    }

    #[cfg(not(feature = "cuda"))]
    fn launch(&self) -> candle_core::Result<()> {
        candle_core::bail!("CUDA graphs need the `cuda` feature")
    }
}
