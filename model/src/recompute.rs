//! Activation recomputation per block (`objective.recompute = "blocks"`,
//! torchtitan's `activation_checkpoint.mode = "full"`).
//!
//! A checkpointed block runs forward once without keeping its graph: only
//! its inputs (hidden states, modulation, text) and output stay alive, not
//! the dozen `(B, L, D)`-sized activations inside it (and the attention
//! statistics). Its node in the autograd graph is one custom op
//! ([`BlockRecompute`]) whose backward runs the block forward again, with
//! the graph this time, and back-propagates through it. The inputs'
//! gradients flow on through the outer graph; the block's parameters are not
//! in the outer graph, so their gradients are collected in a
//! [`RecomputeGrads`] and merged into the outer [`GradStore`] by
//! [`RecomputeGrads::merge_into`] (which `Losses::backward` does: calling
//! `losses.total.backward()` directly would drop them).
//!
//! The recomputed forward is the same sequence of ops on the same values, so
//! the gradients equal the stored-activation ones up to the order in which
//! candle sums a gradient's contributions (tested within float tolerance).
//!
//! Sharded blocks (`parallel.shard = "full"`, ZeRO-3): when the
//! [`RecomputeGrads`] carries a [`BlockGather`], a block's own tensors are
//! shape-only placeholders and its parameters come from the gatherer, by
//! the block's name: all-gathered for the forward (the next block's gather
//! prefetched) and dropped with the forward's activations; gathered again
//! in the op's backward (the previous block's prefetched), recomputed and
//! back-propagated, and the block's parameter gradients handed to
//! [`BlockGather::reduce`] (reduce-scattered: each rank keeps its chunk)
//! before the gathered copy goes. So a rank holds at most the block being
//! computed and the one prefetched. The model never sees a collective:
//! the gatherer is the worker's.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use candle_core::backend::{BackendDevice, BackendStorage};
use candle_core::backprop::GradStore;
use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Storage, Tensor, TensorId, Var};

use crate::layers::{CrossText, GroupMap, RopeTable, TokenMod, WanBlock};
use crate::mask::AttnMask;

/// Gradients of checkpointed blocks' parameters, filled during backward.
/// The released inner backward of a block removes each activation's
/// gradient as it goes, so what its store is left with (and what is kept
/// here) is the block's parameters' gradients only (tested).
///
/// On CUDA the recomputed backward used to grow by about a block's
/// activations per block (`NF_MEM_TRACE=1`, bench/results/h200-2235 and
/// h200-2254): the fused Linear's weight gradient `dyᵀ·x` was stored with
/// its op, holding `x` and `dy` of every Linear until the optimizer took
/// it. Vendored candle now detaches stored gradients
/// (`model/tests/leaf_gradients.rs`); not yet measured on a GPU.
#[derive(Clone)]
pub struct RecomputeGrads(Arc<Mutex<HashMap<TensorId, Tensor>>>, Option<Arc<dyn BlockGather>>, usize);

impl Default for RecomputeGrads {
    fn default() -> Self {
        Self::with_gather(None)
    }
}

impl std::fmt::Debug for RecomputeGrads {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "RecomputeGrads({} held, gathered: {})", self.len(), self.1.is_some())
    }
}

/// A block's full parameters, gathered for one use (`parallel.shard = "full"`).
pub struct GatheredBlock {
    /// The block over the gathered parameters.
    pub block: WanBlock,
    /// Its parameter tensors, in the order [`BlockGather::reduce`] takes
    /// their gradients.
    pub params: Vec<Tensor>,
}

/// Where sharded blocks get their parameters, and where their gradients
/// go (the worker's all-gather and reduce-scatter; see the module docs).
/// Every rank calls these in the same order (the graphs have the same
/// structure), which is what keeps the collectives behind them in step.
pub trait BlockGather: Send + Sync {
    /// Block `name`'s full parameters (waits for them).
    fn gather(&self, name: &str) -> Result<GatheredBlock>;
    /// Starts gathering block `name` for a later [`Self::gather`].
    fn prefetch(&self, name: &str) -> Result<()>;
    /// The final gradients of block `name`'s parameters, aligned with
    /// [`GatheredBlock::params`] (`None`: no gradient).
    fn reduce(&self, name: &str, grads: Vec<Option<Tensor>>) -> Result<()>;
}

impl RecomputeGrads {
    /// A store for a model whose blocks are gathered by `gather` (`None`:
    /// the blocks hold their parameters).
    pub fn with_gather(gather: Option<Arc<dyn BlockGather>>) -> Self {
        Self(Default::default(), gather, 1)
    }

