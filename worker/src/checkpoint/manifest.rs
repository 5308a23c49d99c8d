//! `manifest.json`: the name, size and SHA-256 of every file of a
//! checkpoint (`train_state.json` included), and the verification that a
//! `step-N/` directory still holds exactly those bytes.
//!
//! ```text
//! {"version": 1, "step": 120, "files": [
//!   {"name": "model.safetensors", "bytes": 1234, "sha256": "9f86d0…"},
//!   {"name": "optimizer-00000-of-00002.safetensors", ...},
//!   {"name": "optimizer-00001-of-00002.safetensors", ...},
//!   {"name": "train_state.json", ...}]}
//! ```
//!
//! Each rank hashes the files it wrote by reading them back after the fsync
//! (so the digest is of what the disk holds, and N ranks hash their shards
//! in parallel instead of rank 0 reading the whole checkpoint), and the
//! digests reach rank 0 through the collective; rank 0 adds
//! `train_state.json` and writes the manifest last, before the rename.
//!
//! [`verify`] checks every listed size (a `stat`, so truncation is found
//! before anything is read), `train_state.json`'s digest and contents, that
//! the manifest lists every file a resume reads, then every digest (each
//! file read once). A job splits the last part over its ranks
//! ([`precheck`] on rank 0, [`shares`], [`check_digests`]), so no rank reads
//! much more than its share while the others wait in a collective. Checkpoints written
//! before manifests existed (train-state version 1, no `manifest.json`) are
//! accepted as *unverified* after a structural check (each safetensors
//! file's header parses and the file is as long as the header says); a
//! checkpoint of version 2 or later without a manifest is invalid.

use std::collections::HashSet;
use std::fs::{self, File};
use std::io::Read;
use std::path::Path;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::{invalid, io, optimizer_file, CheckpointError, TrainState};

/// File name of the manifest in a checkpoint directory.
pub const MANIFEST: &str = "manifest.json";
/// Format version of [`Manifest`].
pub const MANIFEST_VERSION: u32 = 1;
/// The train-state version from which a checkpoint must have a manifest.
pub const FIRST_VERSION_WITH_MANIFEST: u32 = 2;

/// One file of a checkpoint.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileDigest {
    /// Name inside the checkpoint directory (no directories).
    pub name: String,
    /// Size in bytes.
    pub bytes: u64,
    /// SHA-256 of the contents, lowercase hex.
    pub sha256: String,
}

/// Contents of `manifest.json`.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub version: u32,
    /// The step of the checkpoint (equals `train_state.json`'s).
    pub step: u64,
    /// Every file, sorted by name.
    pub files: Vec<FileDigest>,
}

/// How a checkpoint passed [`verify`].
#[derive(Clone, Debug, PartialEq)]
pub struct Verified {
    pub state: TrainState,
    /// Written before manifests existed: structure checked, contents not.
    pub unverified_legacy: bool,
}

/// Read buffer of [`digest_file`]: large reads keep SHA-256, not syscalls, the cost.
const HASH_CHUNK_BYTES: usize = 1 << 20;

/// Size and SHA-256 of `path` (read once, streaming).
pub fn digest_file(path: &Path) -> Result<FileDigest, CheckpointError> {
    let name =
        path.file_name().map(|n| n.to_string_lossy().into_owned()).ok_or_else(|| invalid(path, "no file name"))?;
    let mut f = File::open(path).map_err(io(path))?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; HASH_CHUNK_BYTES];
    let mut bytes = 0u64;
    loop {
        let n = match f.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(io(path)(e)),
        };
        h.update(&buf[..n]);
        bytes += n as u64;
    }
    Ok(FileDigest { name, bytes, sha256: hex::encode(h.finalize()) })
}

/// The files a resume of `state` reads: the weights and every optimizer shard.
pub fn required_files(state: &TrainState) -> Vec<String> {
    let world = if state.shard.sharded() { state.world } else { 1 };
    let mut v = vec!["model.safetensors".to_string()];
    v.extend((0..world).map(|r| optimizer_file(r, world)));
    v
}

/// A manifest file name must name a file in the directory itself.
fn plain_name(name: &str) -> bool {
    !name.is_empty()
        && name != "."
        && name != ".."
        && !name.contains('/')
        && !name.contains('\\')
        && !name.contains('\0')
}

