//! Checkpoints: `step-N/` directories written atomically, a `latest`
//! pointer, rotation, and resharding of optimizer state on resume.
//!
//! ```text
//! <dir>/step-00000120/model.safetensors            full fp32 weights by parameter name (candle / PyTorch)
//! <dir>/step-00000120/optimizer-00000-of-00002.safetensors   master/exp_avg/exp_avg_sq of one shard
//! <dir>/step-00000120/train_state.json            written last: the directory's completeness marker
//! <dir>/latest                                     "step-00000120\n", replaced atomically after the rename
//! ```
//! Protocol: every rank writes its files into `step-N.partial/` and fsyncs
//! them; rank 0 then writes `train_state.json`, fsyncs the directory,
//! renames it to `step-N/`, fsyncs the parent, and only then replaces
//! `latest` (write `latest.tmp`, fsync, rename, fsync). A crash at any point
//! leaves `latest` naming the previous complete checkpoint; `*.partial`
//! directories are ignored and removed at the next start.

use std::collections::HashMap;
use std::fs::{self, File};
use std::io::Write;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::parallel::{FlatLayout, ShardMode};

#[derive(Debug, Error)]
pub enum CheckpointError {
    #[error("checkpoint {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("checkpoint {path}: {msg}")]
    Invalid { path: PathBuf, msg: String },
    #[error("checkpoint tensors: {0}")]
    Tensor(#[from] candle_core::Error),
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io { path: path.to_path_buf(), source }
}

fn invalid(path: &Path, msg: impl Into<String>) -> CheckpointError {
    CheckpointError::Invalid { path: path.to_path_buf(), msg: msg.into() }
}

/// What is resumed from.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Resume {
    /// The `latest` checkpoint of `dir`, if there is one (a fresh start otherwise).
    #[default]
    Latest,
    /// Always start fresh.
    None,
    /// This checkpoint directory.
    Path(PathBuf),
}

/// `[checkpoint]` of the run config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CheckpointConfig {
    /// Directory of `step-N/` checkpoints; "" = `<job.out_dir>/checkpoints`.
    pub dir: String,
    /// Save every N steps; 0 = only at the end.
    pub every: u64,
    /// Complete checkpoints kept (older ones are deleted); at least 1.
    pub keep: usize,
    pub resume: Resume,
    /// Also save when training finishes.
    pub save_final: bool,
}

impl Default for CheckpointConfig {
    fn default() -> Self {
        Self { dir: String::new(), every: 100, keep: 2, resume: Resume::Latest, save_final: true }
    }
}

/// The small, serde-able state of a run (everything besides tensors).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainState {
    pub version: u32,
    /// Steps completed (the next step to run).
    pub step: u64,
    pub seed: u64,
    /// World size and sharding when saved.
    pub world: usize,
    pub shard: ShardMode,
    /// Gradient bucket size (values) of the optimizer layout.
    pub bucket_elems: usize,
    /// Global data cursor (every virtual stream), from nf-dataset.
    pub data_cursor: serde_json::Value,
    /// SHA-256 of the model + objective + data-order config.
    pub config_hash: String,
    /// SHA-256 of parameter names and shapes.
    pub param_fingerprint: String,
    pub samples_seen: u64,
    pub tokens_seen: u64,
    pub nonfinite_steps: u64,
    pub saved_at_unix: f64,
}

pub const TRAIN_STATE_VERSION: u32 = 1;

pub fn step_name(step: u64) -> String {
    format!("step-{step:08}")
}

pub fn partial_dir(root: &Path, step: u64) -> PathBuf {
    root.join(format!("{}.partial", step_name(step)))
}

pub fn optimizer_file(rank: usize, world: usize) -> String {
    format!("optimizer-{rank:05}-of-{world:05}.safetensors")
}

fn fsync_dir(p: &Path) -> Result<(), CheckpointError> {
    File::open(p).and_then(|f| f.sync_all()).map_err(io(p))
}

fn write_synced(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    let mut f = File::create(path).map_err(io(path))?;
    f.write_all(bytes).map_err(io(path))?;
    f.sync_all().map_err(io(path))
}

/// Writes tensors (with string metadata) to a safetensors file and fsyncs it.
pub fn write_tensors(path: &Path, tensors: &HashMap<String, Tensor>, meta: HashMap<String, String>) -> Result<(), CheckpointError> {
    let mut names: Vec<&String> = tensors.keys().collect();
    names.sort();
    let data: Vec<(String, Tensor)> = names
        .iter()
        .map(|n| tensors[*n].to_device(&Device::Cpu).map(|t| ((*n).clone(), t)))
        .collect::<candle_core::Result<_>>()
        .map_err(|e| invalid(path, e.to_string()))?;
    let meta = if meta.is_empty() { None } else { Some(meta) };
    safetensors::serialize_to_file(data, meta, path).map_err(|e| invalid(path, e.to_string()))?;
    File::open(path).and_then(|f| f.sync_all()).map_err(io(path))
}

