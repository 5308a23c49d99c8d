//! A trainer checkpoint read by other programs: the `model.safetensors` of a
//! real short run (`coordinator launch --cpu --world-size 2`, shard =
//! optimizer, tiny preset) loads by name into a fresh `WanModel::load`
//! (strict: every name and shape, nothing left over), and Python's
//! safetensors package reads it and both optimizer shards with the names,
//! dtypes, shapes and values Rust reads. The master weights of the optimizer
//! shards, unsharded with the layout in their metadata, are the model's
//! parameters. About 5 s on 2 cores.
//!
//! Needs `python3` with `safetensors` and `numpy` (scripts/test.sh installs
//! them); the test fails without them.

mod common;

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::Path;
use std::process::Command;

use candle_core::{DType, Device, Tensor};
use common::*;
use nf_model::WanModel;
use nf_worker::checkpoint::optimizer_file;
use nf_worker::parallel::FlatLayout;
use serde_json::Value;

/// The scripts and runs here take no longer than a tiny job.
const T: std::time::Duration = JOB_TIMEOUT;

/// Prints, for each file named on the command line, its metadata and per
/// tensor: dtype, shape, the f64 sum, the first and the last value.
const PY_SUMMARY: &str = r#"
import json, sys
import numpy as np
from safetensors import safe_open
from safetensors.numpy import load_file
out = {}
for path in sys.argv[1:]:
    with safe_open(path, framework="numpy") as f:
        meta = f.metadata() or {}
    tensors = {}
    for name, a in load_file(path).items():
        flat = a.reshape(-1)
        tensors[name] = {
            "dtype": str(a.dtype),
            "shape": list(a.shape),
            "sum": float(flat.astype(np.float64).sum()),
            "first": float(flat[0]) if flat.size else None,
            "last": float(flat[-1]) if flat.size else None,
        }
    out[path] = {"metadata": meta, "tensors": tensors}
print(json.dumps(out))
"#;

/// What Python reports for `files`; panics (never skips) when python3 or
/// its packages are missing.
fn python_summary(files: &[&Path]) -> BTreeMap<String, Value> {
    let python = require_tool("python3", "apt-get install python3; then python3 -m pip install safetensors numpy");
    let probe = Command::new(&python).args(["-c", "import safetensors, numpy"]).output().expect("running python3");
    assert!(
        probe.status.success(),
        "python3 lacks safetensors/numpy (python3 -m pip install safetensors numpy; scripts/test.sh does):\n{}",
        String::from_utf8_lossy(&probe.stderr)
    );
    let mut cmd = Command::new(&python);
    cmd.args(["-c", PY_SUMMARY]).args(files);
    let out = run_ok(&mut cmd, T);
    serde_json::from_str(&out).unwrap_or_else(|e| panic!("python's summary is not JSON ({e}):\n{out}"))
}

/// numpy's name of a candle dtype.
fn numpy_dtype(d: DType) -> &'static str {
    match d {
        DType::F32 => "float32",
        DType::F64 => "float64",
        DType::I64 => "int64",
        DType::BF16 => "bfloat16",
        DType::F16 => "float16",
        other => panic!("unexpected dtype {other:?} in a checkpoint"),
    }
}

/// Python's view of `file` agrees with Rust's `tensors`: names, dtypes,
/// shapes, sums (f64, to rounding) and the first and last values (exactly).
fn assert_python_agrees(file: &Path, py: &Value, tensors: &HashMap<String, Tensor>) {
    let what = file.display();
    let py_t = py["tensors"].as_object().unwrap_or_else(|| panic!("{what}: python gave no tensors: {py}"));
    let py_names: BTreeSet<&str> = py_t.keys().map(String::as_str).collect();
    let rs_names: BTreeSet<&str> = tensors.keys().map(String::as_str).collect();
    assert_eq!(py_names, rs_names, "{what}: tensor names, Python vs Rust");
    for (name, t) in tensors {
        let p = &py_t[name];
        assert_eq!(p["dtype"], numpy_dtype(t.dtype()), "{what}:{name} dtype");
        let shape: Vec<usize> = p["shape"].as_array().unwrap().iter().map(|d| d.as_u64().unwrap() as usize).collect();
        assert_eq!(shape, t.dims(), "{what}:{name} shape");
        let flat = t.flatten_all().unwrap().to_dtype(DType::F64).unwrap();
        let v = flat.to_vec1::<f64>().unwrap();
        let (sum, abs_sum): (f64, f64) = (v.iter().sum(), v.iter().map(|x| x.abs()).sum());
        let py_sum = p["sum"].as_f64().unwrap();
        // numpy sums pairwise, this sums in order: both f64 over f32 values
        assert!((py_sum - sum).abs() <= 1e-12 * abs_sum.max(1.0), "{what}:{name} sum: Python {py_sum} vs Rust {sum}");
        // compared as f32: JSON's decimal text need not come back to the last f64 bit
        let as_f32 = |x: Option<f64>| x.map(|x| x as f32);
        assert_eq!(as_f32(p["first"].as_f64()), as_f32(v.first().copied()), "{what}:{name} first value");
        assert_eq!(as_f32(p["last"].as_f64()), as_f32(v.last().copied()), "{what}:{name} last value");
    }
}

