//! Parameters and gradients as one flat f32 space, in reverse execution
//! order ([`crate::order`]: the order the backward makes gradients final,
//! so consecutive buckets become final one after another) unless a
//! [`FlatOrder`] says otherwise (an old checkpoint's sorted-name layout,
//! converted by name with [`reorder`]).

use std::collections::HashMap;

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor, Var};
use nf_model::ParamStore;
use sha2::{Digest, Sha256};

use crate::order::{sort_names, FlatOrder};
use crate::parallel::FlatLayout;

mod ops;
pub use ops::{bucket_chunks, join_buckets, shard_of, split_buckets, sumsq, sumsq_parts, unshard};

/// Where each parameter lives in the flat space.
#[derive(Clone, Debug, PartialEq)]
pub struct ParamEntry {
    pub name: String,
    pub shape: Vec<usize>,
    pub offset: usize,
    pub numel: usize,
}

/// The flat layout of a model's parameters (in [`Self::order`]).
#[derive(Clone, Debug)]
pub struct ParamIndex {
    pub entries: Vec<ParamEntry>,
    pub numel: usize,
    /// How `entries` are ordered.
    pub order: FlatOrder,
    /// The parameters, in `entries` order: handles sharing their storage
    /// (a model's store only gains parameters while it is built, so these
    /// stay its parameters). Taken once — listing the store clones every
    /// name, and the optimizer phase looked parameters up once per bucket.
    vars: Vec<Var>,
}

impl ParamIndex {
    /// The trainer's layout of `store`: reverse execution order ([`FlatOrder::Backward`]).
    pub fn new(store: &ParamStore) -> Self {
        Self::with_order(store, FlatOrder::default())
    }

    /// `store`'s parameters laid out in `order`.
    pub fn with_order(store: &ParamStore, order: FlatOrder) -> Self {
        let mut by_name: HashMap<String, Var> = store.vars().into_iter().collect();
        let mut names: Vec<String> = by_name.keys().cloned().collect();
        sort_names(&mut names, order);
        let (mut entries, mut vars) = (vec![], vec![]);
        let mut offset = 0;
        for name in names {
            let var = by_name.remove(&name).expect("a listed name");
            let numel = var.elem_count();
            entries.push(ParamEntry { name, shape: var.dims().to_vec(), offset, numel });
            vars.push(var);
            offset += numel;
        }
        Self { entries, numel: offset, order, vars }
    }

    /// The same parameters laid out in `order`.
    pub fn in_order(&self, order: FlatOrder) -> Self {
        let mut by_name: HashMap<&str, (&ParamEntry, &Var)> =
            self.entries.iter().zip(&self.vars).map(|(e, v)| (e.name.as_str(), (e, v))).collect();
        let mut names: Vec<String> = self.entries.iter().map(|e| e.name.clone()).collect();
        sort_names(&mut names, order);
        let (mut entries, mut vars) = (vec![], vec![]);
        let mut offset = 0;
        for name in names {
            let (e, v) = by_name.remove(name.as_str()).expect("a listed name");
            entries.push(ParamEntry { offset, ..e.clone() });
            vars.push(v.clone());
            offset += e.numel;
        }
        Self { entries, numel: offset, order, vars }
    }

    /// SHA-256 of every name and shape, in sorted-name order whatever the
    /// flat order (so a checkpoint of another [`FlatOrder`] still matches,
    /// and is converted): two runs can share optimizer state iff equal.
    pub fn fingerprint(&self) -> String {
        let mut sorted: Vec<&ParamEntry> = self.entries.iter().collect();
        sorted.sort_by(|a, b| a.name.cmp(&b.name));
        let mut h = Sha256::new();
        for e in sorted {
            h.update(e.name.as_bytes());
            h.update(format!("{:?};", e.shape).as_bytes());
        }
        hex::encode(h.finalize())
    }