/// The manifest of `files` (sorted by name) for `step`; names must be plain
/// and unique and cover `required`.
pub fn build(
    step: u64,
    mut files: Vec<FileDigest>,
    required: &[String],
    dir: &Path,
) -> Result<Manifest, CheckpointError> {
    files.sort_by(|a, b| a.name.cmp(&b.name));
    for w in files.windows(2) {
        if w[0].name == w[1].name {
            return Err(invalid(&dir.join(&w[0].name), "reported twice for the manifest"));
        }
    }
    if let Some(f) = files.iter().find(|f| !plain_name(&f.name)) {
        return Err(invalid(dir, format!("manifest entry {:?} is not a plain file name", f.name)));
    }
    let have: HashSet<&str> = files.iter().map(|f| f.name.as_str()).collect();
    if let Some(missing) = required.iter().find(|r| !have.contains(r.as_str())) {
        return Err(invalid(
            &dir.join(missing),
            "no rank reported this file's digest; the checkpoint would be incomplete",
        ));
    }
    Ok(Manifest { version: MANIFEST_VERSION, step, files })
}

fn short(hex: &str) -> &str {
    &hex[..hex.len().min(16)]
}

/// Reads `dir/manifest.json` and checks what is cheap: its names, every
/// listed size (a `stat`), and `train_state.json`'s digest (a small file,
/// hashed before its contents are trusted).
fn read_manifest(dir: &Path) -> Result<Manifest, CheckpointError> {
    let mp = dir.join(MANIFEST);
    let text = fs::read(&mp).map_err(io(&mp))?;
    let m: Manifest = serde_json::from_slice(&text).map_err(|e| invalid(&mp, format!("not a valid manifest: {e}")))?;
    if m.version != MANIFEST_VERSION {
        return Err(invalid(&mp, format!("manifest version {} (this build reads {MANIFEST_VERSION})", m.version)));
    }
    let mut seen = HashSet::new();
    for f in &m.files {
        if !plain_name(&f.name) || !seen.insert(f.name.as_str()) {
            return Err(invalid(&mp, format!("entry {:?} is not a plain, unique file name", f.name)));
        }
    }
    // Sizes first: a truncated file is found with a stat, before any hashing.
    for f in &m.files {
        let p = dir.join(&f.name);
        let len = fs::metadata(&p)
            .map_err(|e| invalid(&p, format!("listed in the manifest ({} bytes) but unreadable: {e}", f.bytes)))?
            .len();
        if len != f.bytes {
            return Err(invalid(&p, format!("{len} bytes, the manifest says {} (truncated or overwritten)", f.bytes)));
        }
    }
    let state = m
        .files
        .iter()
        .find(|f| f.name == "train_state.json")
        .ok_or_else(|| invalid(&mp, "does not list train_state.json"))?;
    check_digests(dir, std::slice::from_ref(state))?;
    Ok(m)
}

/// Hashes `files` of `dir` (each read once) against their manifest entries.
pub fn check_digests(dir: &Path, files: &[FileDigest]) -> Result<(), CheckpointError> {
    for f in files {
        let p = dir.join(&f.name);
        let d = digest_file(&p)?;
        if d.sha256 != f.sha256 {
            return Err(invalid(
                &p,
                format!(
                    "SHA-256 {}…, the manifest says {}… (the file changed after it was written)",
                    short(&d.sha256),
                    short(&f.sha256)
                ),
            ));
        }
        if d.bytes != f.bytes {
            return Err(invalid(&p, format!("{} bytes while hashing, the manifest says {}", d.bytes, f.bytes)));
        }
    }
    Ok(())
}

