//! Parameters: a name-sorted store of candle `Var`s and a builder that
//! mirrors candle-nn's `VarBuilder` (`pp("child")`), but with deterministic,
//! name-keyed initialisation and strict loading.
//!
//! Names are the checkpoint's tensor names (`blocks.3.attn1.to_q.weight`), so
//! model structs mirror the checkpoint tree. Iteration is always in sorted
//! name order, identical on every rank (gradient buckets rely on it).

use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::{Arc, Mutex};

use candle_core::{DType, Device, Tensor, Var};

use crate::error::{ModelError, Result};
use rayon::prelude::*;

use crate::rng::{hash_str, stream, Rng};

/// Values per independently keyed init stream (see `ParamBuilder::get`).
const INIT_CHUNK: usize = 1 << 16;

/// How a fresh parameter is initialised.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Init {
    /// Xavier/Glorot uniform for a `(out, in)` weight: U(±sqrt(6/(in+out))).
    XavierUniform,
    /// N(0, std²).
    Normal(f64),
    Zeros,
    Ones,
}

/// All parameters of a model, sorted by name.
#[derive(Clone, Default)]
pub struct ParamStore {
    vars: Arc<Mutex<BTreeMap<String, Var>>>,
}

impl std::fmt::Debug for ParamStore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "ParamStore({} tensors, {} values)", self.len(), self.num_elements())
    }
}

impl ParamStore {
    pub fn new() -> Self {
        Self::default()
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, BTreeMap<String, Var>> {
        self.vars.lock().expect("param store poisoned")
    }

    /// (name, var) pairs in sorted name order.
    pub fn vars(&self) -> Vec<(String, Var)> {
        self.lock().iter().map(|(k, v)| (k.clone(), v.clone())).collect()
    }

    pub fn names(&self) -> Vec<String> {
        self.lock().keys().cloned().collect()
    }

    pub fn get(&self, name: &str) -> Option<Var> {
        self.lock().get(name).cloned()
    }

    pub fn len(&self) -> usize {
        self.lock().len()
    }

    pub fn is_empty(&self) -> bool {
        self.lock().is_empty()
    }

    /// Total number of scalar parameters.
    pub fn num_elements(&self) -> usize {
        self.lock().values().map(|v| v.elem_count()).sum()
    }

    /// Number of scalar parameters whose name starts with `prefix`.
    pub fn num_elements_with_prefix(&self, prefix: &str) -> usize {
        self.lock().iter().filter(|(k, _)| k.starts_with(prefix)).map(|(_, v)| v.elem_count()).sum()
    }

    fn insert(&self, name: String, var: Var) -> Result<()> {
        let mut g = self.lock();
        if g.contains_key(&name) {
            return Err(ModelError::DuplicateParam(name));
        }
        g.insert(name, var);
        Ok(())
    }

    /// Copies the value of every parameter under `src.` into the parameter
    /// with the same suffix under `dst.` (MCP blocks initialised from the
    /// backbone). Shapes must match; every `dst` parameter must have a source.
    pub fn copy_prefix(&self, src: &str, dst: &str) -> Result<()> {
        let g = self.lock();
        let dst_dot = format!("{dst}.");
        let mut copied = 0;
        for (name, var) in g.iter().filter(|(k, _)| k.starts_with(&dst_dot)) {
            let src_name = format!("{src}.{}", &name[dst_dot.len()..]);
            let src_var = g.get(&src_name).ok_or_else(|| ModelError::MissingTensor(src_name.clone()))?;
            if src_var.dims() != var.dims() {
                return Err(ModelError::Shape {
                    tensor: src_name,
                    expected: format!("{:?}", var.dims()),
                    actual: format!("{:?}", src_var.dims()),
                });
            }
            var.set(&src_var.as_tensor().copy()?)?;
            copied += 1;
        }
        if copied == 0 {
            return Err(ModelError::MissingTensor(format!("{dst}.*")));
        }
        Ok(())
    }

    /// Current values as plain tensors (detached), by name.
    pub fn tensors(&self) -> HashMap<String, Tensor> {
        self.lock().iter().map(|(k, v)| (k.clone(), v.as_tensor().detach())).collect()
    }

    /// Saves all parameters to a safetensors file (in their current dtype).
    pub fn save_safetensors(&self, path: &Path) -> Result<()> {
        candle_core::safetensors::save(&self.tensors(), path).map_err(ModelError::from)
    }

    /// Overwrites parameter `name` with `value` (converted to the
    /// parameter's dtype and device); the shapes must agree.
    pub fn assign(&self, name: &str, value: &Tensor) -> Result<()> {
        let g = self.lock();
        let var = g.get(name).ok_or_else(|| ModelError::MissingTensor(name.to_string()))?;
        if value.dims() != var.dims() {
            return Err(ModelError::Shape {
                tensor: name.to_string(),
                expected: format!("{:?}", var.dims()),
                actual: format!("{:?}", value.dims()),
            });
        }
        var.set(&value.to_dtype(var.dtype())?.to_device(var.device())?)?;
        Ok(())
    }

    /// Overwrites every parameter from `tensors`; the set of names must match
    /// exactly and each shape must agree. Dtypes are converted.
    pub fn assign_all(&self, tensors: &HashMap<String, Tensor>) -> Result<()> {
        let g = self.lock();
        let unexpected: Vec<String> = tensors.keys().filter(|k| !g.contains_key(*k)).cloned().collect();
        if !unexpected.is_empty() {
            let mut u = unexpected;
            u.sort();
            return Err(ModelError::UnexpectedTensors(u));
        }
        for (name, var) in g.iter() {
            let t = tensors.get(name).ok_or_else(|| ModelError::MissingTensor(name.clone()))?;
            if t.dims() != var.dims() {
                return Err(ModelError::Shape {
                    tensor: name.clone(),
                    expected: format!("{:?}", var.dims()),
                    actual: format!("{:?}", t.dims()),
                });
            }
            var.set(&t.to_dtype(var.dtype())?.to_device(var.device())?)?;
        }
        Ok(())
    }
}

/// Where parameter values come from.
#[derive(Clone)]
enum Source {
    /// Fresh values from the name-keyed RNG.
    Init { seed: u64 },
    /// Values from a checkpoint (name → tensor). Tensors that are already
    /// variables of the builder's dtype and device become the parameters
    /// as they are, sharing their storage (a sharded trainer's gathered
    /// views, `WanModel::view`).
    Load(Arc<HashMap<String, Tensor>>),
    /// Shapes only (`WanModel::skeleton`): each parameter is one zero
    /// broadcast to its shape, holding one value whatever its size, as
    /// PyTorch's meta device does; never computed with.
    Meta,
}

/// Creates parameters under a name prefix; `pp` descends one level.
#[derive(Clone)]
pub struct ParamBuilder {
    store: ParamStore,
    prefix: Vec<String>,
    source: Source,
    device: Device,
    dtype: DType,
}

impl ParamBuilder {
    /// Fresh, seeded initialisation.
    pub fn init(store: &ParamStore, seed: u64, dtype: DType, device: &Device) -> Self {
        Self { store: store.clone(), prefix: vec![], source: Source::Init { seed }, device: device.clone(), dtype }
    }

