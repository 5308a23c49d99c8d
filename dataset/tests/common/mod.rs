//! Fixture builders shared by the integration tests: tiny clips whose values
//! encode (clip number, element), so tests can check content, not just shapes.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use nf_dataset::writer::{write_shard, ClipRecord, WriterOptions};
use nf_dataset::{DataConfig, Expect};

/// Tiny geometry: 4 channels, 12 frames, 8×8.
pub const C: usize = 4;
pub const F: usize = 12;
pub const H: usize = 8;
pub const W: usize = 8;
/// Text [L, D] and actions (A, dim) of the tiny model preset.
pub const TEXT: (usize, usize) = (4, 16);
pub const ACT: (usize, usize) = (2, 4);

/// Value of element `i` of clip `n`: n + i/1e5 (exact enough in f32 for small n, i).
pub fn value(n: usize, i: usize) -> f32 {
    n as f32 + i as f32 * 1e-5
}

/// Clip number `n` with text and actions, `[C, F, H, W]` f32.
pub fn clip(n: usize) -> ClipRecord {
    clip_shaped(n, [C, F, H, W])
}

pub fn clip_shaped(n: usize, shape: [usize; 4]) -> ClipRecord {
    let count: usize = shape.iter().product();
    let lat: Vec<f32> = (0..count).map(|i| value(n, i)).collect();
    let f = shape[1];
    ClipRecord::from_f32(format!("clip-{n:05}"), &lat, shape, 12.0)
        .with_text((0..TEXT.0 * TEXT.1).map(|i| n as f32 + i as f32 * 1e-3).collect(), [TEXT.0, TEXT.1])
        .with_actions((0..f * ACT.0 * ACT.1).map(|i| -(n as f32) - i as f32 * 1e-3).collect(), [f, ACT.0, ACT.1])
}

/// Blob bytes of one tiny clip (latent + text + actions).
pub fn clip_bytes() -> usize {
    clip(0).blob_bytes()
}

/// Writes `files` shards of `rows` clips each, `rows_per_group` clips per row
/// group, numbering clips from 0 across files. Returns the shard paths.
pub fn write_set(dir: &Path, files: usize, rows: usize, rows_per_group: usize) -> Vec<PathBuf> {
    let opts = WriterOptions { row_group_bytes: rows_per_group * clip_bytes(), ..Default::default() };
    (0..files)
        .map(|fi| {
            let p = dir.join(format!("shard-{fi:03}.parquet"));
            let clips = (0..rows).map(|r| clip(fi * rows + r)).collect();
            write_shard(&p, clips, &opts).unwrap();
            p
        })
        .collect()
}

pub fn expect() -> Expect {
    Expect { channels: C, text: Some(TEXT), actions: Some(ACT) }
}

pub fn config(dir: &Path) -> DataConfig {
    DataConfig { urls: vec![dir.display().to_string()], frames: 8, shuffle_buffer: 4, prefetch: 2, ..Default::default() }
}

/// Clip number from a clip id `clip-00042`.
pub fn number(id: &str) -> usize {
    id.trim_start_matches("clip-").parse().unwrap()
}
