//! Collectives behind one trait, three backends:
//! - [`threads`] — ranks as threads of one process (CPU, `launch --cpu`);
//! - [`tcp`] — ranks as processes over TCP (CPU, multi-process and multi-node);
//!   `tcp_mesh` its rank-to-rank data plane (root-less reduce-scatter / all-gather);
//! - `nccl` — GPUs through cudarc's NCCL (feature `cuda`).
//!
//! Gradients travel as flat f32 buffers. The CPU backends sum in rank order
//! (`((x0 + x1) + x2) + …`) on every element, so both give bit-identical
//! results, independent of thread timing or arrival order. Every blocking
//! operation has a deadline: a peer that dies or hangs turns into a
//! [`CollectiveError`] naming the rank and the operation, never a silent hang.

#[cfg(feature = "cuda")]
pub mod nccl;
pub mod tcp;
mod tcp_mesh;
pub mod threads;

use std::time::Duration;

use candle_core::{DType, Device, Tensor};
use thiserror::Error;

#[derive(Debug, Error)]
pub enum CollectiveError {
    #[error("rank {rank}: {op} #{seq} timed out after {waited:?} waiting for {waiting_for}")]
    Timeout { rank: usize, op: &'static str, seq: u64, waited: Duration, waiting_for: String },
    #[error("rank {rank}: {op} #{seq} aborted: {reason}")]
    Aborted { rank: usize, op: &'static str, seq: u64, reason: String },
    #[error("rank {rank}: peer rank {peer} desynchronised: expected {expected}, got {got}")]
    Desync { rank: usize, peer: usize, expected: String, got: String },
    #[error("rank {rank}: {op}: buffer of {len} elements is not divisible by world size {world}")]
    Indivisible { rank: usize, op: &'static str, len: usize, world: usize },
    #[error("rank {rank}: connection to rank {peer}: {source}")]
    Io { rank: usize, peer: usize, source: std::io::Error },
    #[error("collective bootstrap: {0}")]
    Bootstrap(String),
    #[error("parallel.reduce_dtype = \"{}\" is not available on the {backend} backend ({why})", dtype.name())]
    Unsupported { backend: &'static str, dtype: ReduceDtype, why: &'static str },
    #[error(transparent)]
    Tensor(#[from] candle_core::Error),
}

pub type CResult<T> = Result<T, CollectiveError>;

/// The element type gradients are reduced in (`parallel.reduce_dtype`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ReduceDtype {
    /// f32 on the wire and in the sum.
    #[default]
    F32,
    /// bf16 on the wire, f32 in the sum: every rank's contribution is rounded
    /// to bf16 (round to nearest even), the contributions are added in f32 in
    /// rank order, and the sum is rounded to bf16 again (it travels back as
    /// bf16). Half the bytes of f32 on the wire; the error is measured in
    /// docs/scaling.md.
    Bf16,
}

impl ReduceDtype {
    /// The config spelling.
    pub fn name(self) -> &'static str {
        match self {
            ReduceDtype::F32 => "f32",
            ReduceDtype::Bf16 => "bf16",
        }
    }
}

/// `v` rounded to bf16 and back (round to nearest even), in place.
pub(crate) fn round_bf16(v: &mut [f32]) {
    for x in v.iter_mut() {
        *x = half::bf16::from_f32(*x).to_f32();
    }
}

/// A group of `world` ranks that can reduce and gather.
/// A collective's result, maybe still being computed on its backend's
/// stream ([`Collective::all_gather_start`]): read it through
/// [`Collective::finish_in_flight`] on the collective that started it.
pub struct InFlight {
    value: Tensor,
    /// The backend's handle of the queued collective (None: done).
    token: Option<u64>,
}

impl InFlight {
    /// A result that is there already.
    pub fn ready(value: Tensor) -> Self {
        Self { value, token: None }
    }

    /// A queued result, `token` its backend's handle.
    #[cfg_attr(not(feature = "cuda"), allow(dead_code))]
    pub(crate) fn queued(value: Tensor, token: u64) -> Self {
        Self { value, token: Some(token) }
    }

    #[cfg_attr(not(feature = "cuda"), allow(dead_code))]
    pub(crate) fn parts(self) -> (Tensor, Option<u64>) {
        (self.value, self.token)
    }
}

pub trait Collective {
    fn rank(&self) -> usize;
    fn world(&self) -> usize;
    /// Backend name for logs and metrics.
    fn backend(&self) -> &'static str;
    /// Element-wise sum of a 1-D f32 tensor over all ranks; every rank gets it.
    fn all_reduce_sum(&mut self, x: &Tensor) -> CResult<Tensor>;
    /// `x` has `world·k` elements; returns this rank's `k`-element chunk of the sum.
    fn reduce_scatter_sum(&mut self, x: &Tensor) -> CResult<Tensor>;
    /// `x` has `k` elements on every rank; returns the `world·k` concatenation in rank order.
    fn all_gather(&mut self, x: &Tensor) -> CResult<Tensor>;
    /// Every rank's bytes, in rank order (control plane: data cursors, flags).
    fn all_gather_bytes(&mut self, bytes: &[u8]) -> CResult<Vec<Vec<u8>>>;
    /// The element type of later `all_reduce_sum` / `reduce_scatter_sum`
    /// calls (gradients; `all_gather` always moves f32). A backend that
    /// cannot reduce in `dtype` says so.
    fn set_reduce_dtype(&mut self, dtype: ReduceDtype) -> CResult<()> {
        match dtype {
            ReduceDtype::F32 => Ok(()),
            _ => Err(CollectiveError::Unsupported {
                backend: self.backend(),
                dtype,
                why: "this backend reduces f32 only",
            }),
        }
    }
    /// This collective as one a communication thread may drive while the
    /// backward goes on (`parallel.overlap`, [`crate::overlap`]); `None`: the
    /// buckets are reduced after the backward.
    fn overlappable(&mut self) -> Option<&mut (dyn Collective + Send)> {
        None
    }
    /// This collective as one that starts reductions on a stream of its own
    /// and joins them later (NCCL), for `parallel.overlap` without a thread.
    fn stream_reduce(&mut self) -> Option<&mut dyn StreamReduce> {
        None
    }
    /// Starts [`Self::all_gather`]: a backend with a stream of its own
    /// (NCCL) only queues it, and [`Self::finish_in_flight`] orders its
    /// result before candle's later work on the device, the host waiting for
    /// neither (nor watching their deadline: the step's next blocking
    /// collective does). The fully sharded gatherer's inline path
    /// ([`crate::fsdp`]). Default: the blocking collective.
    fn all_gather_start(&mut self, x: &Tensor) -> CResult<InFlight> {
        self.all_gather(x).map(InFlight::ready)
    }
    /// Starts [`Self::reduce_scatter_sum`], as [`Self::all_gather_start`].
    fn reduce_scatter_start(&mut self, x: &Tensor) -> CResult<InFlight> {
        self.reduce_scatter_sum(x).map(InFlight::ready)
    }
    /// The result of a started collective, usable on candle's stream.
    fn finish_in_flight(&mut self, f: InFlight) -> CResult<Tensor> {
        match f.token {
            None => Ok(f.value),
            Some(t) => Err(CollectiveError::Aborted {
                rank: self.rank(),
                op: "finish_in_flight",
                seq: t,
                reason: format!("the {} backend started no collective {t}", self.backend()),
            }),
        }
    }
    /// Blocks until every rank has arrived.
    fn barrier(&mut self) -> CResult<()> {
        self.all_gather_bytes(&[]).map(|_| ())
    }
    /// Sum of f64 values over ranks (small host-side reductions: loss
    /// values, norms, flags), in rank order.
    fn all_reduce_f64(&mut self, xs: &[f64]) -> CResult<Vec<f64>> {
        let bytes: Vec<u8> = xs.iter().flat_map(|x| x.to_le_bytes()).collect();
        let all = self.all_gather_bytes(&bytes)?;
        let mut out = vec![0f64; xs.len()];
        for (r, b) in all.iter().enumerate() {
            if b.len() != bytes.len() {
                return Err(CollectiveError::Desync {
                    rank: self.rank(),
                    peer: r,
                    expected: format!("{} f64 values", xs.len()),
                    got: format!("{} bytes", b.len()),
                });
            }
            for (o, c) in out.iter_mut().zip(b.chunks_exact(8)) {
                *o += f64::from_le_bytes(c.try_into().unwrap());
            }
        }
        Ok(out)
    }
}

/// Reductions started now and joined later, on a device stream of the
/// collective's own (NCCL's communication stream): how `parallel.overlap`
/// runs on GPUs, where the collective is queued work, not a thread's.
pub trait StreamReduce {
    /// Starts summing gradient bucket `bucket` (`x`, 1-D) over ranks after
    /// the work queued so far: all-reduce, or reduce-scatter (`scatter`)
    /// into this rank's chunk. Returns without waiting for it.
    fn start(&mut self, bucket: usize, x: &Tensor, scatter: bool) -> CResult<()>;
    /// Joins every started reduction (with the collective's deadline) and
    /// returns the `buckets` results in bucket order; each must have been started.
    fn finish(&mut self, buckets: usize) -> CResult<Vec<Tensor>>;
}

/// A 1-D f32 tensor's values on the host.
pub(crate) fn host_f32(x: &Tensor) -> CResult<Vec<f32>> {
    Ok(x.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?)
}

pub(crate) fn to_tensor(v: Vec<f32>, device: &Device) -> CResult<Tensor> {
    let n = v.len();
    Ok(Tensor::from_vec(v, n, device)?)
}

/// Sum in rank order of the `range` of each rank's buffer.
pub(crate) fn sum_in_rank_order(bufs: &[&[f32]], range: std::ops::Range<usize>) -> Vec<f32> {
    let mut out = bufs[0][range.clone()].to_vec();
    for b in &bufs[1..] {
        for (o, x) in out.iter_mut().zip(&b[range.clone()]) {
            *o += *x;
        }
    }
    out
}

/// The NCCL collective of this rank (feature `cuda`): rank 0 creates the
/// unique id and publishes it through the rendezvous.
#[cfg(not(feature = "cuda"))]
pub fn nccl_collective(
    _session: &crate::rdzv::Session,
    _device: &Device,
    _timeout: Duration,
    _started: &mut dyn FnMut() -> Result<(), crate::trainer::TrainError>,
) -> Result<Box<dyn Collective>, crate::trainer::TrainError> {
    Err(crate::trainer::TrainError::Config("parallel.backend = \"nccl\" needs a build with `--features cuda`".into()))
}

/// The NCCL collective of this rank: rank 0 creates the unique id and
/// publishes it through the rendezvous; every rank joins the communicator.
#[cfg(feature = "cuda")]
pub fn nccl_collective(
    session: &crate::rdzv::Session,
    device: &Device,
    timeout: Duration,
    started: &mut dyn FnMut() -> Result<(), crate::trainer::TrainError>,
) -> Result<Box<dyn Collective>, crate::trainer::TrainError> {
    let boot =
        |e: crate::rdzv::RdzvError| crate::trainer::TrainError::Collective(CollectiveError::Bootstrap(e.to_string()));
    let id = if session.rank() == 0 {
        let (id, bytes) = nccl::new_id()?;
        session.send_bootstrap(&bytes).map_err(boot)?;
        let _ = session.wait_start(timeout).map_err(boot)?;
        started()?;
        id
    } else {
        let b = session.wait_start(timeout).map_err(boot)?;
        started()?;
        nccl::id_from_bytes(&b)?
    };
    Ok(Box::new(nccl::NcclCollective::new(device, session.rank(), session.world(), id, timeout)?))
}

/// The single-rank group (world size 1): every operation is the identity.
#[derive(Debug, Default)]
pub struct Solo;

impl Collective for Solo {
    fn rank(&self) -> usize {
        0
    }
    /// A world of one exchanges nothing, in any dtype.
    fn set_reduce_dtype(&mut self, _: ReduceDtype) -> CResult<()> {
        Ok(())
    }
    fn world(&self) -> usize {
        1
    }
    fn backend(&self) -> &'static str {
        "solo"
    }
    fn all_reduce_sum(&mut self, x: &Tensor) -> CResult<Tensor> {
        Ok(x.clone())
    }
    fn reduce_scatter_sum(&mut self, x: &Tensor) -> CResult<Tensor> {
        Ok(x.clone())
    }
    fn all_gather(&mut self, x: &Tensor) -> CResult<Tensor> {
        Ok(x.clone())
    }
    fn all_gather_bytes(&mut self, bytes: &[u8]) -> CResult<Vec<Vec<u8>>> {
        Ok(vec![bytes.to_vec()])
    }
    /// Nothing to wait for, from any thread (`shard = "full"` drives it from one).
    fn overlappable(&mut self) -> Option<&mut (dyn Collective + Send)> {
        Some(self)
    }
}