    /// Current values as one f32 tensor `(N,)` on `device`.
    pub fn values(&self, device: &Device) -> candle_core::Result<Tensor> {
        Tensor::cat(
            &self
                .value_parts()
                .iter()
                .map(|t| t.to_dtype(DType::F32)?.flatten_all()?.to_device(device))
                .collect::<candle_core::Result<Vec<_>>>()?,
            0,
        )
    }

    /// The parameters' values in flat order, as they are (no copy): what
    /// [`crate::optim::AdamW::from_parts`] builds its master from.
    pub fn value_parts(&self) -> Vec<Tensor> {
        self.vars.iter().map(|v| v.as_tensor().detach()).collect()
    }

    /// Moves the gradients out of `grads` into flat f32 buckets (each padded
    /// to `bucket.padded` with zeros), one bucket at a time: a gradient
    /// leaves the store as soon as its last value is copied, so the store and
    /// the buckets together hold about one gradient's worth of memory, not
    /// the three copies a whole-length concatenation and split made (the
    /// reason two small-preset CPU ranks did not fit 24 GiB). A parameter
    /// without a gradient (e.g. an MCP depth whose frames were all padding
    /// this step) contributes zeros.
    pub fn take_gradient_buckets(
        &self,
        grads: &mut GradStore,
        layout: &FlatLayout,
        device: &Device,
    ) -> candle_core::Result<Vec<Tensor>> {
        (0..layout.buckets.len()).map(|b| self.take_gradient_bucket(grads, layout, b, device)).collect()
    }

    /// Bucket `b` of the gradients in `grads` as a new flat f32 tensor
    /// (padded with zeros); a gradient leaves the store once its last value
    /// is in a taken bucket.
    pub fn take_gradient_bucket(
        &self,
        grads: &mut GradStore,
        layout: &FlatLayout,
        b: usize,
        device: &Device,
    ) -> candle_core::Result<Tensor> {
        let bucket = self.gradient_bucket(grads, layout, b, device)?;
        let bk = &layout.buckets[b];
        for (i, e) in self.entries_in(bk.start, bk.start + bk.len) {
            if e.offset + e.numel <= bk.start + bk.len {
                grads.remove(self.vars[i].as_tensor());
            }
        }
        Ok(bucket)
    }

    /// Bucket `b` of the gradients in `grads` as a new flat f32 tensor
    /// (padded with zeros), leaving the store as it is.
    pub fn gradient_bucket(
        &self,
        grads: &GradStore,
        layout: &FlatLayout,
        b: usize,
        device: &Device,
    ) -> candle_core::Result<Tensor> {
        let (bucket, view) = self.gradient_bucket_view(grads, layout, b, device)?;
        // the bucket must not alias a gradient; candle's `copy` of a view
        // clones the whole storage behind it, `force_contiguous` only the view
        if view {
            bucket.force_contiguous()
        } else {
            Ok(bucket)
        }
    }

    /// For each non-empty parameter, in layout order: its tensor id and the
    /// buckets its values fall in (`first..=last`).
    pub fn bucket_spans(&self, layout: &FlatLayout) -> Vec<(candle_core::TensorId, usize, usize)> {
        self.entries
            .iter()
            .zip(&self.vars)
            .filter(|(e, _)| e.numel > 0)
            .map(|(e, v)| (v.as_tensor().id(), layout.bucket_of(e.offset), layout.bucket_of(e.offset + e.numel - 1)))
            .collect()
    }

    /// Bucket `b` of the gradients in `grads`, flat f32 and padded with zeros
    /// (only this bucket's values are converted), and whether it is a view
    /// of an f32 gradient rather than a new tensor.
    fn gradient_bucket_view(
        &self,
        grads: &GradStore,
        layout: &FlatLayout,
        b: usize,
        device: &Device,
    ) -> candle_core::Result<(Tensor, bool)> {
        let bk = &layout.buckets[b];
        let mut parts = self.gradient_parts(grads, layout, b, device)?;
        // to_dtype of an f32 gradient is the same storage (a fresh zeros part copies needlessly, harmlessly)
        let view = parts.len() == 1 && parts[0].dtype() == DType::F32 && bk.padded == bk.len;
        for p in parts.iter_mut() {
            *p = p.to_dtype(DType::F32)?;
        }
        if bk.padded > bk.len {
            parts.push(Tensor::zeros(bk.padded - bk.len, DType::F32, device)?);
        }
        match parts.len() {
            1 => Ok((parts.pop().expect("one part"), view)),
            _ => Ok((Tensor::cat(&parts, 0)?, false)),
        }
    }

