//! Checkpoints written before the flat space followed the backward (its
//! optimizer state in sorted-name order, files without an `order` in their
//! metadata) resume by name-based conversion: the run goes on bit for bit
//! as from the same checkpoint in today's order, with `shard = "none"`,
//! `"optimizer"` and `"full"` (ranks as threads, tiny preset, f32).

mod common;

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use common::*;
use nf_worker::checkpoint::{self, manifest};
use nf_worker::flat::{reorder, shard_of, unshard, ParamIndex};
use nf_worker::fsdp::Units;
use nf_worker::launch::run_threads;
use nf_worker::order::FlatOrder;
use nf_worker::parallel::{FlatLayout, ShardMode};

const STATE: [&str; 3] = ["master", "exp_avg", "exp_avg_sq"];

/// The bucket (or unit) layout `index` is cut in by a checkpoint of `state`.
fn layout_of(index: &ParamIndex, state: &checkpoint::TrainState, world: usize) -> FlatLayout {
    match state.shard {
        ShardMode::Full => Units::new(index).layout(world),
        _ => FlatLayout::new(index.numel, state.bucket_elems, world).unwrap(),
    }
}

/// Rewrites the optimizer files of checkpoint `dir` in sorted-name order,
/// as the trainer wrote them before (metadata without `order`), and its
/// manifest with their new digests. Returns the sorted-name index.
fn to_sorted_name_layout(dir: &Path, model: &nf_model::ModelConfig) -> ParamIndex {
    let state = checkpoint::read_train_state(dir).unwrap();
    let skeleton = nf_model::WanModel::skeleton(model, DType::F32, &Device::Cpu).unwrap();
    let index = ParamIndex::new(&skeleton.params);
    assert_eq!(index.order, FlatOrder::Backward);
    let legacy = index.in_order(FlatOrder::SortedName);
    let world = if state.shard.sharded() { state.world } else { 1 };
    let (now, before) = (layout_of(&index, &state, world), layout_of(&legacy, &state, world));
    let files: Vec<_> = (0..world).map(|r| dir.join(checkpoint::optimizer_file(r, world))).collect();
    let read: Vec<(HashMap<String, Tensor>, HashMap<String, String>)> =
        files.iter().map(|f| checkpoint::read_tensors(f).unwrap()).collect();
    assert!(read.iter().all(|(_, m)| m["order"] == "backward"), "today's files name their order");
    let flat: Vec<Tensor> = STATE
        .iter()
        .map(|k| {
            let shards: Vec<Tensor> = read.iter().map(|(t, _)| t[*k].clone()).collect();
            reorder(&unshard(&shards, &now).unwrap(), &index, &legacy).unwrap()
        })
        .collect();
    for (r, (f, (t, _))) in files.iter().zip(&read).enumerate() {
        let mut out = HashMap::from([("step".to_string(), t["step"].clone())]);
        for (k, v) in STATE.iter().zip(&flat) {
            let mine = if state.shard.sharded() { shard_of(v, &before, r).unwrap() } else { v.clone() };
            out.insert(k.to_string(), mine);
        }
        let mut meta = checkpoint::optimizer_meta(r, &before, state.shard, FlatOrder::SortedName);
        meta.remove("order");
        checkpoint::write_tensors(f, &out, meta).unwrap();
    }
    let mp = dir.join(checkpoint::MANIFEST);
    let mut m: manifest::Manifest = serde_json::from_slice(&std::fs::read(&mp).unwrap()).unwrap();
    for d in &mut m.files {
        if let Some(f) = files.iter().find(|f| f.file_name().unwrap().to_string_lossy() == d.name) {
            *d = manifest::digest_file(f).unwrap();
        }
    }
    std::fs::write(&mp, serde_json::to_vec_pretty(&m).unwrap()).unwrap();
    legacy
}

