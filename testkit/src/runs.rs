//! What a finished run leaves behind, read back: its checkpoints
//! (`model.safetensors`, optimizer shards, `train_state.json`) and
//! `metrics.jsonl`; and the comparisons the tests make between two runs.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{DType, Tensor};
use nf_worker::checkpoint::{latest, read_tensors, read_train_state};

/// The latest complete checkpoint of the run writing to `out`.
pub fn latest_checkpoint(out: &Path) -> PathBuf {
    latest(&out.join("checkpoints")).unwrap_or_else(|| panic!("no checkpoint under {}", out.display()))
}

/// The tensors of a safetensors file, by name.
pub fn tensors(path: &Path) -> HashMap<String, Tensor> {
    read_tensors(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())).0
}

/// The parameters of a run's latest checkpoint.
pub fn final_weights(out: &Path) -> HashMap<String, Tensor> {
    tensors(&latest_checkpoint(out).join("model.safetensors"))
}

/// Largest |a − b| of one tensor pair (any float dtype, compared in f64).
pub fn abs_diff(a: &Tensor, b: &Tensor) -> f64 {
    let d = (a.to_dtype(DType::F64).unwrap() - b.to_dtype(DType::F64).unwrap()).unwrap();
    d.abs().unwrap().max_all().unwrap().to_scalar::<f64>().unwrap()
}

/// Largest |a| of one tensor.
fn abs_max(a: &Tensor) -> f64 {
    a.to_dtype(DType::F64).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f64>().unwrap()
}

/// Largest |a − b| over all tensors, and the tensor it is in; the names and
/// shapes must agree.
pub fn max_abs_diff(a: &HashMap<String, Tensor>, b: &HashMap<String, Tensor>) -> (f64, String) {
    let mut names: Vec<&String> = a.keys().collect();
    names.sort();
    let other: Vec<&String> = b.keys().filter(|k| !a.contains_key(*k)).collect();
    assert!(other.is_empty(), "tensors only in the second set: {other:?}");
    let mut worst = (0.0, String::new());
    for k in names {
        let y = b.get(k).unwrap_or_else(|| panic!("{k} is missing from the second set"));
        assert_eq!(a[k].dims(), y.dims(), "{k}: shapes differ");
        let d = abs_diff(&a[k], y);
        if d > worst.0 || worst.1.is_empty() {
            worst = (d, k.clone());
        }
    }
    worst
}

/// The `n` tensors that differ most: (name, max |a − b|, max |a|).
pub fn worst_tensors(a: &HashMap<String, Tensor>, b: &HashMap<String, Tensor>, n: usize) -> Vec<(String, f64, f64)> {
    let mut v: Vec<(String, f64, f64)> = a.iter().map(|(k, x)| (k.clone(), abs_diff(x, &b[k]), abs_max(x))).collect();
    v.sort_by(|x, y| y.1.total_cmp(&x.1));
    v.truncate(n);
    v
}

/// Every tensor equal bit for bit (NaN-free f32 data: equal values are equal bits).
pub fn assert_bitwise_equal(what: &str, a: &HashMap<String, Tensor>, b: &HashMap<String, Tensor>) {
    let (d, name) = max_abs_diff(a, b);
    assert_eq!(d, 0.0, "{what}: max |Δ| = {d:e} (in {name}); expected identical bits");
}

/// Every tensor of every `.safetensors` file of `dir`, as raw f32/i64 bits,
/// by `file/tensor` name.
fn checkpoint_bits(dir: &Path) -> BTreeMap<String, Vec<u64>> {
    let mut out = BTreeMap::new();
    for e in std::fs::read_dir(dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display())) {
        let p = e.unwrap().path();
        if p.extension().is_none_or(|x| x != "safetensors") {
            continue;
        }
        let file = p.file_name().unwrap().to_string_lossy().into_owned();
        for (name, t) in tensors(&p) {
            let t = t.flatten_all().unwrap();
            let bits: Vec<u64> = match t.dtype() {
                DType::F32 => t.to_vec1::<f32>().unwrap().into_iter().map(|x| x.to_bits() as u64).collect(),
                DType::I64 => t.to_vec1::<i64>().unwrap().into_iter().map(|x| x as u64).collect(),
                other => panic!("{file}/{name}: unexpected dtype {other:?}"),
            };
            out.insert(format!("{file}/{name}"), bits);
        }
    }
    out
}

/// Asserts that the latest checkpoint under the checkpoint root `got` is at
/// `step` and equals the latest under `want` bit for bit: parameters
/// (`model.safetensors`), optimizer state, the data cursor and the counters.
pub fn assert_bit_identical(got: &Path, want: &Path, step: u64, context: &dyn Fn() -> String) {
    let g = latest(got).unwrap_or_else(|| panic!("no complete checkpoint in {}\n{}", got.display(), context()));
    let w = latest(want).unwrap_or_else(|| panic!("no complete checkpoint in {}", want.display()));
    let (gs, ws) = (read_train_state(&g).unwrap(), read_train_state(&w).unwrap());
    assert_eq!((gs.step, ws.step), (step, step), "{} vs {}\n{}", g.display(), w.display(), context());
    assert_eq!(gs.data_cursor, ws.data_cursor, "data cursors differ\n{}", context());
    assert_eq!(
        (gs.samples_seen, gs.tokens_seen, gs.nonfinite_steps),
        (ws.samples_seen, ws.tokens_seen, ws.nonfinite_steps)
    );
    let (gb, wb) = (checkpoint_bits(&g), checkpoint_bits(&w));
    assert!(gb.keys().any(|k| k.starts_with("model.safetensors/")), "no parameters in {}", g.display());
    assert_eq!(
        gb.keys().collect::<Vec<_>>(),
        wb.keys().collect::<Vec<_>>(),
        "different tensors in {} and {}",
        g.display(),
        w.display()
    );
    let differing: Vec<String> = gb
        .iter()
        .filter(|(k, v)| wb[*k] != **v)
        .map(|(k, v)| {
            let n = v.iter().zip(&wb[k]).filter(|(a, b)| a != b).count();
            format!("{k} ({n} of {} values differ)", v.len())
        })
        .collect();
    assert!(
        differing.is_empty(),
        "{} differs from the uninterrupted run {} in {} tensors: {:?}\n{}",
        g.display(),
        w.display(),
        differing.len(),
        &differing[..differing.len().min(8)],
        context()
    );
}

/// One line of `metrics.jsonl` (rank 0 writes one per step).
#[derive(Clone, Debug, PartialEq)]
pub struct StepLine {
    pub step: u64,
    pub total: f64,
    pub video: f64,
    pub grad_norm: f64,
    /// The line as written.
    pub json: serde_json::Value,
}

/// A run's `metrics.jsonl`, in order.
pub fn step_log(out: &Path) -> Vec<StepLine> {
    let p = out.join("metrics.jsonl");
    let text = std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    text.lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap_or_else(|e| panic!("{}: {e}: {l}", p.display()));
            let num = |x: &serde_json::Value, what: &str| {
                x.as_f64().unwrap_or_else(|| panic!("{}: no {what} in {l}", p.display()))
            };
            StepLine {
                step: v["step"].as_u64().unwrap_or_else(|| panic!("no step in {l}")),
                total: num(&v["losses"]["total"], "losses.total"),
                video: num(&v["losses"]["video"], "losses.video"),
                grad_norm: num(&v["grad_norm"], "grad_norm"),
                json: v,
            }
        })
        .collect()
}

/// `|x − y| / |x|`.
pub fn rel(x: f64, y: f64) -> f64 {
    (x - y).abs() / x.abs().max(f64::MIN_POSITIVE)
}