    /// Bucket `b`'s values of the gradients in `grads`, parameter by
    /// parameter in layout order: flat views of the gradients as they are
    /// (any dtype, nothing copied), zeros (its dtype) for a parameter without one.
    pub fn gradient_parts(
        &self,
        grads: &GradStore,
        layout: &FlatLayout,
        b: usize,
        device: &Device,
    ) -> candle_core::Result<Vec<Tensor>> {
        self.bucket_parts(layout, b, device, |i| {
            grads.get(self.vars[i].as_tensor()).map(|g| g.flatten_all()).transpose()
        })
    }

    /// Bucket `b`'s values, parameter by parameter in layout order, cut from
    /// `flat(i)`, parameter `i`'s flat gradient; zeros for one without.
    fn bucket_parts(
        &self,
        layout: &FlatLayout,
        b: usize,
        device: &Device,
        flat: impl Fn(usize) -> candle_core::Result<Option<Tensor>>,
    ) -> candle_core::Result<Vec<Tensor>> {
        let bk = &layout.buckets[b];
        let (start, end) = (bk.start, bk.start + bk.len);
        self.entries_in(start, end)
            .map(|(i, e)| {
                let (a, z) = (start.max(e.offset), end.min(e.offset + e.numel));
                match flat(i)? {
                    Some(g) => g.narrow(0, a - e.offset, z - a),
                    // in the parameter's dtype, as a gradient would be: one dtype for the multi-tensor kernels
                    None => Tensor::zeros(z - a, self.vars[i].dtype(), device),
                }
            })
            .collect()
    }

    /// The non-empty parameters with values in `start..end`, with their index.
    fn entries_in(&self, start: usize, end: usize) -> impl Iterator<Item = (usize, &ParamEntry)> {
        let first = self.entries.partition_point(|e| e.offset + e.numel <= start);
        self.entries[first..]
            .iter()
            .enumerate()
            .map(move |(i, e)| (first + i, e))
            .take_while(move |(_, e)| e.offset < end)
            .filter(|(_, e)| e.numel > 0)
    }

    /// Moves every gradient of these parameters out of `grads` as
    /// [`GradientParts`]: each bucket's [`Self::gradient_parts`], in order,
    /// a strided one copied as it leaves the store (backward stores them
    /// contiguous — the vendored `accumulate` — so only a gradient put there
    /// otherwise is), once for both the norm and the step.
    pub fn take_gradient_parts(
        &self,
        grads: &mut GradStore,
        layout: &FlatLayout,
        device: &Device,
    ) -> candle_core::Result<GradientParts> {
        let mut strided = (0, 0);
        let mut flat = Vec::with_capacity(self.vars.len());
        for (var, e) in self.vars.iter().zip(&self.entries) {
            flat.push(match grads.remove(var.as_tensor()) {
                Some(g) if e.numel > 0 => {
                    if !g.is_contiguous() {
                        strided = (strided.0 + 1, strided.1 + e.numel);
                    }
                    Some(g.flatten_all()?)
                }
                _ => None,
            });
        }
        let (mut parts, mut per_bucket) = (vec![], Vec::with_capacity(layout.buckets.len()));
        for b in 0..layout.buckets.len() {
            let bucket = self.bucket_parts(layout, b, device, |i| Ok(flat[i].clone()))?;
            per_bucket.push(bucket.len());
            parts.extend(bucket);
        }
        Ok(GradientParts { parts, per_bucket, strided })
    }

