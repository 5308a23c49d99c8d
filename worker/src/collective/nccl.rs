//! NCCL collectives through cudarc (feature `cuda`; NCCL 2.28 bindings).
//!
//! Each operation runs on this rank's communication stream, ordered with
//! the compute around it by events: the communication stream waits for
//! what candle's stream has queued (the buffer's producer), and candle's
//! stream waits for the collective before anything reads its result. A
//! blocking operation is then waited for with a deadline: an event is
//! recorded after it and polled. The overlapped reduction
//! ([`super::StreamReduce`], `parallel.overlap`) starts each gradient
//! bucket's collective as soon as the bucket is built, while candle's
//! stream goes on with the backward, and joins them all after it. If a peer dies or
//! hangs, the deadline passes, the communicator is aborted
//! (`ncclCommAbort`, cudarc's `Drop`) and the operation fails with a
//! [`CollectiveError::Timeout`] naming the operation and its sequence number
//! — the process then exits with the retryable code instead of hanging in
//! NCCL forever (PyTorch's default is a 30-minute hang).
//!
//! `parallel.reduce_dtype = "bf16"`: gradients travel and are summed as
//! bf16 (`ncclBfloat16`; NCCL adds in f32 within a kernel but each ring
//! hop's partial sum is stored as bf16, unlike the CPU backends, which add
//! every rank's bf16 contribution in f32), and the result is widened to f32
//! on candle's stream before the average and the optimizer step.

use std::sync::Arc;
use std::time::{Duration, Instant};

use candle_core::cuda_backend::{CudaDType, CudaDevice, CudaStorage};
use candle_core::op::BackpropOp;
use candle_core::{DType, Device, Storage, Tensor, WithDType};
use cudarc::driver::{CudaSlice, CudaStream, DeviceRepr, ValidAsZeroBits};
use cudarc::nccl::safe::{Comm, Id, NcclType, ReduceOp};
use half::bf16;

use super::{CResult, Collective, CollectiveError, InFlight, ReduceDtype};

/// Bytes of an NCCL unique id (what rank 0 publishes as its bootstrap).
pub const ID_BYTES: usize = 128;

pub struct NcclCollective {
    comm: Option<Comm>,
    dev: CudaDevice,
    /// The stream the collectives run on (the communicator's).
    comm_stream: Arc<CudaStream>,
    rank: usize,
    world: usize,
    timeout: Duration,
    seq: u64,
    /// Started overlapped reductions: bucket, its input (kept alive until
    /// the join: it is freed on candle's stream, which must not reuse it
    /// while the communication stream reads it), its result, length.
    inflight: Vec<(usize, Tensor, Buf, usize)>,
    /// Queued collectives ([`Collective::all_gather_start`]) by token: the
    /// communication stream's event after it, its input (kept alive until
    /// candle's stream waits for the event), whether its result is bf16.
    queued: std::collections::HashMap<u64, (cudarc::driver::CudaEvent, Tensor, bool)>,
    /// The element type gradients are reduced in.
    reduce: ReduceDtype,
}

/// A collective's result buffer, in the element type it was reduced in.
enum Buf {
    F32(CudaSlice<f32>),
    Bf16(CudaSlice<bf16>),
}

/// What the buffers a collective moves can hold.
trait Elem: NcclType + CudaDType + WithDType + DeviceRepr + ValidAsZeroBits {}
impl Elem for f32 {}
impl Elem for bf16 {}

/// A fresh unique id and its bytes (rank 0).
pub fn new_id() -> CResult<(Id, Vec<u8>)> {
    let id = Id::new().map_err(|e| CollectiveError::Bootstrap(format!("ncclGetUniqueId: {e:?}")))?;
    let bytes = id.internal().iter().map(|&c| c as u8).collect();
    Ok((id, bytes))
}

/// The id from its published bytes (ranks 1..).
pub fn id_from_bytes(b: &[u8]) -> CResult<Id> {
    if b.len() != ID_BYTES {
        return Err(CollectiveError::Bootstrap(format!("NCCL unique id has {} bytes, expected {ID_BYTES}", b.len())));
    }
    let mut raw = [0 as std::ffi::c_char; ID_BYTES];
    for (r, &x) in raw.iter_mut().zip(b) {
        *r = x as std::ffi::c_char;
    }
    Ok(Id::uninit(raw))
}

