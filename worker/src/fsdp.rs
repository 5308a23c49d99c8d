//! Full sharding (`parallel.shard = "full"`, ZeRO-3), as PyTorch FSDP2's
//! `fully_shard` applied to every block and then to the root.
//!
//! **Units.** The flat parameter space (reverse execution order, as every
//! other mode: [`crate::flat::ParamIndex`], [`crate::order`]) is cut at
//! unit boundaries: each transformer block — `blocks.{i}.*` and
//! `mcp_blocks.{k}.{j}.*`, whose parameters the order keeps together — is
//! one unit, and each run of the other parameters between them is one
//! "rest" unit: each depth's `W_k` (after the depth's blocks; depth 0's
//! with the fusion MLP and the head after it), and the embedders. The units are the buckets of
//! a [`FlatLayout::from_units`]: each padded to a multiple of the world,
//! rank r holding chunk r of every one. A rank keeps, between steps, only
//! its chunks: the f32 master and the AdamW moments ([`crate::optim::AdamW`]
//! over the concatenated chunks, 12 bytes a value), and a model *skeleton*
//! whose parameters are shape-only placeholders (one value each,
//! [`nf_model::WanModel::skeleton`]). No full-size parameter, gradient or
//! moment survives a step.
//!
//! **A step.** A communication thread owns the collective for the step's
//! forward and backward passes ([`serve`]; the threads and TCP backends
//! with `parallel.overlap`, as `crate::overlap` drives them; otherwise the
//! gatherer runs the same requests inline, [`Gatherer::inline`]) and runs
//! requests in the order they come: all-gathers of a unit's master chunk
//! (f32 on the wire, cast to the compute dtype on arrival) and reduce-scatters of a unit's gradient
//! (summed into this rank's gradient chunk of the unit). The trainer side
//! ([`Gatherer`], the model's [`BlockGather`]):
//! 1. gathers every rest unit (and prefetches the first block), and builds
//!    the step's model *view* over them ([`nf_model::WanModel::view`]): the
//!    rest parameters are views of the gathered buffers, the blocks are
//!    placeholders resolved per use;
//! 2. forward: each block is checkpointed (`objective.recompute = "blocks"`
//!    is required) — its parameters gathered just before it runs, the next
//!    block's gather started, and the gathered copy dropped after it;
//! 3. backward: each block's recomputed backward gathers it again (the
//!    previous block's gather started), back-propagates, and hands its
//!    final parameter gradients to the reduce-scatter before the copy goes;
//! 4. after each micro-batch's backward, the rest units' gradients are
//!    reduce-scattered; once the step's micro-batches are done the thread
//!    is joined and the rank's gradient chunks go to the update
//!    ([`crate::update::Gradients::Reduced`]): the norm's squares summed
//!    over ranks, AdamW on the chunks, and nothing to gather afterwards —
//!    the next step's gathers read the new master chunks.
//!
//! At most the block being computed, the one prefetched and the rest units
//! are gathered at a time. Every rank issues the same requests in the same
//! order (the graphs have the same structure; a prefetch is sent only for
//! a unit neither gathered nor in flight, which does not depend on timing),
//! which the collectives need.
//!
//! **Equal to `shard = "none"`.** Each gradient value is summed over ranks
//! in rank order by both modes (all-reduce there, reduce-scatter here), and
//! AdamW is elementwise, so one micro-batch's parameters differ only through
//! the gradient norm's summation order (its clip scale): within float
//! tolerance, tested on threads and TCP at world 2 and 4. With accumulation
//! each micro-batch is reduce-scattered on its own (FSDP2 does the same),
//! so the sums are associated differently again: still within tolerance.
//!
//! Checkpoints: `model.safetensors` is the full model, unit by unit
//! all-gathered by every rank and written by rank 0 ([`gather_named`]);
//! each rank writes its optimizer chunks as `shard = "optimizer"` does.
//!
//! Not done: setup still builds the full model once (seeded init, `[init]
//! from`, MCP copies) before cutting it into chunks, so a rank's setup peak
//! is the full model in the compute dtype; gathers move f32, not the
//! compute dtype. The NCCL backend has no communication thread: its
//! gatherer runs every request inline ([`Gatherer::inline`]), where a
//! request only starts the collective on NCCL's stream
//! ([`Collective::all_gather_start`]) and a fetch finishes it on the device,
//! so the prefetch still runs beside the compute there.