    /// Only every `n`-th block of a stack recomputed (blocks 0, n, 2n, …;
    /// `objective.recompute_every`), the others run with their activations
    /// stored. Gathered (sharded) blocks are all recomputed: `n` must be 1.
    pub fn every(mut self, n: usize) -> Self {
        self.2 = n.max(1);
        self
    }

    /// Whether block `i` of a stack is recomputed.
    pub fn recomputes(&self, i: usize) -> bool {
        i.is_multiple_of(self.2)
    }

    /// The gatherer of sharded blocks, if any.
    pub fn gather(&self) -> Option<&Arc<dyn BlockGather>> {
        self.1.as_ref()
    }

    fn add(&self, id: TensorId, g: &Tensor) -> Result<()> {
        let mut m = self.0.lock().expect("recompute grads poisoned");
        let g = match m.remove(&id) {
            Some(prev) => (prev + g)?,
            None => g.clone(),
        };
        m.insert(id, g);
        Ok(())
    }

    /// Gradients held now.
    pub fn len(&self) -> usize {
        self.0.lock().expect("recompute grads poisoned").len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Moves the collected gradient of `id`, if any, into `grads` (added to
    /// what `grads` holds for it, as [`Self::merge_into`] adds it): what
    /// a backward reporting final gradients does before reporting `id`.
    pub fn move_into(&self, id: TensorId, grads: &mut GradStore) -> Result<()> {
        let taken = self.0.lock().expect("recompute grads poisoned").remove(&id);
        if let Some(g) = taken {
            let g = match grads.get_id(id) {
                Some(prev) => (prev + &g)?,
                None => g,
            };
            grads.insert_id(id, g);
        }
        Ok(())
    }

    /// Adds every collected gradient into `grads` (and empties this store).
    pub fn merge_into(&self, grads: &mut GradStore) -> Result<()> {
        let taken = std::mem::take(&mut *self.0.lock().expect("recompute grads poisoned"));
        for (id, g) in taken {
            let g = match grads.get_id(id) {
                Some(prev) => (prev + &g)?,
                None => g,
            };
            grads.insert_id(id, g);
        }
        Ok(())
    }
}

/// One checkpointed block: `y = block(x, text, m)` as a single autograd
/// node over `(x, m, text)`.
struct BlockRecompute {
    /// The block; with a gatherer, its placeholders (only its name is read).
    block: WanBlock,
    /// The block before this one in its stack (prefetched in backward).
    prev: Option<String>,
    groups: Arc<GroupMap>,
    rope: RopeTable,
    mask: Option<AttnMask>,
    has_text: bool,
    /// The forward result (no graph), copied into the op's output and then
    /// dropped (kept, it would hold every block's output twice).
    out: Mutex<Option<Tensor>>,
    grads: RecomputeGrads,
}

/// A copy of the values `l` addresses in `src`, as a contiguous storage.
fn copy_out<S: BackendStorage<Device = D>, D: BackendDevice<Storage = S>>(src: &S, l: &Layout) -> Result<S> {
    // SAFETY: `alloc_uninit` leaves the l.shape() values unset; `copy_strided_src`
    // right below writes every one of them (destination offset 0, each index of
    // `l`) before `dst` is returned; on its error `dst` is dropped unread.
    let mut dst = unsafe { src.device().alloc_uninit(l.shape(), src.dtype())? };
    src.copy_strided_src(&mut dst, 0, l)?;
    Ok(dst)
}

impl BlockRecompute {
    fn take_out(&self) -> Result<Tensor> {
        match self.out.lock().expect("recompute output poisoned").take() {
            Some(t) => Ok(t),
            None => candle_core::bail!("block recompute: the forward output was already taken"),
        }
    }
}

impl CustomOp3 for BlockRecompute {
    fn name(&self) -> &'static str {
        "nf-block-recompute"
    }

    fn cpu_fwd(
        &self,
        _: &CpuStorage,
        _: &Layout,
        _: &CpuStorage,
        _: &Layout,
        _: &CpuStorage,
        _: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let out = self.take_out()?;
        let (st, l) = out.storage_and_layout();
        match &*st {
            Storage::Cpu(s) => Ok((copy_out(s, l)?, l.shape().clone())),
            _ => candle_core::bail!("block recompute: output is not on the CPU"),
        }
    }

    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        _: &candle_core::CudaStorage,
        _: &Layout,
        _: &candle_core::CudaStorage,
        _: &Layout,
        _: &candle_core::CudaStorage,
        _: &Layout,
    ) -> Result<(candle_core::CudaStorage, Shape)> {
        let out = self.take_out()?;
        let (st, l) = out.storage_and_layout();
        match &*st {
            Storage::Cuda(s) => Ok((copy_out(s, l)?, l.shape().clone())),
            _ => candle_core::bail!("block recompute: output is not on the GPU"),
        }
    }

