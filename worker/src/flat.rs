//! Parameters and gradients as one flat f32 space in sorted-name order.

use std::collections::HashMap;

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor};
use nf_model::ParamStore;
use sha2::{Digest, Sha256};

use crate::parallel::FlatLayout;

/// Where each parameter lives in the flat space.
#[derive(Clone, Debug, PartialEq)]
pub struct ParamEntry {
    pub name: String,
    pub shape: Vec<usize>,
    pub offset: usize,
    pub numel: usize,
}

/// The flat layout of a model's parameters (sorted by name).
#[derive(Clone, Debug)]
pub struct ParamIndex {
    pub entries: Vec<ParamEntry>,
    pub numel: usize,
    store: ParamStore,
}

impl ParamIndex {
    pub fn new(store: &ParamStore) -> Self {
        let mut entries = vec![];
        let mut offset = 0;
        for (name, var) in store.vars() {
            let numel = var.elem_count();
            entries.push(ParamEntry { name, shape: var.dims().to_vec(), offset, numel });
            offset += numel;
        }
        Self { entries, numel: offset, store: store.clone() }
    }

    /// SHA-256 of every name and shape: two runs can share optimizer state iff equal.
    pub fn fingerprint(&self) -> String {
        let mut h = Sha256::new();
        for e in &self.entries {
            h.update(e.name.as_bytes());
            h.update(format!("{:?};", e.shape).as_bytes());
        }
        hex::encode(h.finalize())
    }

    /// Current values as one f32 tensor `(N,)` on `device`.
    pub fn values(&self, device: &Device) -> candle_core::Result<Tensor> {
        let parts = self
            .store
            .vars()
            .into_iter()
            .map(|(_, v)| v.as_tensor().detach().to_dtype(DType::F32)?.flatten_all()?.to_device(device))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Tensor::cat(&parts, 0)
    }

    /// Gradients as flat f32 buckets (each padded to `bucket.padded` with
    /// zeros). A parameter without a gradient (e.g. an MCP depth whose frames
    /// were all padding this step) contributes zeros.
    pub fn gradient_buckets(&self, grads: &GradStore, layout: &FlatLayout, device: &Device) -> candle_core::Result<Vec<Tensor>> {
        let vars = self.store.vars();
        let mut flat_parts = Vec::with_capacity(vars.len());
        for ((_, var), e) in vars.iter().zip(&self.entries) {
            let g = match grads.get(var.as_tensor()) {
                Some(g) => g.to_dtype(DType::F32)?.flatten_all()?,
                None => Tensor::zeros(e.numel, DType::F32, device)?,
            };
            flat_parts.push(g);
        }
        let flat = Tensor::cat(&flat_parts, 0)?; // (N,)
        split_buckets(&flat, layout)
    }

    /// Writes the flat f32 values `(N,)` into the parameters (cast to their dtype).
    pub fn assign(&self, flat: &Tensor) -> candle_core::Result<()> {
        for ((_, var), e) in self.store.vars().iter().zip(&self.entries) {
            let v = flat.narrow(0, e.offset, e.numel)?.reshape(e.shape.as_slice())?.to_dtype(var.dtype())?;
            var.set(&v)?;
        }
        Ok(())
    }

    /// Named tensors (f32, on CPU) from flat values, for saving.
    pub fn named(&self, flat: &Tensor) -> candle_core::Result<HashMap<String, Tensor>> {
        let flat = flat.to_device(&Device::Cpu)?;
        self.entries
            .iter()
            .map(|e| Ok((e.name.clone(), flat.narrow(0, e.offset, e.numel)?.reshape(e.shape.as_slice())?)))
            .collect()
    }
}

/// `Σ t²` over every element of `t` (f32), as f64. Candle's CUDA `sum_all`
/// reduces with a single thread block (one SM): squared norms of the flat
/// gradient took ~0.1 s for 2.4 G elements on an H200. Rows of 2¹⁶ are
/// summed in parallel first, then their sums; the order is fixed, so the
/// result is the same bit for bit on every run of a shape.
pub fn sumsq(t: &Tensor) -> candle_core::Result<f64> {
    const COLS: usize = 1 << 16;
    let t = t.flatten_all()?;
    let n = t.elem_count();
    let rows = n / COLS;
    let mut parts = Vec::with_capacity(2);
    if rows > 0 {
        parts.push(t.narrow(0, 0, rows * COLS)?.reshape((rows, COLS))?.sqr()?.sum(1)?);
    }
    if n > rows * COLS || n == 0 {
        parts.push(t.narrow(0, rows * COLS, n - rows * COLS)?.sqr()?.sum_keepdim(0)?);
    }
    Tensor::cat(&parts, 0)?.sum_all()?.to_dtype(DType::F64)?.to_scalar::<f64>()
}

