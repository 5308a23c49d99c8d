//! Checkpoints: `step-N/` directories written atomically, each with a
//! manifest of its files' SHA-256 digests, a `latest` pointer, rotation,
//! verified resume with fallback, and resharding of optimizer state
//! (across worlds, shard modes and flat parameter orders).
//!
//! ```text
//! <dir>/step-00000120/model.safetensors            full fp32 weights by parameter name (candle / PyTorch)
//! <dir>/step-00000120/optimizer-00000-of-00002.safetensors   master/exp_avg/exp_avg_sq of one shard
//! <dir>/step-00000120/train_state.json            step, data cursor, counters (version 2)
//! <dir>/step-00000120/manifest.json               name, size, SHA-256 of every file above; written last
//! <dir>/latest                                     "step-00000120\n", replaced atomically after the rename
//! <dir>/step-00000100.invalid/                     a checkpoint that failed verification, set aside
//! ```
//! Protocol: every rank writes its files into `step-N.partial/`, fsyncs
//! them, and hashes them by reading them back; the digests go to rank 0
//! through the collective. Rank 0 then writes `train_state.json`, then
//! `manifest.json` (covering every rank's files and `train_state.json`),
//! fsyncs the directory, renames it to `step-N/`, fsyncs the parent, and
//! only then replaces `latest` (write `latest.tmp`, fsync, rename, fsync).
//! A crash at any point leaves `latest` naming the previous complete
//! checkpoint; `*.partial` directories are ignored and removed at the next
//! start.
//!
//! Resume ([`resume::agree`]: rank 0 decides, every rank hashes a share of
//! the files, all load the same checkpoint): every file of the candidate is
//! checked against its manifest (sizes, then digests: each file is read
//! once; [`manifest`]). `latest`'s target is tried first, then every other
//! `step-N/`, newest first; one that fails is skipped with a warning naming
//! the file and what was wrong, and set aside as `step-N.invalid` once an
//! older one is resumed (so rotation never counts it). No valid checkpoint
//! among existing ones is exit 8, as is a `checkpoint.resume = { path = ... }`
//! that fails verification.
//! Checkpoints written before manifests (train-state version 1) are
//! accepted after a structural check, with a warning that they are
//! unverified.
//!
//! Rotation (`keep`) runs after each commit: the checkpoint just written
//! (hashed from the disk, so verified) and the `keep - 1` newest older ones
//! stay; directories of later steps (a run resumed from an older
//! checkpoint) are left alone until a save of their step replaces them.

use std::collections::HashMap;
use std::fs::{self, File};
use std::io::Write;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::flat::ParamIndex;
use crate::order::FlatOrder;
use crate::parallel::{FlatLayout, ShardMode};

pub mod manifest;
pub mod resume;

pub use manifest::{FileDigest, MANIFEST};