use std::collections::{HashMap, HashSet};
use std::ops::Range;
use std::sync::mpsc::{Receiver, Sender};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use nf_model::layers::WanBlock;
use nf_model::recompute::{BlockGather, GatheredBlock};
use nf_model::{ModelConfig, ParamBuilder, ParamStore};

use crate::collective::{CResult, Collective, CollectiveError, InFlight};
use crate::flat::{ParamEntry, ParamIndex};
use crate::parallel::FlatLayout;

/// One shard unit: a block, or a run of the other parameters.
#[derive(Clone, Debug, PartialEq)]
pub struct Unit {
    /// The block's name prefix (`blocks.3`, `mcp_blocks.0.1`), or `rest.{i}`.
    pub name: String,
    pub block: bool,
    /// Its parameters: positions in the index's entries (flat order).
    pub entries: Range<usize>,
}

/// The units of a model's flat parameter space, in flat order.
#[derive(Clone, Debug)]
pub struct Units {
    pub units: Vec<Unit>,
    /// Every parameter: name, shape, flat offset, values (the index's).
    pub entries: Vec<ParamEntry>,
    by_name: HashMap<String, usize>,
}

/// The block a parameter belongs to: `blocks.{i}` or `mcp_blocks.{k}.{j}`.
fn block_of(name: &str) -> Option<&str> {
    let parts = match name.strip_prefix("mcp_blocks.") {
        Some(_) => 3,
        None if name.starts_with("blocks.") => 2,
        None => return None,
    };
    let mut end = 0;
    for (n, seg) in name.split('.').enumerate() {
        if n >= parts {
            break;
        }
        if n > 0 && !seg.bytes().all(|b| b.is_ascii_digit()) {
            return None;
        }
        end += seg.len() + usize::from(n > 0);
    }
    Some(&name[..end])
}

impl Units {
    /// Cuts `index`'s entries into units (see the module docs).
    pub fn new(index: &ParamIndex) -> Self {
        let entries = index.entries.clone();
        let mut units: Vec<Unit> = vec![];
        let mut rest = 0;
        for (i, e) in entries.iter().enumerate() {
            let key = block_of(&e.name);
            let same = units.last().is_some_and(|u| match key {
                Some(b) => u.block && u.name == b,
                None => !u.block,
            });
            if same {
                units.last_mut().expect("checked").entries.end = i + 1;
                continue;
            }
            let name = match key {
                Some(b) => b.to_string(),
                None => {
                    rest += 1;
                    format!("rest.{}", rest - 1)
                }
            };
            units.push(Unit { name, block: key.is_some(), entries: i..i + 1 });
        }
        let by_name = units.iter().enumerate().map(|(i, u)| (u.name.clone(), i)).collect();
        Self { units, entries, by_name }
    }

    /// Values of each unit, in order.
    pub fn lens(&self) -> Vec<usize> {
        self.units.iter().map(|u| self.entries[u.entries.clone()].iter().map(|e| e.numel).sum()).collect()
    }

    /// The unit layout at `world` (one padded bucket per unit).
    pub fn layout(&self, world: usize) -> FlatLayout {
        FlatLayout::from_units(&self.lens(), world).expect("world ≥ 1")
    }

    /// The unit named `name`.
    pub fn find(&self, name: &str) -> Option<usize> {
        self.by_name.get(name).copied()
    }

    /// Unit `u`'s parameters, with their offsets in the unit.
    fn params(&self, u: usize) -> impl Iterator<Item = (&ParamEntry, usize)> {
        let r = self.units[u].entries.clone();
        let base = self.entries[r.start].offset;
        self.entries[r].iter().map(move |e| (e, e.offset - base))
    }
}