/// Reads all tensors of a safetensors file (and its metadata).
pub fn read_tensors(path: &Path) -> Result<(HashMap<String, Tensor>, HashMap<String, String>), CheckpointError> {
    let bytes = fs::read(path).map_err(io(path))?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| invalid(path, e.to_string()))?;
    let meta = meta.metadata().clone().unwrap_or_default();
    let t = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu).map_err(|e| invalid(path, e.to_string()))?;
    Ok((t, meta))
}

/// Creates `step-N.partial/` (rank 0, before the others write into it).
pub fn begin(root: &Path, step: u64) -> Result<PathBuf, CheckpointError> {
    fs::create_dir_all(root).map_err(io(root))?;
    let p = partial_dir(root, step);
    if p.exists() {
        fs::remove_dir_all(&p).map_err(io(&p))?;
    }
    fs::create_dir(&p).map_err(io(&p))?;
    Ok(p)
}

/// Rank 0, after every rank's files are in `partial`: marker, rename,
/// pointer, rotation. Returns the final directory.
pub fn commit(root: &Path, partial: &Path, state: &TrainState, keep: usize) -> Result<PathBuf, CheckpointError> {
    let json = serde_json::to_vec_pretty(state).expect("train state serialises");
    write_synced(&partial.join("train_state.json"), &json)?;
    fsync_dir(partial)?;
    let fin = root.join(step_name(state.step));
    if fin.exists() {
        fs::remove_dir_all(&fin).map_err(io(&fin))?;
    }
    fs::rename(partial, &fin).map_err(io(&fin))?;
    fsync_dir(root)?;
    let tmp = root.join("latest.tmp");
    write_synced(&tmp, format!("{}\n", step_name(state.step)).as_bytes())?;
    fs::rename(&tmp, root.join("latest")).map_err(io(root))?;
    fsync_dir(root)?;
    prune(root, keep.max(1))?;
    Ok(fin)
}

/// Complete checkpoints of `root`, oldest first.
pub fn complete(root: &Path) -> Vec<(u64, PathBuf)> {
    let mut out = vec![];
    if let Ok(rd) = fs::read_dir(root) {
        for e in rd.flatten() {
            let name = e.file_name().to_string_lossy().to_string();
            if let Some(n) = name.strip_prefix("step-").and_then(|s| s.parse::<u64>().ok()) {
                if e.path().join("train_state.json").is_file() {
                    out.push((n, e.path()));
                }
            }
        }
    }
    out.sort();
    out
}

/// The checkpoint `latest` names (if complete), else the newest complete one.
pub fn latest(root: &Path) -> Option<PathBuf> {
    if let Ok(s) = fs::read_to_string(root.join("latest")) {
        let p = root.join(s.trim());
        if s.trim().starts_with("step-") && p.join("train_state.json").is_file() {
            return Some(p);
        }
        tracing::warn!("checkpoint pointer {}/latest names {:?}, which is not a complete checkpoint", root.display(), s.trim());
    }
    complete(root).pop().map(|(_, p)| p)
}

/// Removes `*.partial` directories (a save that crashed) and `latest.tmp`.
pub fn clean_partials(root: &Path) -> Vec<PathBuf> {
    let mut removed = vec![];
    if let Ok(rd) = fs::read_dir(root) {
        for e in rd.flatten() {
            let name = e.file_name().to_string_lossy().to_string();
            if name.starts_with("step-") && name.ends_with(".partial") && fs::remove_dir_all(e.path()).is_ok() {
                removed.push(e.path());
            }
        }
    }
    let _ = fs::remove_file(root.join("latest.tmp"));
    removed
}

fn prune(root: &Path, keep: usize) -> Result<(), CheckpointError> {
    let all = complete(root);
    if all.len() > keep {
        for (_, p) in &all[..all.len() - keep] {
            fs::remove_dir_all(p).map_err(io(p))?;
        }
    }
    Ok(())
}

pub fn read_train_state(dir: &Path) -> Result<TrainState, CheckpointError> {
    let p = dir.join("train_state.json");
    let s = fs::read_to_string(&p).map_err(io(&p))?;
    serde_json::from_str(&s).map_err(|e| invalid(&p, e.to_string()))
}

/// Metadata stored with each optimizer shard.
pub fn optimizer_meta(rank: usize, layout: &FlatLayout, shard: ShardMode) -> HashMap<String, String> {
    let mut m = HashMap::new();
    m.insert("rank".into(), rank.to_string());
    m.insert("world".into(), layout.world.to_string());
    m.insert("shard".into(), serde_json::to_string(&shard).unwrap());
    m.insert("layout".into(), serde_json::to_string(layout).unwrap());
    m
}