    fn hidden_vars(&self) -> Vec<TensorId> {
        if self.grads.gather().is_some() {
            return vec![]; // gathered per use: not the outer graph's variables
        }
        self.block.tensors().into_iter().map(Tensor::id).collect()
    }

    fn bwd(
        &self,
        x: &Tensor,
        m: &Tensor,
        text: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        crate::memtrace(x.device(), "recompute backward, start");
        let x = Var::from_tensor(&x.detach())?;
        let m = Var::from_tensor(&m.detach())?;
        let text_var = if self.has_text { Some(Var::from_tensor(&text.detach())?) } else { None };
        let tm = TokenMod::new(m.as_tensor().clone(), self.groups.clone());
        let text = text_var.as_ref().map(|t| CrossText::Raw(t.as_tensor()));
        let gathered = match self.grads.gather() {
            Some(gth) => {
                let b = gth.gather(self.block.name())?;
                if let Some(p) = &self.prev {
                    gth.prefetch(p)?;
                }
                Some(b)
            }
            None => None,
        };
        let block = gathered.as_ref().map_or(&self.block, |b| &b.block);
        let (y, _) = block.forward(x.as_tensor(), text, &tm, &self.rope, self.mask.as_ref(), None, None)?;
        // d/dy Σ(y ⊙ grad) = grad exactly: the block's backward sees the outer gradient
        crate::memtrace(x.device(), "recompute backward, block forward again");
        let mut g = (y * grad.detach())?.sum_all()?.backward_release()?;
        crate::memtrace(x.device(), "recompute backward, block backward");
        let gx = g.remove(x.as_tensor());
        let gm = g.remove(m.as_tensor());
        let gt = text_var.as_ref().and_then(|t| g.remove(t.as_tensor()));
        if let (Some(gth), Some(b)) = (self.grads.gather(), gathered) {
            // final: a block's parameters serve this one node
            let grads = b.params.iter().map(|p| g.remove(p)).collect();
            drop(g);
            gth.reduce(self.block.name(), grads)?;
            return Ok((gx, gm, gt));
        }
        // what is left are the block's parameters
        for &id in g.get_ids() {
            self.grads.add(id, g.get_id(id).expect("an id the store listed"))?;
        }
        Ok((gx, gm, gt))
    }
}

/// How one block is checkpointed: where its parameters' gradients go, and
/// the names of its neighbours in the stack (what a sharded block's
/// gathers prefetch: the next during the forward, the previous during the
/// backward).
#[derive(Clone, Copy, Debug)]
pub struct Checkpoint<'a> {
    pub grads: &'a RecomputeGrads,
    pub next: Option<&'a str>,
    pub prev: Option<&'a str>,
}

/// `block(x, text, m)` with its activations recomputed in backward; the
/// parameters' gradients go to `ck.grads` (or, sharded, to its gatherer).
pub fn checkpointed_block(
    block: &WanBlock,
    x: &Tensor,
    text: Option<&Tensor>,
    m: &TokenMod,
    rope: &RopeTable,
    mask: Option<&AttnMask>,
    ck: Checkpoint<'_>,
) -> Result<Tensor> {
    let grads = ck.grads;
    // sharded: the block's parameters for this forward only (dropped with it)
    let gathered = match grads.gather() {
        Some(gth) => {
            let b = gth.gather(block.name())?;
            if let Some(n) = ck.next {
                gth.prefetch(n)?;
            }
            Some(b)
        }
        None => None,
    };
    let detached_text = text.map(|t| t.detach());
    let (out, _) = gathered.as_ref().map_or(block, |b| &b.block).forward(
        &x.detach(),
        detached_text.as_ref().map(CrossText::Raw),
        &TokenMod::new(m.m.detach(), m.groups.clone()),
        rope,
        mask,
        None,
        None,
    )?;
    let out = out.detach();
    drop(gathered);
    let dummy;
    let t3 = match text {
        Some(t) => t,
        None => {
            dummy = Tensor::zeros(1, x.dtype(), x.device())?;
            &dummy
        }
    };
    let op = BlockRecompute {
        block: block.clone(),
        prev: ck.prev.map(str::to_string),
        groups: m.groups.clone(),
        rope: rope.clone(),
        mask: mask.cloned(),
        has_text: text.is_some(),
        out: Mutex::new(Some(out)),
        grads: grads.clone(),
    };
    x.apply_op3_arc(&m.m, t3, Arc::new(Box::new(op)))
}