/// Rank `rank`'s chunk of every unit of `index`'s current values (f32,
/// one contiguous tensor per unit, on `device`): what its optimizer state
/// starts from. One unit's f32 copy at a time, never the whole model's.
pub fn own_chunks(
    index: &ParamIndex,
    layout: &FlatLayout,
    rank: usize,
    device: &Device,
) -> candle_core::Result<Vec<Tensor>> {
    let values = index.value_parts();
    let mut out = Vec::with_capacity(layout.buckets.len());
    let mut e = 0;
    for (b, bk) in layout.buckets.iter().enumerate() {
        let mut parts = vec![];
        while e < index.entries.len() && index.entries[e].offset < bk.start + bk.len {
            if index.entries[e].numel > 0 {
                parts.push(values[e].to_dtype(DType::F32)?.flatten_all()?.to_device(device)?);
            }
            e += 1;
        }
        if bk.padded > bk.len {
            parts.push(Tensor::zeros(bk.padded - bk.len, DType::F32, device)?);
        }
        let k = layout.chunk(b);
        out.push(Tensor::cat(&parts, 0)?.narrow(0, rank * k, k)?.force_contiguous()?);
    }
    Ok(out)
}

/// This rank's master chunk of each unit: views of the optimizer's flat
/// master (no copy), in unit order.
pub fn master_chunks(master: &Tensor, layout: &FlatLayout) -> candle_core::Result<Vec<Tensor>> {
    let mut off = 0;
    (0..layout.buckets.len())
        .map(|b| {
            let k = layout.chunk(b);
            let t = master.narrow(0, off, k);
            off += k;
            t
        })
        .collect()
}

/// The full model, f32 on the CPU, by parameter name: every unit gathered
/// from every rank's master chunk (a collective: every rank calls it);
/// only the primary keeps the values (the others return an empty map).
pub fn gather_named(
    coll: &mut dyn Collective,
    units: &Units,
    layout: &FlatLayout,
    master: &Tensor,
    primary: bool,
) -> CResult<HashMap<String, Tensor>> {
    let mut out = HashMap::new();
    for (u, chunk) in master_chunks(master, layout)?.iter().enumerate() {
        let full = coll.all_gather(chunk)?;
        if primary {
            let full = full.to_device(&Device::Cpu)?;
            for (e, at) in units.params(u) {
                out.insert(e.name.clone(), full.narrow(0, at, e.numel)?.reshape(e.shape.as_slice())?.copy()?);
            }
        }
    }
    Ok(out)
}

/// What the communication thread is asked to do.
pub enum Request {
    /// All-gather unit u's master chunk; the full (padded) unit is replied.
    Gather(usize),
    /// Reduce-scatter unit u's padded f32 gradient into this rank's chunk.
    Reduce(usize, Tensor),
}

/// What the communication thread leaves after a step's passes.
pub struct Served {
    /// This rank's chunk of each unit's gradient, summed over ranks and
    /// micro-batches (`None`: no gradient was reduced for the unit).
    pub grads: Vec<Option<Tensor>>,
    /// Seconds in collectives.
    pub busy_s: f64,
}

/// Runs requests on a collective: the communication thread's loop
/// ([`serve`]) and the inline path ([`Gatherer::inline`]) share it, so both
/// issue the same collectives on the same values.
struct Server {
    chunks: Vec<Tensor>,
    grads: Vec<Option<Tensor>>,
    /// The last reduce-scatter started, not yet summed into its unit
    /// (one unit's gradient in flight at a time).
    reducing: Option<(usize, InFlight)>,
    busy_s: f64,
}

impl Server {
    fn new(chunks: Vec<Tensor>) -> Self {
        let grads = vec![None; chunks.len()];
        Self { chunks, grads, reducing: None, busy_s: 0.0 }
    }

    /// Starts gathering unit `u` ([`Collective::all_gather_start`]).
    fn gather(&mut self, coll: &mut dyn Collective, u: usize) -> CResult<InFlight> {
        let t = Instant::now();
        let full = coll.all_gather_start(&self.chunks[u]);
        self.busy_s += t.elapsed().as_secs_f64();
        full
    }