fn cuda_dev(d: &Device) -> CResult<CudaDevice> {
    match d {
        Device::Cuda(c) => Ok(c.clone()),
        _ => Err(CollectiveError::Bootstrap("the NCCL backend needs a CUDA device".into())),
    }
}

impl NcclCollective {
    /// Joins the communicator (blocks until every rank has called this).
    pub fn new(device: &Device, rank: usize, world: usize, id: Id, timeout: Duration) -> CResult<Self> {
        let dev = cuda_dev(device)?;
        // SAFETY: a second stream turns on cudarc's per-buffer event
        // tracking for every buffer allocated after it (an event recorded at
        // each use of each tensor). We keep it off and order the two streams
        // by hand: every buffer the communication stream reads or writes is
        // made on candle's stream before a `join` that the communication
        // stream waits on; candle's stream `join`s the communication stream
        // before it reads a result; and an input stays alive (in `inflight`
        // or on the caller's stack) until that join, so candle's stream
        // cannot free and reuse it while a collective reads it. Buffers made
        // before this call track nothing either (one stream: no events).
        unsafe { dev.disable_event_tracking() };
        let comm_stream =
            dev.cuda_stream().fork().map_err(|e| CollectiveError::Bootstrap(format!("communication stream: {e:?}")))?;
        let comm = Comm::from_rank(comm_stream.clone(), rank, world, id)
            .map_err(|e| CollectiveError::Bootstrap(format!("ncclCommInitRank(rank {rank}, world {world}): {e:?}")))?;
        Ok(Self {
            comm: Some(comm),
            dev,
            comm_stream,
            rank,
            world,
            timeout,
            seq: 0,
            inflight: vec![],
            queued: Default::default(),
            reduce: ReduceDtype::F32,
        })
    }

    fn comm(&self, op: &'static str) -> CResult<&Comm> {
        self.comm.as_ref().ok_or(CollectiveError::Aborted {
            rank: self.rank,
            op,
            seq: self.seq,
            reason: "the communicator was aborted after an earlier failure".into(),
        })
    }

    /// Waits for the enqueued collective with the deadline; aborts on timeout.
    fn wait(&mut self, op: &'static str) -> CResult<()> {
        let stream = self.dev.cuda_stream();
        let ev = stream.record_event(None).map_err(|e| self.fail(op, format!("recording an event: {e:?}")))?;
        let t0 = Instant::now();
        loop {
            match ev.try_is_complete() {
                Ok(true) => return Ok(()),
                Ok(false) => {}
                Err(e) => return Err(self.fail(op, format!("CUDA error while waiting: {e:?}"))),
            }
            if t0.elapsed() > self.timeout {
                let seq = self.seq;
                tracing::error!(
                    "rank {} stuck in NCCL {op} #{seq} for {:?}: aborting the communicator",
                    self.rank,
                    self.timeout
                );
                self.comm.take(); // ncclCommAbort
                return Err(CollectiveError::Timeout {
                    rank: self.rank,
                    op,
                    seq,
                    waited: self.timeout,
                    waiting_for: "the other ranks (NCCL)".into(),
                });
            }
            std::thread::sleep(Duration::from_micros(20));
        }
    }

    fn fail(&mut self, op: &'static str, reason: String) -> CollectiveError {
        self.comm.take();
        CollectiveError::Aborted { rank: self.rank, op, seq: self.seq, reason }
    }

    fn wrap<T: CudaDType>(&self, slice: CudaSlice<T>, n: usize) -> Tensor {
        let st = CudaStorage::wrap_cuda_slice(slice, self.dev.clone());
        Tensor::from_storage(Storage::Cuda(st), n, BackpropOp::none(), false)
    }

    /// A reduction's result as f32 (a bf16 one widened on candle's stream:
    /// call after the join).
    fn widen(&self, buf: Buf, n: usize) -> CResult<Tensor> {
        Ok(match buf {
            Buf::F32(s) => self.wrap(s, n),
            Buf::Bf16(s) => self.wrap(s, n).to_dtype(DType::F32)?,
        })
    }