    /// Writes full-length padded buckets (e.g. all-gathered parameters) into
    /// the parameters, without joining them into one flat tensor first.
    pub fn assign_buckets(&self, buckets: &[Tensor], layout: &FlatLayout) -> candle_core::Result<()> {
        let mut b = 0;
        for (var, e) in self.vars.iter().zip(&self.entries) {
            if e.numel == 0 {
                continue;
            }
            let mut parts = vec![];
            let (end, mut pos) = (e.offset + e.numel, e.offset);
            while pos < end {
                let bk = &layout.buckets[b];
                let k = (bk.start + bk.len).min(end) - pos;
                parts.push(buckets[b].narrow(0, pos - bk.start, k)?);
                pos += k;
                if pos == bk.start + bk.len {
                    b += 1;
                }
            }
            let v = if parts.len() == 1 { parts.pop().expect("one part") } else { Tensor::cat(&parts, 0)? };
            var.set(&v.reshape(e.shape.as_slice())?.to_dtype(var.dtype())?)?;
        }
        Ok(())
    }

    /// Whether every parameter is f32 (then the parameters themselves hold
    /// the master values exactly, and no separate full copy need be kept).
    pub fn all_f32(&self) -> bool {
        self.vars.iter().all(|v| v.dtype() == DType::F32)
    }

    /// The non-empty parameters and the flat offsets of their values, in order.
    pub fn slots(&self) -> (Vec<&Tensor>, Vec<usize>) {
        self.vars.iter().zip(&self.entries).filter(|(_, e)| e.numel > 0).map(|(v, e)| (v.as_tensor(), e.offset)).unzip()
    }