    /// Starts reduce-scattering `g` into unit `u`'s chunk; the reduction
    /// started before it is summed into its unit now (in request order).
    fn reduce(&mut self, coll: &mut dyn Collective, u: usize, g: &Tensor) -> CResult<()> {
        let t = Instant::now();
        let started = coll.reduce_scatter_start(g)?;
        if let Some((v, f)) = self.reducing.replace((u, started)) {
            self.add(v, coll.finish_in_flight(f)?)?;
        }
        self.busy_s += t.elapsed().as_secs_f64();
        Ok(())
    }

    fn add(&mut self, u: usize, mine: Tensor) -> CResult<()> {
        self.grads[u] = Some(match self.grads[u].take() {
            Some(acc) => (acc + mine)?,
            None => mine,
        });
        Ok(())
    }

    fn served(mut self, coll: &mut dyn Collective) -> CResult<Served> {
        if let Some((v, f)) = self.reducing.take() {
            let mine = coll.finish_in_flight(f)?;
            self.add(v, mine)?;
        }
        Ok(Served { grads: self.grads, busy_s: self.busy_s })
    }
}

/// The communication thread: runs each request in the order received
/// (gathers replied on `reply`) until the requests' channel closes.
pub fn serve(
    coll: &mut (dyn Collective + Send),
    chunks: Vec<Tensor>,
    requests: Receiver<Request>,
    reply: Sender<CResult<(usize, Tensor)>>,
) -> CResult<Served> {
    let mut server = Server::new(chunks);
    for req in requests {
        match req {
            Request::Gather(u) => match server.gather(coll, u).and_then(|f| coll.finish_in_flight(f)) {
                // a gather nobody waits for any more (a failed step) is dropped
                Ok(full) => drop(reply.send(Ok((u, full)))),
                Err(e) => {
                    let _ = reply.send(Err(CollectiveError::Aborted {
                        rank: coll.rank(),
                        op: "shard gather",
                        seq: 0,
                        reason: e.to_string(),
                    }));
                    return Err(e);
                }
            },
            Request::Reduce(u, g) => server.reduce(coll, u, &g)?,
        }
    }
    server.served(coll)
}

/// A collective the gatherer runs inline, on the thread that handed it
/// over (the trainer's: candle runs a backward, the recomputed blocks'
/// included, on the thread that called it). NCCL's communicator may not
/// move between threads; this one is used only by [`Self::get`], which
/// refuses any other thread, and is taken back by that thread
/// ([`Gatherer::finish`]) before the gatherer drops.
struct OwnedCollective {
    coll: Option<Box<dyn Collective>>,
    owner: std::thread::ThreadId,
}

// SAFETY: the collective is reached only through `get`, which checks that
// the caller is the owner thread, and is moved out by the owner before the
// wrapper is dropped; so it is never used, or dropped, on another thread.
unsafe impl Send for OwnedCollective {}

impl OwnedCollective {
    fn get(&mut self) -> candle_core::Result<&mut (dyn Collective + 'static)> {
        if std::thread::current().id() != self.owner {
            return Err(msg("the shard gatherer's inline collective was used off the trainer's thread"));
        }
        self.coll.as_deref_mut().ok_or_else(|| msg("the shard gatherer is closed"))
    }
}

/// An inline gatherer's collective, handed back, and what it served with
/// the reductions it ran (or the first collective error).
pub type Finished = (Box<dyn Collective>, CResult<(Served, usize)>);

/// How a gatherer's requests reach the collective.
enum Comm {
    /// Sent to the communication thread ([`serve`]); `in_flight`: gathers
    /// sent and not yet received.
    Thread { tx: Option<Sender<Request>>, rx: Receiver<CResult<(usize, Tensor)>>, in_flight: HashSet<usize> },
    /// Run at once on the trainer's thread, in the order asked (a
    /// prefetch gathers there and then): the same collectives in the same
    /// order as the thread, none of the overlap. `failed`: the first
    /// collective error (the passes only see it as a candle error).
    Inline { coll: OwnedCollective, server: Option<Server>, failed: Option<CollectiveError> },
}

/// The shape of the model's blocks (what [`WanBlock::new`] needs).
#[derive(Clone, Copy, Debug)]
struct BlockShape {
    dim: usize,
    ffn: usize,
    heads: usize,
    eps: f64,
    text: bool,
}