#[test]
fn a_trainer_checkpoint_loads_by_name_in_rust_and_in_python() {
    let tmp = tempfile::tempdir().unwrap();
    let job =
        TinyJob::new(&tmp.path().join("data"), &tmp.path().join("out"), Ranks::Threads(2)).shard("optimizer").steps(2);
    let out = job.run();
    let ckpt = latest_checkpoint(&out);
    let model_file = ckpt.join("model.safetensors");
    let opt_files: Vec<_> = (0..2).map(|r| ckpt.join(optimizer_file(r, 2))).collect();
    let saved = tensors(&model_file);

    // Rust: strictly by name into a fresh model of the run's config.
    let cfg = nf_worker::RunConfig::load(Some(&tiny_config()), &job.sets).unwrap();
    let fresh = WanModel::init(&cfg.model, 7, DType::F32, &Device::Cpu).unwrap();
    let loaded = WanModel::load(&cfg.model, &model_file, DType::F32, &Device::Cpu)
        .unwrap_or_else(|e| panic!("{} does not load into a fresh {:?} model: {e}", model_file.display(), cfg.model));
    assert_eq!(loaded.params.names(), fresh.params.names(), "parameter names of the checkpoint vs a fresh model");
    let by_name = loaded.params.tensors();
    for (name, t) in &fresh.params.tensors() {
        assert_eq!(by_name[name].dims(), t.dims(), "{name}: shape");
    }
    assert_bitwise_equal("WanModel::load vs the file's tensors", &by_name, &saved);
    // a trained checkpoint, not an init: it differs from the seed's init
    let init = WanModel::init(&cfg.model, cfg.job.seed, DType::F32, &Device::Cpu).unwrap().params.tensors();
    assert!(max_abs_diff(&init, &saved).0 > 0.0, "the checkpoint holds the initial weights");

    // The optimizer shards: the master weights are the parameters.
    let layout: FlatLayout = {
        let (_, meta) = nf_worker::checkpoint::read_tensors(&opt_files[0]).unwrap();
        serde_json::from_str(&meta["layout"])
            .unwrap_or_else(|e| panic!("layout metadata of {}: {e}", opt_files[0].display()))
    };
    assert_eq!(layout.world, 2);
    let opt: Vec<HashMap<String, Tensor>> = opt_files.iter().map(|f| tensors(f)).collect();
    let masters: Vec<Tensor> = opt.iter().map(|t| t["master"].clone()).collect();
    let master = nf_worker::flat::unshard(&masters, &layout).unwrap();
    let params = nf_worker::flat::ParamIndex::new(&loaded.params).values(&Device::Cpu).unwrap();
    assert_eq!(abs_diff(&master, &params), 0.0, "unsharded optimizer master weights vs model.safetensors");
    for (r, t) in opt.iter().enumerate() {
        assert_eq!(t["step"].to_vec1::<i64>().unwrap(), vec![2], "rank {r}: optimizer step");
        assert_eq!(t["exp_avg"].dims(), &[layout.shard_len()], "rank {r}: exp_avg is one shard");
    }

    // Python: the same names, shapes and values, and the shards' metadata.
    let mut files = vec![model_file.as_path()];
    files.extend(opt_files.iter().map(|f| f.as_path()));
    let py = python_summary(&files);
    assert_python_agrees(&model_file, &py[&model_file.display().to_string()], &saved);
    for (r, (f, t)) in opt_files.iter().zip(&opt).enumerate() {
        let p = &py[&f.display().to_string()];
        assert_python_agrees(f, p, t);
        let meta = &p["metadata"];
        assert_eq!(meta["rank"], r.to_string(), "{}: metadata {meta}", f.display());
        assert_eq!(meta["world"], "2", "{}: metadata {meta}", f.display());
        assert_eq!(meta["shard"], "\"optimizer\"", "{}: metadata {meta}", f.display());
    }
    eprintln!(
        "{}: {} tensors, {} values; optimizer shards of {} values each, read alike by Rust and Python",
        model_file.display(),
        saved.len(),
        layout.numel,
        layout.shard_len()
    );
}