/// Loads the optimizer state of `dir` as this rank needs it under
/// `layout`/`shard` (resharding when the saved world or mode differ).
/// Returns (master, exp_avg, exp_avg_sq, t) as flat f32 tensors on CPU:
/// this rank's shard if `shard == Optimizer`, the full space otherwise.
pub fn load_optimizer(
    dir: &Path,
    saved: &TrainState,
    layout: &FlatLayout,
    shard: ShardMode,
    rank: usize,
) -> Result<(Tensor, Tensor, Tensor, u64), CheckpointError> {
    let saved_world = match saved.shard {
        ShardMode::None => 1,
        ShardMode::Optimizer => saved.world,
    };
    let same = saved.shard == shard && saved_world == layout.world && saved.bucket_elems == layout.bucket_elems;
    let read = |r: usize| -> Result<(HashMap<String, Tensor>, HashMap<String, String>), CheckpointError> {
        read_tensors(&dir.join(optimizer_file(r, saved_world)))
    };
    let pick = |t: &HashMap<String, Tensor>, k: &str, p: &Path| -> Result<Tensor, CheckpointError> {
        t.get(k).cloned().ok_or_else(|| invalid(p, format!("no `{k}` tensor")))
    };
    let step_of = |t: &HashMap<String, Tensor>, p: &Path| -> Result<u64, CheckpointError> {
        let v = pick(t, "step", p)?.flatten_all().and_then(|s| s.to_vec1::<i64>()).map_err(|e| invalid(p, e.to_string()))?;
        v.first().map(|&s| s as u64).ok_or_else(|| invalid(p, "empty `step`"))
    };
    if same && shard == ShardMode::Optimizer || saved_world == 1 && shard == ShardMode::None {
        let r = if shard == ShardMode::Optimizer { rank } else { 0 };
        let p = dir.join(optimizer_file(r, saved_world));
        let (t, _) = read(r)?;
        let (a, b, c) = (pick(&t, "master", &p)?, pick(&t, "exp_avg", &p)?, pick(&t, "exp_avg_sq", &p)?);
        return Ok((a, b, c, step_of(&t, &p)?));
    }
    // Reshard: rebuild the full space from every saved shard, then cut ours.
    let old = FlatLayout::new(layout.numel, saved.bucket_elems, saved_world)
        .map_err(|e| invalid(dir, format!("saved optimizer layout: {e}")))?;
    let mut parts: [Vec<Tensor>; 3] = [vec![], vec![], vec![]];
    let mut t = 0;
    for r in 0..saved_world {
        let p = dir.join(optimizer_file(r, saved_world));
        let (ts, _) = read(r)?;
        for (i, k) in ["master", "exp_avg", "exp_avg_sq"].iter().enumerate() {
            parts[i].push(pick(&ts, k, &p)?);
        }
        t = step_of(&ts, &p)?;
    }
    let full = |v: &[Tensor]| crate::flat::unshard(v, &old).map_err(|e| invalid(dir, e.to_string()));
    let (fm, fa, fs) = (full(&parts[0])?, full(&parts[1])?, full(&parts[2])?);
    tracing::info!(
        "resharding optimizer state from {} shard(s) ({:?}) to world {} ({:?})",
        saved_world,
        saved.shard,
        layout.world,
        shard
    );
    match shard {
        ShardMode::None => Ok((fm, fa, fs, t)),
        ShardMode::Optimizer => {
            let cut = |x: &Tensor| crate::flat::shard_of(x, layout, rank).map_err(|e| invalid(dir, e.to_string()));
            Ok((cut(&fm)?, cut(&fa)?, cut(&fs)?, t))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state(step: u64) -> TrainState {
        TrainState {
            version: TRAIN_STATE_VERSION,
            step,
            seed: 0,
            world: 1,
            shard: ShardMode::None,
            bucket_elems: 8,
            data_cursor: serde_json::json!({}),
            config_hash: "h".into(),
            param_fingerprint: "p".into(),
            samples_seen: 0,
            tokens_seen: 0,
            nonfinite_steps: 0,
            saved_at_unix: 0.0,
        }
    }

    #[test]
    fn commit_rotates_and_points_latest() {
        let d = tempfile::tempdir().unwrap();
        for s in [10, 20, 30] {
            let p = begin(d.path(), s).unwrap();
            fs::write(p.join("x"), b"1").unwrap();
            commit(d.path(), &p, &state(s), 2).unwrap();
        }
        let names: Vec<u64> = complete(d.path()).into_iter().map(|(s, _)| s).collect();
        assert_eq!(names, vec![20, 30]);
        assert_eq!(latest(d.path()).unwrap(), d.path().join(step_name(30)));
        assert_eq!(read_train_state(&latest(d.path()).unwrap()).unwrap().step, 30);
    }

    #[test]
    fn a_partial_save_is_ignored_and_cleaned() {
        let d = tempfile::tempdir().unwrap();
        let p = begin(d.path(), 10).unwrap();
        commit(d.path(), &p, &state(10), 3).unwrap();
        // crash after writing files of step 20, before the marker and pointer
        let p = begin(d.path(), 20).unwrap();
        fs::write(p.join("model.safetensors"), b"partial").unwrap();
        assert_eq!(latest(d.path()).unwrap(), d.path().join(step_name(10)));
        assert_eq!(clean_partials(d.path()), vec![p.clone()]);
        assert!(!p.exists());
    }
}