/// The request side, behind one lock: how requests travel, the gathers
/// arrived before they were asked for, and the time waited.
struct Link {
    comm: Comm,
    /// Gathers started or arrived, not yet fetched.
    ready: HashMap<usize, InFlight>,
    wait_s: f64,
    reduced: usize,
}

/// The trainer's side of a step's gathers and reductions: the model's
/// [`BlockGather`] (see the module docs).
pub struct Gatherer {
    units: Arc<Units>,
    layout: Arc<FlatLayout>,
    shape: BlockShape,
    dtype: DType,
    device: Device,
    link: Mutex<Link>,
}

fn msg(e: impl std::fmt::Display) -> candle_core::Error {
    candle_core::Error::Msg(e.to_string())
}

/// Keeps the first inline collective error (what [`Gatherer::finish`]
/// reports) and passes it on as a candle error.
fn keep(failed: &mut Option<CollectiveError>, e: CollectiveError) -> candle_core::Error {
    let m = msg(&e);
    failed.get_or_insert(e);
    m
}

fn thread_stopped() -> candle_core::Error {
    msg("the shard communication thread has stopped")
}

impl Gatherer {
    fn with(
        units: Arc<Units>,
        layout: Arc<FlatLayout>,
        cfg: &ModelConfig,
        dtype: DType,
        device: &Device,
        comm: Comm,
    ) -> Self {
        let shape = BlockShape { dim: cfg.dim, ffn: cfg.ffn_dim, heads: cfg.heads, eps: cfg.eps, text: cfg.has_text() };
        let link = Link { comm, ready: HashMap::new(), wait_s: 0.0, reduced: 0 };
        Self { units, layout, shape, dtype, device: device.clone(), link: Mutex::new(link) }
    }

    /// A gatherer whose requests go to the communication thread [`serve`]
    /// reads from `tx`, its gathers coming back on `rx`.
    pub fn new(
        units: Arc<Units>,
        layout: Arc<FlatLayout>,
        cfg: &ModelConfig,
        dtype: DType,
        device: &Device,
        tx: Sender<Request>,
        rx: Receiver<CResult<(usize, Tensor)>>,
    ) -> Self {
        Self::with(units, layout, cfg, dtype, device, Comm::Thread { tx: Some(tx), rx, in_flight: HashSet::new() })
    }

