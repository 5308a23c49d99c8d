//! Fixtures for the trainer's in-process integration tests: a real Parquet
//! set and run configs; the readers of a finished run come from the shared
//! harness (nf-testkit, re-exported).
#![allow(dead_code)]

use std::path::Path;
use std::sync::Arc;

use nf_dataset::{ClipRecord, WriterOptions};
use nf_model::Rng;
use nf_worker::{RunConfig, StopFlag};

// Not every test here reads runs back (bench_step does not).
#[allow(unused_imports)]
pub use nf_testkit::*;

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