#[derive(Debug, Error)]
pub enum CheckpointError {
    #[error("checkpoint {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("checkpoint {path}: {msg}")]
    Invalid { path: PathBuf, msg: String },
    #[error("checkpoint tensors: {0}")]
    Tensor(#[from] candle_core::Error),
}

impl CheckpointError {
    /// The same error, rebuilt (errors that wrap I/O and tensor errors are
    /// not `Clone`): kind and message are kept.
    pub fn duplicate(&self) -> Self {
        match self {
            CheckpointError::Io { path, source } => CheckpointError::Io {
                path: path.clone(),
                source: std::io::Error::new(source.kind(), source.to_string()),
            },
            CheckpointError::Invalid { path, msg } => CheckpointError::Invalid { path: path.clone(), msg: msg.clone() },
            CheckpointError::Tensor(e) => CheckpointError::Tensor(candle_core::Error::Msg(e.to_string())),
        }
    }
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

/// 2: committed with a `manifest.json` (1: before manifests).
pub const TRAIN_STATE_VERSION: u32 = 2;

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
pub fn write_tensors(
    path: &Path,
    tensors: &HashMap<String, Tensor>,
    meta: HashMap<String, String>,
) -> Result<(), CheckpointError> {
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

/// A safetensors file's tensors by name, and its metadata.
pub type TensorsAndMeta = (HashMap<String, Tensor>, HashMap<String, String>);

/// Reads all tensors of a safetensors file (and its metadata).
pub fn read_tensors(path: &Path) -> Result<TensorsAndMeta, CheckpointError> {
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

/// Rank 0, after every rank's files are in `partial` and their digests
/// (`files`, from every rank) are in: `train_state.json`, the manifest,
/// rename, pointer, rotation. Returns the final directory.
pub fn commit(
    root: &Path,
    partial: &Path,
    state: &TrainState,
    files: Vec<FileDigest>,
    keep: usize,
) -> Result<PathBuf, CheckpointError> {
    let json = serde_json::to_vec_pretty(state).expect("train state serialises");
    let sp = partial.join("train_state.json");
    write_synced(&sp, &json)?;
    let mut files = files;
    files.push(manifest::digest_file(&sp)?);
    let mut required = manifest::required_files(state);
    required.push("train_state.json".into());
    let m = manifest::build(state.step, files, &required, partial)?;
    write_synced(&partial.join(MANIFEST), &serde_json::to_vec_pretty(&m).expect("manifest serialises"))?;
    fsync_dir(partial)?;
    let fin = root.join(step_name(state.step));
    if fin.exists() {
        fs::remove_dir_all(&fin).map_err(io(&fin))?;
    }
    fs::rename(partial, &fin).map_err(io(&fin))?;
    fsync_dir(root)?;
    set_latest(root, &step_name(state.step))?;
    prune(root, state.step, keep.max(1))?;
    Ok(fin)
}

/// Points `latest` at `name` (atomically: `latest.tmp`, fsync, rename, fsync).
pub fn set_latest(root: &Path, name: &str) -> Result<(), CheckpointError> {
    let tmp = root.join("latest.tmp");
    write_synced(&tmp, format!("{name}\n").as_bytes())?;
    fs::rename(&tmp, root.join("latest")).map_err(io(root))?;
    fsync_dir(root)
}

/// The step of a checkpoint directory name: `step-<digits>` exactly
/// (`.partial` and `.invalid` directories are not checkpoints).
pub fn parse_step_name(name: &str) -> Option<u64> {
    let digits = name.strip_prefix("step-")?;
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    digits.parse().ok()
}

/// Whether `dir` looks committed: a manifest, or (written before
/// manifests) a `train_state.json`. Says nothing about its contents.
fn looks_complete(dir: &Path) -> bool {
    dir.join(MANIFEST).is_file() || dir.join("train_state.json").is_file()
}

/// Every `step-N/` directory of `root`, complete or not, oldest first.
pub fn step_dirs(root: &Path) -> Vec<(u64, PathBuf)> {
    let mut out = vec![];
    if let Ok(rd) = fs::read_dir(root) {
        for e in rd.flatten() {
            let name = e.file_name().to_string_lossy().to_string();
            if let Some(n) = parse_step_name(&name) {
                if e.path().is_dir() {
                    out.push((n, e.path()));
                }
            }
        }
    }
    out.sort();
    out
}

/// Complete-looking checkpoints of `root` (see [`looks_complete`]), oldest first.
pub fn complete(root: &Path) -> Vec<(u64, PathBuf)> {
    step_dirs(root).into_iter().filter(|(_, p)| looks_complete(p)).collect()
}

/// The checkpoint `latest` names (if complete-looking), else the newest
/// complete-looking one. Cheap (no hashing): for tools that read a
/// checkpoint; a resume goes through [`resume::choose`], which verifies.
pub fn latest(root: &Path) -> Option<PathBuf> {
    if let Some(name) = pointer(root) {
        let p = root.join(&name);
        if parse_step_name(&name).is_some() && looks_complete(&p) {
            return Some(p);
        }
        tracing::warn!(
            "checkpoint pointer {}/latest names {name:?}, which is not a complete checkpoint",
            root.display()
        );
    }
    complete(root).pop().map(|(_, p)| p)
}

/// The step of [`latest`]: where a resume of `root` starts (a kill between
/// a checkpoint's rename and the pointer's update leaves it on the one
/// before).
pub fn latest_step(root: &Path) -> Option<u64> {
    parse_step_name(latest(root)?.file_name()?.to_str()?)
}

/// What `root/latest` says, trimmed, if it is readable.
pub fn pointer(root: &Path) -> Option<String> {
    fs::read_to_string(root.join("latest")).ok().map(|s| s.trim().to_string())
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

/// Rotation after the commit of `committed`: it and the `keep - 1` newest
/// complete checkpoints before it stay, older ones go. Later steps are not
/// touched (they are from a run this one diverged from).
fn prune(root: &Path, committed: u64, keep: usize) -> Result<(), CheckpointError> {
    let older: Vec<(u64, PathBuf)> = complete(root).into_iter().filter(|(s, _)| *s < committed).collect();
    let stay = keep.saturating_sub(1);
    if older.len() > stay {
        for (_, p) in &older[..older.len() - stay] {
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

/// Metadata stored with each optimizer shard: its rank, the layout it was
/// cut from, and the flat parameter order of that layout
/// ([`crate::order::FlatOrder`]; files without an `order` are in sorted-name order).
pub fn optimizer_meta(rank: usize, layout: &FlatLayout, shard: ShardMode, order: FlatOrder) -> HashMap<String, String> {
    let mut m = HashMap::new();
    m.insert("rank".into(), rank.to_string());
    m.insert("world".into(), layout.world.to_string());
    m.insert("shard".into(), serde_json::to_string(&shard).unwrap());
    m.insert("layout".into(), serde_json::to_string(layout).unwrap());
    m.insert("order".into(), order.name().into());
    m
}

/// Loads the optimizer state of `dir` as this rank needs it under
/// `layout`/`shard` and `index`'s flat order, resharding when the saved
/// world or mode differ and converting by parameter name when the saved
/// order does (a checkpoint written in sorted-name order, before the flat
/// space followed the backward: `crate::order`). Returns (master,
/// exp_avg, exp_avg_sq, t) as flat f32 tensors on CPU: this rank's shard
/// if `shard` is `Optimizer` or `Full`, the full space otherwise. The
/// units a `Full` checkpoint was cut in are [`crate::fsdp::Units`] of
/// `index` in the saved order.
pub fn load_optimizer(
    dir: &Path,
    saved: &TrainState,
    layout: &FlatLayout,
    shard: ShardMode,
    rank: usize,
    index: &ParamIndex,
) -> Result<(Tensor, Tensor, Tensor, u64), CheckpointError> {
    let saved_world = if saved.shard.sharded() { saved.world } else { 1 };
    // a unit layout is fixed by the model and the world; a bucket layout also by bucket_elems
    let same_cut = shard == ShardMode::Full || saved.bucket_elems == layout.bucket_elems;
    let same = saved.shard == shard && saved_world == layout.world && same_cut;
    let read = |r: usize| -> Result<TensorsAndMeta, CheckpointError> {
        read_tensors(&dir.join(optimizer_file(r, saved_world)))
    };
    let pick = |t: &HashMap<String, Tensor>, k: &str, p: &Path| -> Result<Tensor, CheckpointError> {
        t.get(k).cloned().ok_or_else(|| invalid(p, format!("no `{k}` tensor")))
    };
    let step_of = |t: &HashMap<String, Tensor>, p: &Path| -> Result<u64, CheckpointError> {
        let v = pick(t, "step", p)?
            .flatten_all()
            .and_then(|s| s.to_vec1::<i64>())
            .map_err(|e| invalid(p, e.to_string()))?;
        v.first().map(|&s| s as u64).ok_or_else(|| invalid(p, "empty `step`"))
    };
    let order_of = |m: &HashMap<String, String>, p: &Path| -> Result<FlatOrder, CheckpointError> {
        FlatOrder::from_meta(m.get("order").map(String::as_str)).map_err(|e| {
            invalid(p, format!("optimizer state layout: {e}; this run lays parameters out in {:?} order", index.order))
        })
    };
    if same && shard.sharded() || saved_world == 1 && shard == ShardMode::None {
        let r = if shard.sharded() { rank } else { 0 };
        let p = dir.join(optimizer_file(r, saved_world));
        let (t, meta) = read(r)?;
        if order_of(&meta, &p)? == index.order {
            let (a, b, c) = (pick(&t, "master", &p)?, pick(&t, "exp_avg", &p)?, pick(&t, "exp_avg_sq", &p)?);
            return Ok((a, b, c, step_of(&t, &p)?));
        }
        // another flat order: converted below, through the full space
    }
    // Reshard: rebuild the full space from every saved shard (in the saved
    // order), lay it out in ours by name, then cut our part.
    let mut parts: [Vec<Tensor>; 3] = [vec![], vec![], vec![]];
    let (mut t, mut saved_order) = (0, None);
    for r in 0..saved_world {
        let p = dir.join(optimizer_file(r, saved_world));
        let (ts, meta) = read(r)?;
        let o = order_of(&meta, &p)?;
        if *saved_order.get_or_insert(o) != o {
            return Err(invalid(
                &p,
                format!("optimizer state layout: {o:?} order, rank 0's file is in {saved_order:?} order"),
            ));
        }
        for (i, k) in ["master", "exp_avg", "exp_avg_sq"].iter().enumerate() {
            parts[i].push(pick(&ts, k, &p)?);
        }
        t = step_of(&ts, &p)?;
    }
    let saved_order = saved_order.unwrap_or(index.order);
    let saved_index = index.in_order(saved_order);
    let old = match saved.shard {
        ShardMode::Full => {
            let old = FlatLayout::from_units(&crate::fsdp::Units::new(&saved_index).lens(), saved_world)
                .map_err(|e| invalid(dir, format!("saved optimizer layout: {e}")))?;
            if old.numel != layout.numel {
                return Err(invalid(
                    dir,
                    format!(
                        "saved with shard = \"full\" over units of {} values, this model has {}",
                        old.numel, layout.numel
                    ),
                ));
            }
            old
        }
        _ => FlatLayout::new(layout.numel, saved.bucket_elems, saved_world)
            .map_err(|e| invalid(dir, format!("saved optimizer layout: {e}")))?,
    };
    let full = |v: &[Tensor]| {
        let flat = crate::flat::unshard(v, &old)?;
        if saved_order == index.order {
            Ok(flat)
        } else {
            crate::flat::reorder(&flat, &saved_index, index)
        }
    };
    let full = |v: &[Tensor]| full(v).map_err(|e: candle_core::Error| invalid(dir, e.to_string()));
    let (fm, fa, fs) = (full(&parts[0])?, full(&parts[1])?, full(&parts[2])?);
    if saved_order != index.order {
        tracing::info!(
            "optimizer state of {} converted by parameter name from {:?} to {:?} order",
            dir.display(),
            saved_order,
            index.order
        );
    }
    tracing::info!(
        "resharding optimizer state from {} shard(s) ({:?}) to world {} ({:?})",
        saved_world,
        saved.shard,
        layout.world,
        shard
    );
    match shard {
        ShardMode::None => Ok((fm, fa, fs, t)),
        ShardMode::Optimizer | ShardMode::Full => {
            let cut = |x: &Tensor| crate::flat::shard_of(x, layout, rank).map_err(|e| invalid(dir, e.to_string()));
            Ok((cut(&fm)?, cut(&fa)?, cut(&fs)?, t))
        }
    }
}

#[cfg(test)]
mod tests;
