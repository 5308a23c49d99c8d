//! Compact per-token modulation and the token → group map.
//!
//! Every token of a training sequence takes its timestep from its latent
//! frame, so the `(B, L, 6, D)` per-token modulation of Wan is stored per
//! *group* of consecutive tokens that share a timestep: `m (B, G, 6, D)` with
//! the groups' token counts (`runs`). For the small preset that is 32 groups
//! instead of 2176 tokens. Kernels index the groups directly; the composite
//! path expands per token.

use std::sync::{Arc, OnceLock};

use candle_core::{DType, Device, Result, Tensor};

/// Token ranges of the groups of a sequence, with device copies made once.
#[derive(Debug)]
pub struct GroupMap {
    /// Tokens per group, in sequence order.
    pub runs: Vec<usize>,
    device: Device,
    row_group: OnceLock<Tensor>,
    group_start: OnceLock<Tensor>,
}

impl GroupMap {
    pub fn new(runs: Vec<usize>, device: &Device) -> Arc<Self> {
        Arc::new(Self { runs, device: device.clone(), row_group: OnceLock::new(), group_start: OnceLock::new() })
    }

    pub fn groups(&self) -> usize {
        self.runs.len()
    }

    /// Sequence length L.
    pub fn len(&self) -> usize {
        self.runs.iter().sum()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// `(L,)` u32: the group of each token.
    pub fn row_group(&self) -> Result<&Tensor> {
        if let Some(t) = self.row_group.get() {
            return Ok(t);
        }
        let mut v = Vec::with_capacity(self.len());
        for (g, &r) in self.runs.iter().enumerate() {
            v.extend(std::iter::repeat_n(g as u32, r));
        }
        let n = v.len();
        let t = Tensor::from_vec(v, n, &self.device)?;
        Ok(self.row_group.get_or_init(|| t))
    }

    /// `(G + 1,)` u32: first token of each group, then L.
    pub fn group_start(&self) -> Result<&Tensor> {
        if let Some(t) = self.group_start.get() {
            return Ok(t);
        }
        let mut v = vec![0u32];
        for &r in &self.runs {
            v.push(v.last().unwrap() + r as u32);
        }
        let n = v.len();
        let t = Tensor::from_vec(v, n, &self.device)?;
        Ok(self.group_start.get_or_init(|| t))
    }
}

/// The time projection of a sequence, per group: `m (B, G, 6, D)`.
#[derive(Clone, Debug)]
pub struct TokenMod {
    pub m: Tensor,
    pub groups: Arc<GroupMap>,
    /// `m` in f32, made once for every block that reads it ([`BlockMod::new`]).
    f32: OnceLock<Tensor>,
}

impl TokenMod {
    pub fn new(m: Tensor, groups: Arc<GroupMap>) -> Self {
        Self { m, groups, f32: OnceLock::new() }
    }

    /// Groups of `per_group` tokens each from per-group rows `m (B, G, 6, D)`.
    pub fn uniform(m: Tensor, per_group: usize) -> Result<Self> {
        let g = m.dims()[1];
        let dev = m.device().clone();
        Ok(Self::new(m, GroupMap::new(vec![per_group; g], &dev)))
    }

    /// Concatenation in sequence order (a new group map).
    pub fn cat(parts: &[&TokenMod]) -> Result<Self> {
        let m = Tensor::cat(&parts.iter().map(|p| p.m.clone()).collect::<Vec<_>>(), 1)?;
        let runs = parts.iter().flat_map(|p| p.groups.runs.iter().copied()).collect();
        let dev = m.device().clone();
        Ok(Self::new(m, GroupMap::new(runs, &dev)))
    }

    /// Groups `g0..g0+n` (a sub-sequence made of whole groups).
    pub fn narrow_groups(&self, g0: usize, n: usize) -> Result<Self> {
        let dev = self.m.device().clone();
        Ok(Self::new(self.m.narrow(1, g0, n)?, GroupMap::new(self.groups.runs[g0..g0 + n].to_vec(), &dev)))
    }

    /// Same groups and token layout as `other` (shares its device map).
    pub fn with_groups_of(m: Tensor, other: &TokenMod) -> Self {
        Self::new(m, other.groups.clone())
    }

    /// `m` in f32 (a cast made at the first call; every block of a stack
    /// reads the same one: one cast a pass instead of one a block).
    pub fn m_f32(&self) -> Result<&Tensor> {
        if let Some(t) = self.f32.get() {
            return Ok(t);
        }
        let t = self.m.to_dtype(DType::F32)?;
        Ok(self.f32.get_or_init(|| t))
    }

    /// The per-token form `(B, L, 6, D)`.
    pub fn per_token(&self) -> Result<Tensor> {
        self.m.index_select(self.groups.row_group()?, 1)
    }
}

/// A block's modulation `e = table + m`, per group, f32: what the fused
/// kernels read (slot 0..5 = shift, scale, gate, c_shift, c_scale, c_gate).
#[derive(Clone, Debug)]
pub struct BlockMod {
    pub e: Tensor,
    pub groups: Arc<GroupMap>,
    per_token: OnceLock<Tensor>,
}

impl BlockMod {
    /// `table (1, 6, D)` in any dtype (cast here) or, packed once by a
    /// rollout, `(1, 1, 6, D)` f32 ([`crate::layers::BlockConsts`]).
    pub fn new(m: &TokenMod, table: &Tensor) -> Result<Self> {
        let (_, _, six, d) = m.m.dims4()?;
        let t = table.to_dtype(DType::F32)?.reshape((1, 1, six, d))?;
        let e = m.m_f32()?.broadcast_add(&t)?.contiguous()?; // (B, G, 6, D)
        Ok(Self { e, groups: m.groups.clone(), per_token: OnceLock::new() })
    }

    /// A modulation already combined, `e (B, G, S, D)` f32 with `S` slots
    /// (the head's two: shift, scale; [`crate::ops::ln_modulate_mod`] pads
    /// them to the fused kernel's six).
    pub fn from_e(e: Tensor, groups: Arc<GroupMap>) -> Self {
        Self { e, groups, per_token: OnceLock::new() }
    }

    /// Slot `i` per token, `(B, L, D)` (composite path).
    pub fn slot(&self, i: usize) -> Result<Tensor> {
        let pt = match self.per_token.get() {
            Some(t) => t,
            None => {
                let t = self.e.index_select(self.groups.row_group()?, 1)?; // (B, L, 6, D)
                self.per_token.get_or_init(|| t)
            }
        };
        pt.narrow(2, i, 1)?.squeeze(2)
    }
}