    /// Load values from `tensors`; a missing or mis-shaped tensor is an error.
    pub fn load(store: &ParamStore, tensors: HashMap<String, Tensor>, dtype: DType, device: &Device) -> Self {
        Self {
            store: store.clone(),
            prefix: vec![],
            source: Source::Load(Arc::new(tensors)),
            device: device.clone(),
            dtype,
        }
    }

    /// Shape-only parameters (see `Source::Meta`): one value each.
    pub fn meta(store: &ParamStore, dtype: DType, device: &Device) -> Self {
        Self { store: store.clone(), prefix: vec![], source: Source::Meta, device: device.clone(), dtype }
    }

    /// Load from a safetensors file.
    pub fn load_safetensors(store: &ParamStore, path: &Path, dtype: DType, device: &Device) -> Result<Self> {
        let tensors = candle_core::safetensors::load(path, &Device::Cpu).map_err(|e| ModelError::Io {
            context: format!("reading weights {}", path.display()),
            source: std::io::Error::other(e.to_string()),
        })?;
        Ok(Self::load(store, tensors, dtype, device))
    }

    /// Names present in the load source but never requested (after building).
    pub fn unused_tensors(&self) -> Vec<String> {
        match &self.source {
            Source::Init { .. } | Source::Meta => vec![],
            Source::Load(t) => {
                let have = self.store.lock();
                let mut u: Vec<String> = t.keys().filter(|k| !have.contains_key(*k)).cloned().collect();
                u.sort();
                u
            }
        }
    }