/// Splits a flat `(N,)` tensor into the layout's padded buckets.
pub fn split_buckets(flat: &Tensor, layout: &FlatLayout) -> candle_core::Result<Vec<Tensor>> {
    layout
        .buckets
        .iter()
        .map(|b| {
            let part = flat.narrow(0, b.start, b.len)?;
            if b.padded > b.len {
                Tensor::cat(&[part, Tensor::zeros(b.padded - b.len, DType::F32, flat.device())?], 0)
            } else {
                Ok(part)
            }
        })
        .collect()
}

/// Joins padded buckets back into the flat `(N,)` tensor.
pub fn join_buckets(buckets: &[Tensor], layout: &FlatLayout) -> candle_core::Result<Tensor> {
    let parts = buckets
        .iter()
        .zip(&layout.buckets)
        .map(|(t, b)| t.narrow(0, 0, b.len))
        .collect::<candle_core::Result<Vec<_>>>()?;
    Tensor::cat(&parts, 0)
}

/// Rank `r`'s shard of a flat `(N,)` tensor: chunk r of every padded bucket, concatenated.
pub fn shard_of(flat: &Tensor, layout: &FlatLayout, r: usize) -> candle_core::Result<Tensor> {
    let buckets = split_buckets(flat, layout)?;
    let parts = buckets
        .iter()
        .enumerate()
        .map(|(b, t)| t.narrow(0, r * layout.chunk(b), layout.chunk(b)))
        .collect::<candle_core::Result<Vec<_>>>()?;
    Tensor::cat(&parts, 0)
}

/// Reassembles the flat `(N,)` tensor from every rank's shard (rank order).
pub fn unshard(shards: &[Tensor], layout: &FlatLayout) -> candle_core::Result<Tensor> {
    let mut buckets = vec![];
    let mut off = 0;
    for b in 0..layout.buckets.len() {
        let k = layout.chunk(b);
        let chunks = shards.iter().map(|s| s.narrow(0, off, k)).collect::<candle_core::Result<Vec<_>>>()?;
        buckets.push(Tensor::cat(&chunks, 0)?);
        off += k;
    }
    join_buckets(&buckets, layout)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sumsq_matches_a_plain_sum_on_every_size() {
        for n in [0usize, 1, 5, (1 << 16) - 1, 1 << 16, (1 << 16) * 3 + 7] {
            let v: Vec<f32> = (0..n).map(|i| ((i % 97) as f32 - 48.0) / 17.0).collect();
            let want: f64 = v.iter().map(|&x| x as f64 * x as f64).sum();
            let got = sumsq(&Tensor::new(v.as_slice(), &Device::Cpu).unwrap()).unwrap();
            assert!((got - want).abs() <= 1e-5 * want.max(1.0), "n = {n}: {got} vs {want}");
        }
    }

    #[test]
    fn shard_and_unshard_round_trip() {
        let n = 23;
        let layout = FlatLayout::new(n, 7, 3).unwrap();
        let flat = Tensor::arange(0f32, n as f32, &Device::Cpu).unwrap();
        let shards: Vec<Tensor> = (0..3).map(|r| shard_of(&flat, &layout, r).unwrap()).collect();
        assert!(shards.iter().all(|s| s.elem_count() == layout.shard_len()));
        let back = unshard(&shards, &layout).unwrap();
        assert_eq!(back.to_vec1::<f32>().unwrap(), flat.to_vec1::<f32>().unwrap());
        let b = split_buckets(&flat, &layout).unwrap();
        assert_eq!(join_buckets(&b, &layout).unwrap().to_vec1::<f32>().unwrap(), flat.to_vec1::<f32>().unwrap());
    }
}