    /// Enqueues `f(comm, src view, dst)` on the communication stream, on
    /// the contents of `x` as `T` into a new buffer of `out_len` values,
    /// after what candle's stream has queued; returns that input (to keep
    /// alive until candle's stream has joined) and the result buffer.
    fn enqueue<T: Elem>(
        &mut self,
        op: &'static str,
        x: &Tensor,
        out_len: usize,
        f: impl FnOnce(&Comm, &cudarc::driver::CudaView<'_, T>, &mut CudaSlice<T>) -> Result<(), String>,
    ) -> CResult<(Tensor, CudaSlice<T>)> {
        self.seq += 1;
        let x = x.to_dtype(T::DTYPE)?.flatten_all()?.contiguous()?;
        let n = x.elem_count();
        let mut out = self.dev.alloc_zeros::<T>(out_len)?;
        // the input's producer and the result's allocation are queued on candle's stream
        self.comm_stream.join(&self.dev.cuda_stream()).map_err(|e| self.fail(op, format!("stream join: {e:?}")))?;
        {
            let (storage, layout) = x.storage_and_layout();
            let Storage::Cuda(cs) = &*storage else {
                return Err(CollectiveError::Bootstrap("NCCL collective on a non-CUDA tensor".into()));
            };
            let src = cs.as_cuda_slice::<T>()?;
            let view = src.slice(layout.start_offset()..layout.start_offset() + n);
            let comm = self.comm(op)?;
            f(comm, &view, &mut out).map_err(|e| CollectiveError::Aborted {
                rank: self.rank,
                op,
                seq: self.seq,
                reason: e,
            })?;
        }
        Ok((x, out))
    }

    /// Candle's stream waits for everything queued on the communication
    /// stream, and this thread for both, with the deadline.
    fn join(&mut self, op: &'static str) -> CResult<()> {
        self.order_after(op)?;
        self.wait(op)
    }

    /// Records the communication stream's event after a queued collective
    /// (the `seq` it got is its token) and wraps its result.
    fn queue(&mut self, op: &'static str, input: Tensor, out: Buf, n: usize) -> CResult<InFlight> {
        let ev =
            self.comm_stream.record_event(None).map_err(|e| self.fail(op, format!("recording an event: {e:?}")))?;
        let (value, widen) = match out {
            Buf::F32(o) => (self.wrap(o, n), false),
            Buf::Bf16(o) => (self.wrap(o, n), true),
        };
        self.queued.insert(self.seq, (ev, input, widen));
        Ok(InFlight::queued(value, self.seq))
    }

    /// Orders candle's stream after everything queued on the communication
    /// stream, on the device (the host does not wait).
    fn order_after(&mut self, op: &'static str) -> CResult<()> {
        self.dev.cuda_stream().join(&self.comm_stream).map_err(|e| self.fail(op, format!("stream join: {e:?}")))
    }

    /// A blocking collective: [`Self::enqueue`], then [`Self::join`].
    fn run(
        &mut self,
        op: &'static str,
        x: &Tensor,
        out_len: usize,
        f: impl FnOnce(&Comm, &cudarc::driver::CudaView<'_, f32>, &mut CudaSlice<f32>) -> Result<(), String>,
    ) -> CResult<Tensor> {
        let (input, out) = self.enqueue(op, x, out_len, f)?;
        self.join(op)?;
        drop(input);
        Ok(self.wrap(out, out_len))
    }

    /// Starts the sum of `x` (all-reduce, or reduce-scatter when `scatter`)
    /// in `self.reduce`: the input kept alive, the result buffer, its length.
    fn reduce_op(&mut self, op: &'static str, x: &Tensor, scatter: bool) -> CResult<(Tensor, Buf, usize)> {
        let (n, w) = (x.elem_count(), self.world);
        if scatter && n % w != 0 {
            return Err(CollectiveError::Indivisible { rank: self.rank, op, len: n, world: w });
        }
        let len = if scatter { n / w } else { n };
        Ok(match self.reduce {
            ReduceDtype::F32 => {
                let (i, o) = self.sum::<f32>(op, x, len, scatter)?;
                (i, Buf::F32(o), len)
            }
            ReduceDtype::Bf16 => {
                let (i, o) = self.sum::<bf16>(op, x, len, scatter)?;
                (i, Buf::Bf16(o), len)
            }
        })
    }

    /// [`Self::reduce_op`], joined: the sum as f32.
    fn reduce_blocking(&mut self, op: &'static str, x: &Tensor, scatter: bool) -> CResult<Tensor> {
        let (input, out, n) = self.reduce_op(op, x, scatter)?;
        self.join(op)?;
        drop(input); // candle's stream has joined: its reuse of the input comes after the collective
        self.widen(out, n)
    }

    fn sum<T: Elem>(
        &mut self,
        op: &'static str,
        x: &Tensor,
        len: usize,
        scatter: bool,
    ) -> CResult<(Tensor, CudaSlice<T>)> {
        self.enqueue(op, x, len, |c, src, dst| {
            if scatter { c.reduce_scatter(src, dst, &ReduceOp::Sum) } else { c.all_reduce(src, dst, &ReduceOp::Sum) }
                .map(|_| ())
                .map_err(|e| format!("{e:?}"))
        })
    }
}

impl super::StreamReduce for NcclCollective {
    fn start(&mut self, bucket: usize, x: &Tensor, scatter: bool) -> CResult<()> {
        let (input, out, n) = self.reduce_op("overlapped reduction", x, scatter)?;
        self.inflight.push((bucket, input, out, n));
        Ok(())
    }

    fn finish(&mut self, buckets: usize) -> CResult<Vec<Tensor>> {
        self.join("overlapped reduction")?;
        let mut out: Vec<Option<Tensor>> = vec![None; buckets];
        for (b, input, buf, n) in std::mem::take(&mut self.inflight) {
            drop(input); // candle's stream has joined: its reuse of the input comes after the collective
            out[b] = Some(self.widen(buf, n)?);
        }
        out.into_iter()
            .enumerate()
            .map(|(b, t)| {
                t.ok_or_else(|| CollectiveError::Aborted {
                    rank: self.rank,
                    op: "overlapped reduction",
                    seq: self.seq,
                    reason: format!("bucket {b} of {buckets} was never started"),
                })
            })
            .collect()
    }
}

impl Collective for NcclCollective {
    fn rank(&self) -> usize {
        self.rank
    }
    fn world(&self) -> usize {
        self.world
    }
    fn backend(&self) -> &'static str {
        "nccl"
    }

    fn set_reduce_dtype(&mut self, dtype: ReduceDtype) -> CResult<()> {
        self.reduce = dtype;
        Ok(())
    }

    fn all_reduce_sum(&mut self, x: &Tensor) -> CResult<Tensor> {
        self.reduce_blocking("all_reduce", x, false)
    }

    fn reduce_scatter_sum(&mut self, x: &Tensor) -> CResult<Tensor> {
        self.reduce_blocking("reduce_scatter", x, true)
    }

    fn stream_reduce(&mut self) -> Option<&mut dyn super::StreamReduce> {
        Some(self)
    }

    fn all_gather_start(&mut self, x: &Tensor) -> CResult<InFlight> {
        let n = x.elem_count() * self.world;
        let (input, out) = self.enqueue::<f32>("all_gather", x, n, |c, src, dst| {
            c.all_gather(src, dst).map(|_| ()).map_err(|e| format!("{e:?}"))
        })?;
        self.queue("all_gather", input, Buf::F32(out), n)
    }

    fn reduce_scatter_start(&mut self, x: &Tensor) -> CResult<InFlight> {
        let (input, out, n) = self.reduce_op("reduce_scatter", x, true)?;
        self.queue("reduce_scatter", input, out, n)
    }

    fn finish_in_flight(&mut self, f: InFlight) -> CResult<Tensor> {
        let (value, token) = f.parts();
        let Some(t) = token else { return Ok(value) };
        let Some((ev, input, widen)) = self.queued.remove(&t) else {
            return Err(self.fail("finish_in_flight", format!("no queued collective {t}")));
        };
        self.dev.cuda_stream().wait(&ev).map_err(|e| self.fail("finish_in_flight", format!("stream wait: {e:?}")))?;
        drop(input); // freed on candle's stream, now ordered after the collective's read
        Ok(if widen { value.to_dtype(DType::F32)? } else { value })
    }

    fn all_gather(&mut self, x: &Tensor) -> CResult<Tensor> {
        let n = x.elem_count() * self.world;
        self.run("all_gather", x, n, |c, src, dst| c.all_gather(src, dst).map(|_| ()).map_err(|e| format!("{e:?}")))
    }

    fn all_gather_bytes(&mut self, bytes: &[u8]) -> CResult<Vec<Vec<u8>>> {
        // Two rounds over f32 carriers: lengths, then the bytes padded to the
        // longest (each f32 carries one byte value exactly).
        let dev = Device::Cuda(self.dev.clone());
        let len = Tensor::new(&[bytes.len() as f32], &dev)?;
        let lens: Vec<usize> = self.all_gather(&len)?.to_vec1::<f32>()?.into_iter().map(|l| l as usize).collect();
        let max = lens.iter().copied().max().unwrap_or(0).max(1);
        let mut padded: Vec<f32> = bytes.iter().map(|&b| b as f32).collect();
        padded.resize(max, 0.0);
        let all = self.all_gather(&Tensor::new(padded, &dev)?)?.to_vec1::<f32>()?;
        Ok((0..self.world).map(|r| all[r * max..r * max + lens[r]].iter().map(|&x| x as u8).collect()).collect())
    }
}

/// The communication stream's ordering on one GPU (`worker check-kernels`;
/// overlapped, blocking and queued collectives):
/// a communicator of one rank, whose sum is its input, so a collective that
/// ran before its input was computed, or read an input that candle's stream
/// had freed and reused, returns other values. Each bucket is the result of
/// a chain of large matmuls still queued when its reduction starts; more
/// work is queued (allocating and freeing) before the join. Rows: name,
/// pass, detail.
pub fn check_stream_ordering(device: &Device) -> CResult<Vec<(String, bool, String)>> {
    use super::StreamReduce;
    let (id, _) = new_id()?;
    let mut c = NcclCollective::new(device, 0, 1, id, Duration::from_secs(60))?;
    let n = 2048;
    let a = (Tensor::randn(0f32, 1.0, (n, n), device)? / (n as f64).sqrt())?;
    let slow = |seed: f64| -> CResult<Tensor> {
        let mut x = (Tensor::ones((n, n), DType::F32, device)? * seed)?;
        for _ in 0..24 {
            x = a.matmul(&x)?;
        }
        Ok(x.flatten_all()?)
    };
    let mut rows = vec![];
    let mut row = |name: &str, got: &Tensor, want: &Tensor| -> CResult<()> {
        let d = (got - want)?.abs()?.max_all()?.to_scalar::<f32>()?;
        rows.push((name.to_string(), d == 0.0, format!("max |Δ| {d:e} over {} values", want.elem_count())));
        Ok(())
    };
    // overlapped: three buckets started right behind their producers
    let mut want = vec![];
    for b in 0..3 {
        let x = slow(b as f64 + 1.0)?;
        c.start(b, &x, false)?;
        want.push(x.copy()?); // a copy made after the start: the same values, computed on candle's stream
        drop(x); // the reduction keeps its input alive
        let _churn = slow(7.0)?; // allocations that could reuse a freed input
    }
    let got = c.finish(3)?;
    for (b, (g, w)) in got.iter().zip(&want).enumerate() {
        row(&format!("overlapped all-reduce, bucket {b}"), g, w)?;
    }
    // blocking collectives right behind their producers
    let x = slow(3.0)?;
    row("all-reduce", &c.all_reduce_sum(&x)?, &x)?;
    row("reduce-scatter", &c.reduce_scatter_sum(&x)?, &x)?;
    row("all-gather", &c.all_gather(&x)?, &x)?;
    // started and finished later (the shard = full gatherer's): ordered on
    // the device only, the input dropped at once, more work queued between
    let x = slow(4.0)?;
    let want = x.copy()?;
    let gathered = c.all_gather_start(&x)?;
    let scattered = c.reduce_scatter_start(&x)?;
    drop(x);
    let _churn = slow(7.0)?;
    row("started all-gather", &c.finish_in_flight(gathered)?, &want)?;
    row("started reduce-scatter", &c.finish_in_flight(scattered)?, &want)?;
    let bytes = c.all_gather_bytes(b"nf")?;
    // bf16 reduction: one rank's sum is its input rounded to bf16, widened to f32
    c.set_reduce_dtype(ReduceDtype::Bf16)?;
    let x = slow(5.0)?;
    let rounded = x.to_dtype(DType::BF16)?.to_dtype(DType::F32)?;
    row("all-reduce, reduce_dtype bf16", &c.all_reduce_sum(&x)?, &rounded)?;
    row("reduce-scatter, reduce_dtype bf16", &c.reduce_scatter_sum(&x)?, &rounded)?;
    let x = slow(6.0)?;
    c.start(0, &x, false)?;
    let rounded = x.to_dtype(DType::BF16)?.to_dtype(DType::F32)?;
    drop(x);
    let _churn = slow(7.0)?;
    row("overlapped all-reduce, reduce_dtype bf16", &c.finish(1)?[0], &rounded)?;
    rows.push(("all-gather of bytes".into(), bytes == vec![b"nf".to_vec()], format!("{bytes:?}")));
    Ok(rows)
}