    pub fn pp(&self, name: impl ToString) -> Self {
        let mut b = self.clone();
        b.prefix.push(name.to_string());
        b
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// Whether values are loaded or only shaped (MCP blocks are not
    /// re-copied from the backbone then).
    pub fn is_loading(&self) -> bool {
        !matches!(self.source, Source::Init { .. })
    }

    /// The name prefix this builder creates parameters under (`blocks.3`).
    pub fn path(&self) -> String {
        self.prefix.join(".")
    }

    fn full_name(&self, name: &str) -> String {
        let mut parts = self.prefix.clone();
        parts.push(name.to_string());
        parts.join(".")
    }

    /// The parameter `name` (under this prefix) of `shape`, created now.
    pub fn get(&self, shape: &[usize], name: &str, init: Init) -> Result<Tensor> {
        let full = self.full_name(name);
        let value = match &self.source {
            Source::Init { seed } => {
                let n: usize = shape.iter().product();
                let bound = match (init, shape) {
                    (Init::XavierUniform, [o, i]) => (6.0 / (i + o) as f64).sqrt(),
                    (Init::XavierUniform, _) => {
                        return Err(ModelError::Config(format!(
                            "xavier init of `{full}` needs a 2-D (out, in) shape, got {shape:?}"
                        )))
                    }
                    _ => 0.0,
                };
                // Values come in chunks of INIT_CHUNK, each from its own keyed
                // stream: initialisation is parallel, and still independent
                // of the thread count and of the order parameters are made.
                let key = hash_str(&full);
                let mut vals = vec![0f32; n];
                vals.par_chunks_mut(INIT_CHUNK).enumerate().for_each(|(c, out)| {
                    let mut rng = Rng::keyed(*seed, &[stream::INIT, key, c as u64]);
                    match init {
                        Init::Zeros => {}
                        Init::Ones => out.fill(1.0),
                        Init::Normal(std) => out.iter_mut().for_each(|v| *v = (rng.normal() * std) as f32),
                        Init::XavierUniform => {
                            out.iter_mut().for_each(|v| *v = ((rng.uniform() * 2.0 - 1.0) * bound) as f32)
                        }
                    }
                });
                Tensor::from_vec(vals, shape, &Device::Cpu)?
            }
            Source::Load(tensors) => {
                let t = tensors.get(&full).ok_or_else(|| ModelError::MissingTensor(full.clone()))?;
                if t.dims() != shape {
                    return Err(ModelError::Shape {
                        tensor: full,
                        expected: format!("{shape:?}"),
                        actual: format!("{:?}", t.dims()),
                    });
                }
                t.clone()
            }
            Source::Meta => {
                let one = Tensor::zeros((), self.dtype, &self.device)?.broadcast_as(shape)?;
                let var = Var::view_of(&one);
                let t = var.as_tensor().clone();
                self.store.insert(full, var)?;
                return Ok(t);
            }
        };
        let value = value.to_dtype(self.dtype)?.to_device(&self.device)?;
        let var = Var::from_tensor(&value)?;
        let t = var.as_tensor().clone();
        self.store.insert(full, var)?;
        Ok(t)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn init_is_keyed_by_name_not_order() {
        let a = ParamStore::new();
        let ba = ParamBuilder::init(&a, 1, DType::F32, &Device::Cpu);
        let x1 = ba.pp("x").get(&[3, 4], "weight", Init::XavierUniform).unwrap();
        let _ = ba.pp("y").get(&[3, 4], "weight", Init::XavierUniform).unwrap();
        let b = ParamStore::new();
        let bb = ParamBuilder::init(&b, 1, DType::F32, &Device::Cpu);
        let _ = bb.pp("y").get(&[3, 4], "weight", Init::XavierUniform).unwrap();
        let x2 = bb.pp("x").get(&[3, 4], "weight", Init::XavierUniform).unwrap();
        let d = (x1 - x2).unwrap().abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
        assert_eq!(d, 0.0);
        assert_eq!(a.names(), vec!["x.weight".to_string(), "y.weight".to_string()]);
    }

    #[test]
    fn load_rejects_missing_and_misshaped() {
        let store = ParamStore::new();
        let mut m = HashMap::new();
        m.insert("a.weight".to_string(), Tensor::zeros((2, 3), DType::F32, &Device::Cpu).unwrap());
        let b = ParamBuilder::load(&store, m, DType::F32, &Device::Cpu);
        let e = b.pp("a").get(&[3, 3], "weight", Init::Zeros).unwrap_err().to_string();
        assert!(e.contains("a.weight") && e.contains("[2, 3]") && e.contains("[3, 3]"), "{e}");
        let e = b.get(&[1], "missing", Init::Zeros).unwrap_err().to_string();
        assert!(e.contains("missing"), "{e}");
    }

    #[test]
    fn duplicate_names_are_refused() {
        let store = ParamStore::new();
        let b = ParamBuilder::init(&store, 0, DType::F32, &Device::Cpu);
        b.get(&[1], "w", Init::Zeros).unwrap();
        assert!(matches!(b.get(&[1], "w", Init::Zeros), Err(ModelError::DuplicateParam(_))));
    }
}