#[test]
fn a_sorted_name_checkpoint_resumes_bit_for_bit_by_name() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    write_dataset(&data, 10, 6);
    for shard in ["none", "optimizer", "full"] {
        let with = |out: &Path, steps: u64| {
            let sets = [
                format!("job.steps={steps}"),
                format!("parallel.shard=\"{shard}\""),
                "objective.recompute=\"blocks\"".into(),
                "parallel.batch_size=1".into(),
                "optimizer.lr=2e-4".into(),
                // buckets that cut through parameters, so positions matter
                "parallel.bucket_mb=0.02".into(),
            ];
            config(&data, out, &sets.iter().map(String::as_str).collect::<Vec<_>>())
        };
        let (today, converted) = (tmp.path().join(format!("{shard}-today")), tmp.path().join(format!("{shard}-old")));
        for out in [&today, &converted] {
            run_threads(&with(out, 5), 2, stop()).unwrap();
        }
        let ckpt = checkpoint::latest(&converted.join("checkpoints")).unwrap();
        let legacy = to_sorted_name_layout(&ckpt, &with(&converted, 5).model);
        if shard != "full" {
            // independently of `reorder`: the rewritten master holds each
            // parameter at its sorted-name offset (f32, so the master is the weights)
            let state = checkpoint::read_train_state(&ckpt).unwrap();
            let world = if state.shard.sharded() { 2 } else { 1 };
            let masters: Vec<Tensor> = (0..world)
                .map(|r| tensors(&ckpt.join(checkpoint::optimizer_file(r, world)))["master"].clone())
                .collect();
            let master = match state.shard {
                ShardMode::None => masters[0].clone(),
                _ => unshard(&masters, &layout_of(&legacy, &state, world)).unwrap(),
            };
            let weights = tensors(&ckpt.join("model.safetensors"));
            let mut sorted: Vec<&String> = weights.keys().collect();
            sorted.sort();
            let mut at = 0;
            for name in sorted {
                let w = weights[name].flatten_all().unwrap();
                let n = w.elem_count();
                assert_eq!(abs_diff(&master.narrow(0, at, n).unwrap(), &w), 0.0, "{shard}: {name} at {at}");
                at += n;
            }
        }
        for out in [&today, &converted] {
            run_threads(&with(out, 10), 2, stop()).unwrap();
        }
        let (d, at) = max_abs_diff(&final_weights(&today), &final_weights(&converted));
        assert_eq!(d, 0.0, "{shard}: resumed from the converted checkpoint vs today's: max |Δ| in {at}");
        let (a, b) = (latest_checkpoint(&today), latest_checkpoint(&converted));
        for f in std::fs::read_dir(&a).unwrap().flatten().map(|e| e.file_name().to_string_lossy().into_owned()) {
            if f.starts_with("optimizer-") {
                let (x, y) = (tensors(&a.join(&f)), tensors(&b.join(&f)));
                for k in STATE {
                    assert_eq!(abs_diff(&x[k], &y[k]), 0.0, "{shard}: {f}:{k}");
                }
            }
        }
    }
}

/// An optimizer file naming an order this build does not know is refused,
/// naming the layout mismatch, rather than read in the wrong places.
#[test]
fn an_unknown_flat_order_is_refused_naming_it() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    write_dataset(&data, 6, 6);
    let out = tmp.path().join("run");
    let cfg = |steps: u64| config(&data, &out, &[&format!("job.steps={steps}"), "parallel.shard=\"optimizer\""]);
    run_threads(&cfg(2), 2, stop()).unwrap();
    let ckpt = checkpoint::latest(&out.join("checkpoints")).unwrap();
    let mut digests = vec![];
    for r in 0..2 {
        let f = ckpt.join(checkpoint::optimizer_file(r, 2));
        let (t, mut meta) = checkpoint::read_tensors(&f).unwrap();
        meta.insert("order".into(), "zigzag".into());
        checkpoint::write_tensors(&f, &t, meta).unwrap();
        digests.push(manifest::digest_file(&f).unwrap());
    }
    let mp = ckpt.join(checkpoint::MANIFEST);
    let mut m: manifest::Manifest = serde_json::from_slice(&std::fs::read(&mp).unwrap()).unwrap();
    for d in &mut m.files {
        if let Some(n) = digests.iter().find(|n| n.name == d.name) {
            *d = n.clone();
        }
    }
    std::fs::write(&mp, serde_json::to_vec_pretty(&m).unwrap()).unwrap();
    let e = run_threads(&cfg(4), 2, stop()).unwrap_err().to_string();
    assert!(e.contains("zigzag") && e.contains("layout") && e.contains("Backward"), "{e}");
}