/// Structural check of a safetensors file without a digest: the header
/// parses and the file is exactly as long as the header's offsets say.
fn check_safetensors_shape(p: &Path) -> Result<(), CheckpointError> {
    let mut f = File::open(p).map_err(io(p))?;
    let len = f.metadata().map_err(io(p))?.len();
    let mut n8 = [0u8; 8];
    f.read_exact(&mut n8).map_err(|e| invalid(p, format!("{len} bytes: no safetensors header ({e})")))?;
    let n = u64::from_le_bytes(n8);
    if n > len.saturating_sub(8) || n > 100 << 20 {
        return Err(invalid(p, format!("{len} bytes, but the safetensors header alone claims {n} (truncated?)")));
    }
    let mut header = vec![0u8; n as usize];
    f.read_exact(&mut header).map_err(|e| invalid(p, format!("reading the safetensors header: {e}")))?;
    let v: serde_json::Value =
        serde_json::from_slice(&header).map_err(|e| invalid(p, format!("safetensors header: {e}")))?;
    let obj = v.as_object().ok_or_else(|| invalid(p, "safetensors header is not an object"))?;
    let mut end = 0u64;
    for (k, t) in obj.iter().filter(|(k, _)| *k != "__metadata__") {
        let off = t.get("data_offsets").and_then(|o| o.as_array()).and_then(|a| a.get(1)).and_then(|e| e.as_u64());
        end = end.max(off.ok_or_else(|| invalid(p, format!("tensor {k:?} has no data_offsets")))?);
    }
    let want = 8 + n + end;
    if len != want {
        return Err(invalid(p, format!("{len} bytes, the safetensors header says {want} (truncated or overwritten)")));
    }
    Ok(())
}

/// What [`precheck`] found: a manifest whose large files still need
/// hashing, or a checkpoint from before manifests (checked as far as it can be).
#[derive(Clone, Debug, PartialEq)]
pub enum Prechecked {
    Listed { manifest: Manifest, state: TrainState },
    Legacy(TrainState),
}

/// Everything [`verify`] checks except the digests of the files other
/// than `train_state.json`: the manifest, every size, `train_state.json`
/// (digest, then contents), and that every file a resume reads is listed.
pub fn precheck(dir: &Path) -> Result<Prechecked, CheckpointError> {
    let sp = dir.join("train_state.json");
    if !dir.join(MANIFEST).exists() {
        if !sp.exists() {
            return Err(invalid(dir, format!("neither {MANIFEST} nor train_state.json: not a complete checkpoint")));
        }
        let state = super::read_train_state(dir)?;
        if state.version >= FIRST_VERSION_WITH_MANIFEST {
            return Err(invalid(
                &dir.join(MANIFEST),
                format!("missing (train_state.json is version {}, which is committed with a manifest)", state.version),
            ));
        }
        for f in required_files(&state) {
            check_safetensors_shape(&dir.join(f))?;
        }
        return Ok(Prechecked::Legacy(state));
    }
    let m = read_manifest(dir)?;
    let state = super::read_train_state(dir)?;
    if state.step != m.step {
        return Err(invalid(&sp, format!("step {}, {MANIFEST} says {}", state.step, m.step)));
    }
    for f in required_files(&state) {
        if !m.files.iter().any(|d| d.name == f) {
            return Err(invalid(&dir.join(&f), format!("needed to resume but not listed in {MANIFEST}")));
        }
    }
    Ok(Prechecked::Listed { manifest: m, state })
}

/// Checks checkpoint `dir` in this process (see the module doc) and
/// returns its train state. An `Err` names the file that is wrong and how
/// (expected vs actual size or digest).
pub fn verify(dir: &Path) -> Result<Verified, CheckpointError> {
    match precheck(dir)? {
        Prechecked::Legacy(state) => Ok(Verified { state, unverified_legacy: true }),
        Prechecked::Listed { manifest, state } => {
            check_digests(dir, &manifest.files)?;
            Ok(Verified { state, unverified_legacy: false })
        }
    }
}

/// `files` split over `world` ranks for hashing, largest first onto the
/// least-loaded rank (a deterministic function of the list).
pub fn shares(files: &[FileDigest], world: usize) -> Vec<Vec<FileDigest>> {
    let mut order: Vec<&FileDigest> = files.iter().collect();
    order.sort_by(|a, b| b.bytes.cmp(&a.bytes).then_with(|| a.name.cmp(&b.name)));
    let mut out = vec![vec![]; world.max(1)];
    let mut load = vec![0u64; world.max(1)];
    for f in order {
        let r = (0..load.len()).min_by_key(|&r| (load[r], r)).expect("at least one rank");
        load[r] += f.bytes;
        out[r].push(f.clone());
    }
    out
}