    /// Writes the flat f32 values `(N,)` into the parameters (cast to their dtype).
    pub fn assign(&self, flat: &Tensor) -> candle_core::Result<()> {
        #[cfg(feature = "cuda")]
        if nf_model::cuda::enabled_for(flat) {
            if nf_model::cuda::multi::enabled() {
                // one launch for every parameter
                let (params, offs) = self.slots();
                if nf_model::cuda::multi::cast_into_parts(&params, &offs, flat)? {
                    return Ok(());
                }
            }
            // converted in place by one kernel per parameter (to_dtype + set made two passes)
            for (var, e) in self.vars.iter().zip(&self.entries) {
                if e.numel > 0 {
                    var.as_tensor()
                        .inplace_op2(&flat.narrow(0, e.offset, e.numel)?, &nf_model::cuda::fused::CastInto)?;
                }
            }
            return Ok(());
        }
        for (var, e) in self.vars.iter().zip(&self.entries) {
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

/// Flat values `(N,)` laid out as `from` is, laid out as `to` is instead:
/// each parameter's values moved by name (the same parameters, in another
/// [`FlatOrder`]: an old checkpoint's optimizer state into this run's).
pub fn reorder(flat: &Tensor, from: &ParamIndex, to: &ParamIndex) -> candle_core::Result<Tensor> {
    if flat.elem_count() != from.numel || from.numel != to.numel {
        candle_core::bail!(
            "reordering {} flat values from a layout of {} to one of {}",
            flat.elem_count(),
            from.numel,
            to.numel
        );
    }
    let at: HashMap<&str, &ParamEntry> = from.entries.iter().map(|e| (e.name.as_str(), e)).collect();
    let parts = to
        .entries
        .iter()
        .filter(|e| e.numel > 0)
        .map(|e| match at.get(e.name.as_str()) {
            Some(f) if f.numel == e.numel => flat.narrow(0, f.offset, f.numel),
            Some(f) => candle_core::bail!("{}: {} values in one layout, {} in the other", e.name, f.numel, e.numel),
            None => candle_core::bail!("{}: not in the layout reordered from", e.name),
        })
        .collect::<candle_core::Result<Vec<_>>>()?;
    if parts.is_empty() {
        return Ok(flat.clone());
    }
    Tensor::cat(&parts, 0)
}

/// Bytes of the storages behind `tensors`, each storage counted once
/// however many tensors view it (a view or a broadcast holds its storage's
/// size, not its shape's): what a rank really keeps.
pub fn storage_bytes<'a>(tensors: impl IntoIterator<Item = &'a Tensor>) -> usize {
    let mut seen = std::collections::HashSet::new();
    let mut bytes = 0;
    for t in tensors {
        let (st, _) = t.storage_and_layout();
        if !seen.insert(&*st as *const candle_core::Storage as usize) {
            continue;
        }
        use candle_core::CpuStorage as C;
        bytes += match &*st {
            candle_core::Storage::Cpu(c) => match c {
                C::F32(v) => 4 * v.len(),
                C::F64(v) => 8 * v.len(),
                C::BF16(v) => 2 * v.len(),
                C::F16(v) => 2 * v.len(),
                C::U8(v) => v.len(),
                C::U32(v) => 4 * v.len(),
                C::I64(v) => 8 * v.len(),
                _ => t.dtype().size_in_bytes() * t.elem_count(),
            },
            // a device storage's length is not exposed: the tensor's own
            _ => t.dtype().size_in_bytes() * t.elem_count(),
        };
    }
    bytes
}

/// A world of one's gradients out of candle's store, as its optimizer
/// phase reads them ([`ParamIndex::take_gradient_parts`]): every bucket's
/// values parameter by parameter (flat, contiguous, in the gradients' own
/// dtype — no f32 copy — and zeros for a parameter without a gradient),
/// taken once for both the norm and the step.
pub struct GradientParts {
    /// Every bucket's parts, in layout order.
    pub parts: Vec<Tensor>,
    /// How many of `parts` each bucket has.
    pub per_bucket: Vec<usize>,
    /// The gradients that were strided views (copied when taken), and their values.
    pub strided: (usize, usize),
}

impl GradientParts {
    /// The squared L2 norm: [`sumsq_parts`] of the parts, in order (the same
    /// bits on every run; not necessarily the bits of the buckets' own norm,
    /// whose rows cut across parameters).
    pub fn sumsq(&self) -> candle_core::Result<f64> {
        sumsq_parts(&self.parts)
    }

    /// The parts of each bucket, in order.
    pub fn buckets(&self) -> impl Iterator<Item = &[Tensor]> {
        self.per_bucket.iter().scan(0, |at, &k| {
            let b = &self.parts[*at..*at + k];
            *at += k;
            Some(b)
        })
    }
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

    /// Five parameters (one without a gradient) in buckets of 7 that cut
    /// through them, padded for world 3.
    fn toy() -> (ParamIndex, Vec<Tensor>, FlatLayout) {
        use nf_model::params::{Init, ParamBuilder};
        let store = ParamStore::new();
        let pb = ParamBuilder::init(&store, 3, DType::F32, &Device::Cpu);
        let shapes: [(&str, &[usize]); 5] = [("a", &[2, 3]), ("b", &[5]), ("c", &[1]), ("d", &[3, 4]), ("e", &[2])];
        let ts: Vec<Tensor> = shapes.iter().map(|(n, s)| pb.get(s, n, Init::Normal(1.0)).unwrap()).collect();
        let index = ParamIndex::new(&store);
        let layout = FlatLayout::new(index.numel, 7, 3).unwrap();
        (index, ts, layout)
    }

    /// A strided gradient in the store (candle's `accumulate` makes the ones
    /// backward stores contiguous; this one is put there as a transpose
    /// view) is taken as its values in row-major order and counted, and the
    /// parts of every bucket add up to the bucket.
    #[test]
    fn taken_gradient_parts_hold_strided_gradients_in_order() {
        let (index, ts, layout) = toy();
        let c = Tensor::arange(0f32, 12., &Device::Cpu).unwrap().reshape((4, 3)).unwrap();
        let mut grads = ts[0].sqr().unwrap().sum_all().unwrap().backward().unwrap();
        let view = c.t().unwrap(); // (3, 4), d's shape, strided
        assert!(!view.is_contiguous());
        grads.insert(&ts[3], view);
        let taken = index.take_gradient_parts(&mut grads, &layout, &Device::Cpu).unwrap();
        assert!(ts.iter().all(|t| grads.get(t).is_none()), "every gradient left the store");
        assert_eq!(taken.strided, (1, 12));
        let flat = Tensor::cat(&taken.parts, 0).unwrap().to_vec1::<f32>().unwrap();
        let mut want = (ts[0].detach() * 2.0).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap(); // a: 2a
        want.extend([0f32; 5 + 1]); // b, c: no gradient
        want.extend(c.t().unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap()); // d: cᵀ, row-major
        want.extend([0f32; 2]); // e
        assert_eq!(flat, want);
        for (bk, parts) in layout.buckets.iter().zip(taken.buckets()) {
            assert_eq!(parts.iter().map(|p| p.elem_count()).sum::<usize>(), bk.len);
            assert!(parts.iter().all(|p| p.is_contiguous()));
        }
        let exact: f64 = want.iter().map(|&x| (x as f64) * (x as f64)).sum();
        assert!((taken.sumsq().unwrap() - exact).abs() <= 1e-6 * exact, "{} vs {exact}", taken.sumsq().unwrap());
        // f32 row sums
    }

    #[test]
    fn gradient_buckets_are_the_split_flat_gradient_and_empty_the_store() {
        let (index, ts, layout) = toy();
        // a loss over every parameter but `c`: c gets no gradient (zeros)
        let w: Vec<Tensor> = ts
            .iter()
            .enumerate()
            .map(|(i, t)| (t.sqr().unwrap() * (i + 1) as f64).unwrap().sum_all().unwrap())
            .collect();
        let loss = (((&w[0] + &w[1]).unwrap() + &w[3]).unwrap() + &w[4]).unwrap();
        let mut grads = loss.backward().unwrap();
        let want: Vec<Tensor> = ts
            .iter()
            .map(|t| {
                grads
                    .get(t)
                    .map(|g| g.flatten_all().unwrap())
                    .unwrap_or_else(|| t.zeros_like().unwrap().flatten_all().unwrap())
            })
            .collect();
        let want = split_buckets(&Tensor::cat(&want, 0).unwrap(), &layout).unwrap();
        let got = index.take_gradient_buckets(&mut grads, &layout, &Device::Cpu).unwrap();
        assert_eq!(got.len(), want.len());
        for (b, (g, w)) in got.iter().zip(&want).enumerate() {
            assert_eq!(g.to_vec1::<f32>().unwrap(), w.to_vec1::<f32>().unwrap(), "bucket {b}");
        }
        assert!(ts.iter().all(|t| grads.get(t).is_none()), "every gradient left the store");
        let whole = sumsq(&Tensor::cat(&want, 0).unwrap()).unwrap();
        assert!((sumsq_parts(&got).unwrap() - whole).abs() <= 1e-6 * whole);
    }

    /// A bucket that is one piece of a larger f32 gradient owns its values
    /// alone: a new storage of the bucket's length, not a clone of the whole
    /// gradient kept behind a narrowed layout (what candle's `copy` of a
    /// view makes: each of a big gradient's buckets held all of it).
    #[test]
    fn a_bucket_cut_from_one_gradient_holds_only_its_values() {
        use nf_model::params::{Init, ParamBuilder};
        let store = ParamStore::new();
        let pb = ParamBuilder::init(&store, 5, DType::F32, &Device::Cpu);
        let w = pb.get(&[3, 4], "w", Init::Normal(1.0)).unwrap();
        let index = ParamIndex::new(&store);
        let layout = FlatLayout::new(index.numel, 4, 1).unwrap();
        let mut grads = (w.sqr().unwrap() * 0.5).unwrap().sum_all().unwrap().backward().unwrap(); // d/dw = w
        let got = index.take_gradient_buckets(&mut grads, &layout, &Device::Cpu).unwrap();
        let want = w.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(got.len(), 3);
        for (b, t) in got.iter().enumerate() {
            let (st, l) = t.storage_and_layout();
            let held = match &*st {
                candle_core::Storage::Cpu(candle_core::CpuStorage::F32(v)) => v.len(),
                other => panic!("bucket {b}: f32 CPU storage expected, got {:?}", other.dtype()),
            };
            assert_eq!((held, l.start_offset()), (4, 0), "bucket {b}: storage length and offset");
            drop(st);
            assert_eq!(t.to_vec1::<f32>().unwrap(), want[4 * b..4 * b + 4], "bucket {b}");
        }
    }

    /// A world of one norms and steps straight from the store (no taken
    /// buckets): the same norm up to rounding and the same AdamW state bits
    /// as taking them.
    #[test]
    fn stepping_from_the_store_equals_stepping_the_taken_buckets() {
        use crate::optim::{AdamW, OptimizerConfig};
        let (index, ts, _) = toy();
        let layout = FlatLayout::new(index.numel, 7, 1).unwrap();
        let loss = || {
            ts.iter()
                .enumerate()
                .filter(|(i, _)| *i != 2)
                .map(|(i, t)| (t.sqr().unwrap() * (i + 1) as f64).unwrap().sum_all().unwrap())
                .reduce(|a, b| (a + b).unwrap())
                .unwrap()
        };
        let cfg = OptimizerConfig { weight_decay: 0.1, ..Default::default() };
        let dev = Device::Cpu;
        let mut taken = AdamW::new(&cfg, index.values(&dev).unwrap()).unwrap();
        let mut streamed = AdamW::new(&cfg, index.values(&dev).unwrap()).unwrap();
        let mut g1 = loss().backward().unwrap();
        let buckets = index.take_gradient_buckets(&mut g1, &layout, &dev).unwrap();
        let mut g2 = loss().backward().unwrap();
        let s_taken = sumsq_parts(&buckets).unwrap();
        let in_place = index.take_gradient_parts(&mut g2, &layout, &dev).unwrap();
        assert!(ts.iter().all(|t| g2.get(t).is_none()), "every gradient left the store");
        assert_eq!(in_place.per_bucket.len(), layout.buckets.len());
        for (bk, parts) in layout.buckets.iter().zip(in_place.buckets()) {
            assert_eq!(parts.iter().map(|p| p.elem_count()).sum::<usize>(), bk.len, "bucket at {}", bk.start);
        }
        let s_store = in_place.sumsq().unwrap();
        // the same values summed in other rows (per parameter, not per bucket)
        assert!((s_taken - s_store).abs() <= 1e-6 * s_taken, "norms {s_taken} vs {s_store}");
        assert_eq!(s_store.to_bits(), in_place.sumsq().unwrap().to_bits(), "the parts' norm is the same on every call");
        let parts: Vec<(usize, Tensor)> =
            buckets.iter().zip(&layout.buckets).map(|(t, b)| (b.start, t.narrow(0, 0, b.len).unwrap())).collect();
        taken.step_parts(&parts, 0.5, 1e-2).unwrap();
        let step = crate::update::PartsStep { grad_scale: 0.5, lr: 1e-2, write_params: true };
        crate::update::step_from_parts(&mut streamed, &index, in_place, &layout, |b| layout.buckets[b].len, step)
            .unwrap();
        for (a, b) in [(&taken.master, &streamed.master), (&taken.m, &streamed.m), (&taken.v, &streamed.v)] {
            assert_eq!(a.to_vec1::<f32>().unwrap(), b.to_vec1::<f32>().unwrap());
        }
    }

    #[test]
    fn assigning_buckets_equals_assigning_the_flat_values() {
        let (index, _, layout) = toy();
        let flat = Tensor::arange(0f32, index.numel as f32, &Device::Cpu).unwrap();
        index.assign_buckets(&split_buckets(&flat, &layout).unwrap(), &layout).unwrap();
        assert_eq!(index.values(&Device::Cpu).unwrap().to_vec1::<f32>().unwrap(), flat.to_vec1::<f32>().unwrap());
        assert!(index.all_f32());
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
