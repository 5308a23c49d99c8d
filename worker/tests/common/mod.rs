//! Fixtures for the trainer's integration tests: a real Parquet set and run configs.
#![allow(dead_code)]

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

use candle_core::Tensor;
use nf_dataset::{ClipRecord, WriterOptions};
use nf_model::Rng;
use nf_worker::{RunConfig, StopFlag};

/// Writes `clips` random clips (tiny preset shapes: 4 channels, `frames`
/// frames of 4×4 latents, text 4×16, 2 actions of 4 per frame) as two shards.
pub fn write_dataset(dir: &Path, clips: usize, frames: usize) {
    std::fs::create_dir_all(dir).unwrap();
    let mut rng = Rng::new(1234);
    let mut recs = vec![];
    for i in 0..clips {
        let lat = rng.normals_f32(4 * frames * 16);
        recs.push(
            ClipRecord::from_f32(format!("clip-{i:04}"), &lat, [4, frames, 4, 4], 25.0)
                .with_text(rng.normals_f32(4 * 16), [4, 16])
                .with_actions(rng.normals_f32(frames * 2 * 4), [frames, 2, 4]),
        );
    }
    let half = recs.len() / 2;
    let second = recs.split_off(half);
    let opts = WriterOptions { row_group_bytes: 4096, ..Default::default() };
    nf_dataset::writer::write_shard(&dir.join("a.parquet"), recs, &opts).unwrap();
    nf_dataset::writer::write_shard(&dir.join("b.parquet"), second, &opts).unwrap();
}

/// A tiny run over `data` writing into `out`.
pub fn config(data: &Path, out: &Path, extra: &[&str]) -> RunConfig {
    let mut o: Vec<String> = vec![
        format!("data.urls=[\"{}\"]", data.display()),
        format!("job.out_dir=\"{}\"", out.display()),
        "data.frames=4".into(),
        "data.streams=2".into(),
        "data.shuffle_buffer=4".into(),
        "job.steps=5".into(),
        "job.log_every=1".into(),
        "metrics.port=0".into(),
        "metrics.peak_flops=1e9".into(),
        "checkpoint.every=0".into(),
        "optimizer.warmup_steps=2".into(),
        "optimizer.lr=1e-3".into(),
        "parallel.collective_timeout_ms=60000".into(),
    ];
    o.extend(extra.iter().map(|s| s.to_string()));
    RunConfig::from_toml_str("[model]\npreset = \"tiny\"\n", "test", &o).unwrap()
}

pub fn stop() -> Arc<StopFlag> {
    Arc::new(StopFlag::default())
}

/// The final weights of a run.
pub fn final_weights(out: &Path) -> HashMap<String, Tensor> {
    let ckpt = nf_worker::checkpoint::latest(&out.join("checkpoints")).expect("a checkpoint");
    nf_worker::checkpoint::read_tensors(&ckpt.join("model.safetensors")).unwrap().0
}

/// Largest absolute difference over all tensors (names must match).
pub fn max_abs_diff(a: &HashMap<String, Tensor>, b: &HashMap<String, Tensor>) -> f32 {
    assert_eq!(a.len(), b.len());
    let mut worst = 0f32;
    for (k, x) in a {
        let y = b.get(k).unwrap_or_else(|| panic!("missing {k}"));
        let d = (x - y).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        worst = worst.max(d);
    }
    worst
}

/// The `n` tensors that differ most (name, max |Δ|, max |a|).
pub fn worst_tensors(a: &HashMap<String, Tensor>, b: &HashMap<String, Tensor>, n: usize) -> Vec<(String, f32, f32)> {
    let mut v: Vec<(String, f32, f32)> = a
        .iter()
        .map(|(k, x)| {
            let d = (x - &b[k]).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            (k.clone(), d, x.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap())
        })
        .collect();
    v.sort_by(|x, y| y.1.total_cmp(&x.1));
    v.truncate(n);
    v
}

/// Per-step values of a run's metrics log: step, total loss, grad norm.
pub fn step_log(out: &Path) -> Vec<HashMap<&'static str, f64>> {
    let text = std::fs::read_to_string(out.join("metrics.jsonl")).unwrap();
    text.lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            let mut m = HashMap::new();
            m.insert("step", v["step"].as_f64().unwrap());
            m.insert("total", v["losses"]["total"].as_f64().unwrap());
            m.insert("grad_norm", v["grad_norm"].as_f64().unwrap());
            m
        })
        .collect()
}