    /// A gatherer that runs every request at once on `coll`, on this
    /// thread (the only one that may use it; [`Self::finish`] gives it
    /// back): NCCL, whose communicator stays on the trainer's thread, and
    /// `parallel.overlap = false`. `chunks`: this rank's master chunk of
    /// each unit.
    pub fn inline(
        units: Arc<Units>,
        layout: Arc<FlatLayout>,
        cfg: &ModelConfig,
        dtype: DType,
        device: &Device,
        coll: Box<dyn Collective>,
        chunks: Vec<Tensor>,
    ) -> Self {
        let coll = OwnedCollective { coll: Some(coll), owner: std::thread::current().id() };
        Self::with(
            units,
            layout,
            cfg,
            dtype,
            device,
            Comm::Inline { coll, server: Some(Server::new(chunks)), failed: None },
        )
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Link> {
        self.link.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn unit(&self, name: &str) -> candle_core::Result<usize> {
        self.units.find(name).ok_or_else(|| msg(format!("no shard unit named {name:?}")))
    }

    /// Starts gathering unit `u` unless it is gathered or on its way
    /// (inline: gathers it now).
    pub fn prefetch_unit(&self, u: usize) -> candle_core::Result<()> {
        let mut l = self.lock();
        let l = &mut *l;
        if l.ready.contains_key(&u) {
            return Ok(());
        }
        match &mut l.comm {
            Comm::Thread { in_flight, .. } if in_flight.contains(&u) => {}
            Comm::Thread { tx: Some(tx), in_flight, .. } => {
                tx.send(Request::Gather(u)).map_err(|_| thread_stopped())?;
                in_flight.insert(u);
            }
            Comm::Thread { tx: None, .. } | Comm::Inline { server: None, .. } => {
                return Err(msg("the shard gatherer is closed"))
            }
            Comm::Inline { coll, server: Some(server), failed } => {
                let started = server.gather(coll.get()?, u).map_err(|e| keep(failed, e))?;
                l.ready.insert(u, started);
            }
        }
        Ok(())
    }

    /// Unit `u`'s full values (padded), in the compute dtype; waits for them.
    pub fn fetch(&self, u: usize) -> candle_core::Result<Tensor> {
        self.prefetch_unit(u)?;
        let mut l = self.lock();
        let l = &mut *l;
        let t = Instant::now();
        let full = loop {
            if let Some(f) = l.ready.remove(&u) {
                break match &mut l.comm {
                    Comm::Inline { coll, failed, .. } => {
                        coll.get()?.finish_in_flight(f).map_err(|e| keep(failed, e))?
                    }
                    Comm::Thread { .. } => f.parts().0,
                };
            }
            let Comm::Thread { rx, in_flight, .. } = &mut l.comm else {
                unreachable!("an inline prefetch leaves the unit started");
            };
            let (v, full) = rx.recv().map_err(|_| thread_stopped())?.map_err(msg)?;
            in_flight.remove(&v);
            l.ready.insert(v, InFlight::ready(full));
        };
        l.wait_s += t.elapsed().as_secs_f64();
        full.to_dtype(self.dtype)
    }

    /// Unit `u`'s parameters as variables viewing `full` (no copy), in
    /// unit order, with their names.
    pub fn views(&self, u: usize, full: &Tensor) -> candle_core::Result<Vec<(String, Tensor)>> {
        self.units
            .params(u)
            .map(|(e, at)| {
                let t = full.narrow(0, at, e.numel)?.reshape(e.shape.as_slice())?;
                Ok((e.name.clone(), Var::view_of(&t).as_tensor().clone()))
            })
            .collect()
    }

    /// Hands unit `u`'s final gradients (aligned with its parameters; `None`:
    /// zeros) to the reduce-scatter, as one padded f32 buffer.
    pub fn reduce_unit(&self, u: usize, grads: Vec<Option<Tensor>>) -> candle_core::Result<()> {
        let bk = self.layout.buckets[u];
        let mut parts = Vec::with_capacity(grads.len() + 1);
        for ((e, _), g) in self.units.params(u).zip(grads) {
            parts.push(match g {
                Some(g) => g.flatten_all()?.to_dtype(DType::F32)?,
                None => Tensor::zeros(e.numel, DType::F32, &self.device)?,
            });
        }
        if bk.padded > bk.len {
            parts.push(Tensor::zeros(bk.padded - bk.len, DType::F32, &self.device)?);
        }
        let flat = Tensor::cat(&parts, 0)?;
        let mut l = self.lock();
        match &mut l.comm {
            Comm::Thread { tx: Some(tx), .. } => tx.send(Request::Reduce(u, flat)).map_err(|_| thread_stopped())?,
            Comm::Inline { coll, server: Some(server), failed } => {
                server.reduce(coll.get()?, u, &flat).map_err(|e| keep(failed, e))?
            }
            _ => return Err(msg("the shard gatherer is closed")),
        }
        l.reduced += 1;
        Ok(())
    }

    /// The rest units (every unit that is not a block), in order.
    pub fn rest_units(&self) -> Vec<usize> {
        (0..self.units.units.len()).filter(|&u| !self.units.units[u].block).collect()
    }

    /// Closes the request channel (the communication thread ends after the
    /// requests sent so far); returns the seconds spent waiting for gathers
    /// and how many reductions were handed over.
    pub fn close(&self) -> (f64, usize) {
        let mut l = self.lock();
        if let Comm::Thread { tx, .. } = &mut l.comm {
            *tx = None;
        }
        (l.wait_s, l.reduced)
    }

    /// An inline gatherer's end (on the thread that made it): its
    /// collective back, then what it served and how many reductions it ran,
    /// or the first collective error. None: not inline, or finished already.
    pub fn finish(&self) -> Option<Finished> {
        let mut l = self.lock();
        let reduced = l.reduced;
        let Comm::Inline { coll, server, failed } = &mut l.comm else {
            return None;
        };
        coll.get().ok()?;
        let served = match failed.take() {
            Some(e) => Err(e),
            None => server.take()?.served(coll.get().ok()?).map(|s| (s, reduced)),
        };
        Some((coll.coll.take()?, served))
    }
}

impl BlockGather for Gatherer {
    fn gather(&self, name: &str) -> candle_core::Result<GatheredBlock> {
        let u = self.unit(name)?;
        let full = self.fetch(u)?;
        let views = self.views(u, &full)?;
        drop(full); // the views hold its storage
        let params: Vec<Tensor> = views.iter().map(|(_, t)| t.clone()).collect();
        let store = ParamStore::new();
        let vb = ParamBuilder::load(&store, views.into_iter().collect(), self.dtype, &self.device);
        let s = self.shape;
        let block = WanBlock::new(s.dim, s.ffn, s.heads, s.eps, s.text, &vb.pp(name)).map_err(msg)?;
        Ok(GatheredBlock { block, params })
    }

    fn prefetch(&self, name: &str) -> candle_core::Result<()> {
        self.prefetch_unit(self.unit(name)?)
    }

    fn reduce(&self, name: &str, grads: Vec<Option<Tensor>>) -> candle_core::Result<()> {
        self.reduce_unit(self.unit(name)?, grads)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn block_names_are_their_prefixes() {
        assert_eq!(block_of("blocks.3.attn1.to_q.weight"), Some("blocks.3"));
        assert_eq!(block_of("blocks.12.scale_shift_table"), Some("blocks.12"));
        assert_eq!(block_of("mcp_blocks.0.2.ffn.net.2.bias"), Some("mcp_blocks.0.2"));
        assert_eq!(block_of("mcp_hidden_fuser.0.weight"), None);
        assert_eq!(block_of("head.head.weight"), None);
        assert_eq!(block_of("blocks.x.weight"), None);
    }

    /// The tiny model's units: one per block (main and MCP), rest runs in
    /// between, covering every parameter once in flat order.
    #[test]
    fn the_tiny_model_cuts_into_blocks_and_rest_runs() {
        let cfg = ModelConfig::tiny();
        let model = nf_model::WanModel::skeleton(&cfg, DType::F32, &Device::Cpu).unwrap();
        let index = ParamIndex::new(&model.params);
        let units = Units::new(&index);
        let blocks = units.units.iter().filter(|u| u.block).count();
        assert_eq!(blocks, cfg.layers + cfg.mcp.depths * cfg.mcp.blocks_per_depth);
        let rest: Vec<&str> = units.units.iter().filter(|u| !u.block).map(|u| u.name.as_str()).collect();
        assert!(!rest.is_empty() && rest.len() <= 4, "rest units {rest:?}");
        let mut next = 0;
        for u in &units.units {
            assert_eq!(u.entries.start, next, "unit {} starts where the last ended", u.name);
            next = u.entries.end;
            for e in &units.entries[u.entries.clone()] {
                assert_eq!(block_of(&e.name).is_some(), u.block, "{} in unit {}", e.name, u.name);
            }
        }
        assert_eq!(next, index.entries.len());
        assert_eq!(units.lens().iter().sum::<usize>(), index.numel);
        let l = units.layout(3);
        assert_eq!(l.buckets.len(), units.units.len());
    }

    /// The skeleton holds one value per parameter, whatever its shape.
    #[test]
    fn the_skeleton_holds_one_value_per_parameter() {
        let cfg = ModelConfig::tiny();
        let model = nf_model::WanModel::skeleton(&cfg, DType::F32, &Device::Cpu).unwrap();
        let full = nf_model::WanModel::init(&cfg, 0, DType::F32, &Device::Cpu).unwrap();
        assert_eq!(ParamIndex::new(&model.params).fingerprint(), ParamIndex::new(&full.params).fingerprint());
        for (name, v) in model.params.vars() {
            let (st, _) = v.storage_and_layout();
            let held = match &*st {
                candle_core::Storage::Cpu(candle_core::CpuStorage::F32(v)) => v.len(),
                _ => panic!("{name}: f32 CPU storage expected"),
            };
            assert_eq!(held, 1, "{name} {:?}", v.dims());
        }
    }
}
