//! Which checkpoint a run resumes from: the newest one that verifies.
//!
//! `checkpoint.resume = "latest"`: `latest`'s target first, then every
//! other `step-N/` directory, newest first. Each is verified
//! ([`super::manifest::verify`]); one that fails is skipped with a warning
//! naming the file and what was wrong. When an older one is chosen, the
//! skipped ones are renamed `step-N.invalid` (kept for inspection, never
//! loaded or counted by rotation again) and `latest` is pointed at the
//! chosen one. No `step-N/` at all is a fresh start; some, none valid, is
//! [`ResumeError::NoneValid`] (exit 8) and nothing is moved.
//! `checkpoint.resume = { path = "..." }` must verify, else
//! [`ResumeError::Invalid`] (exit 8). In a job every rank calls [`agree`]:
//! rank 0 decides and moves things, all ranks share the hashing.

use std::fs;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::manifest::{check_digests, precheck, shares, verify, FileDigest, Prechecked, Verified};
use super::{parse_step_name, pointer, set_latest, step_dirs, CheckpointError, Resume, TrainState};
use crate::collective::{Collective, CollectiveError};

#[derive(Debug, Error, Clone, PartialEq, Serialize, Deserialize)]
pub enum ResumeError {
    #[error("checkpoint.resume names {dir}, which is not a valid checkpoint: {why}")]
    Invalid { dir: PathBuf, why: String },
    #[error(
        "none of the {} checkpoint(s) in {} is valid, so there is nothing safe to resume from:\n  {}\n\
         move them away (or restore the damaged files), or set checkpoint.resume = \"none\" to start over",
        problems.len(),
        root.display(),
        problems.join("\n  ")
    )]
    NoneValid { root: PathBuf, problems: Vec<String> },
}

/// The checkpoint to resume from.
#[derive(Clone, Debug, PartialEq)]
pub struct Chosen {
    pub dir: PathBuf,
    pub state: TrainState,
    /// The newer checkpoints that failed verification (and where they were moved).
    pub skipped: Vec<(PathBuf, String)>,
}

/// Candidate directories of `root` in the order they are tried.
pub fn candidates(root: &Path) -> Vec<PathBuf> {
    let mut dirs: Vec<PathBuf> = step_dirs(root).into_iter().rev().map(|(_, p)| p).collect();
    if let Some(name) = pointer(root).filter(|n| parse_step_name(n).is_some()) {
        if let Some(i) = dirs.iter().position(|d| d.file_name().is_some_and(|f| f.to_string_lossy() == name)) {
            let first = dirs.remove(i);
            dirs.insert(0, first);
        }
    }
    dirs
}

fn accepted(dir: &Path, v: &Verified) {
    if v.unverified_legacy {
        tracing::warn!(
            "checkpoint {} has no manifest (written before checkpoints had one): its files' structure was checked, not their contents",
            dir.display()
        );
    } else {
        tracing::info!("checkpoint {} verified (every file's size and SHA-256 match its manifest)", dir.display());
    }
}

/// `dir` renamed out of the checkpoints' way: `step-N.invalid` (or `.invalid-2`, ...).
fn set_aside(dir: &Path) -> Result<PathBuf, std::io::Error> {
    let name = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let parent = dir.parent().unwrap_or(Path::new("."));
    let mut k = 1;
    loop {
        let to = parent.join(if k == 1 { format!("{name}.invalid") } else { format!("{name}.invalid-{k}") });
        if !to.exists() {
            fs::rename(dir, &to)?;
            return Ok(to);
        }
        k += 1;
    }
}

/// The checkpoint of `root` to resume from under `resume` (see the module
/// doc), verified in this process; `Ok(None)` is a fresh start.
pub fn choose(root: &Path, resume: &Resume) -> Result<Option<Chosen>, ResumeError> {
    match choose_with(root, resume, &mut |d: &Path| Ok::<_, std::convert::Infallible>(verify(d))) {
        Ok(r) => r,
        Err(never) => match never {},
    }
}

/// Verifies one candidate checkpoint: `Ok(verdict)`, or `Err` when the
/// verification itself failed (a collective).
pub type CheckFn<'a, E> = dyn FnMut(&Path) -> Result<Result<Verified, CheckpointError>, E> + 'a;

/// [`choose`] with `check` verifying each candidate (a job spreads the
/// hashing over its ranks); an `Err` of `check` (a failed collective) ends
/// the choice.
pub fn choose_with<E>(
    root: &Path,
    resume: &Resume,
    check: &mut CheckFn<'_, E>,
) -> Result<Result<Option<Chosen>, ResumeError>, E> {
    match resume {
        Resume::None => Ok(Ok(None)),
        Resume::Path(dir) => Ok(match check(dir)? {
            Ok(v) => {
                accepted(dir, &v);
                Ok(Some(Chosen { dir: dir.clone(), state: v.state, skipped: vec![] }))
            }
            Err(e) => Err(ResumeError::Invalid { dir: dir.clone(), why: e.to_string() }),
        }),
        Resume::Latest => {
            let mut problems: Vec<(PathBuf, String)> = vec![];
            for dir in candidates(root) {
                match check(&dir)? {
                    Ok(v) => {
                        accepted(&dir, &v);
                        let skipped = problems.into_iter().map(|(d, why)| set_aside_logged(&d, why)).collect();
                        let name = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
                        if pointer(root).as_deref() != Some(name.as_str()) {
                            if let Err(e) = set_latest(root, &name) {
                                tracing::warn!("could not point {}/latest at {name}: {e}", root.display());
                            }
                        }
                        return Ok(Ok(Some(Chosen { dir, state: v.state, skipped })));
                    }
                    Err(e) => {
                        tracing::warn!("checkpoint {} is invalid, skipped: {e}", dir.display());
                        problems.push((dir, e.to_string()));
                    }
                }
            }
            if problems.is_empty() {
                return Ok(Ok(None));
            }
            Ok(Err(ResumeError::NoneValid {
                root: root.to_path_buf(),
                problems: problems.into_iter().map(|(d, why)| format!("{}: {why}", d.display())).collect(),
            }))
        }
    }
}

/// Why ranks could not agree on a checkpoint.
#[derive(Debug, Error)]
pub enum AgreeError {
    #[error(transparent)]
    Resume(#[from] ResumeError),
    #[error(transparent)]
    Collective(#[from] CollectiveError),
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
}

/// Rank 0's messages while the ranks choose a checkpoint together.
#[derive(Debug, Serialize, Deserialize)]
enum Round {
    /// Hash your share (`shares[rank]`) of `dir`'s files and report.
    Hash { dir: PathBuf, shares: Vec<Vec<FileDigest>> },
    /// The choice (every rank loads this one), or why there is none.
    Done(Result<Option<PathBuf>, ResumeError>),
}

/// A rank's answer to [`Round::Hash`]: `Err((file, what is wrong))`.
type HashReport = Result<(), (PathBuf, String)>;

fn hash_share(dir: &Path, files: &[FileDigest]) -> HashReport {
    check_digests(dir, files).map_err(|e| match e {
        CheckpointError::Invalid { path, msg } => (path, msg),
        CheckpointError::Io { path, source } => (path, source.to_string()),
        CheckpointError::Tensor(t) => (dir.to_path_buf(), t.to_string()),
    })
}

/// Every rank of a job calls this; rank 0 (`primary`) chooses as
/// [`choose`] does, but each candidate's files are hashed by all ranks
/// (largest first onto the least-loaded: [`shares`]), so no rank reads the
/// whole checkpoint while the others wait in a collective. Every rank
/// returns the same checkpoint (the others read its `train_state.json`),
/// the same fresh start, or the same [`ResumeError`].
pub fn agree(
    root: &Path,
    resume: &Resume,
    primary: bool,
    coll: &mut dyn Collective,
) -> Result<Option<(PathBuf, TrainState)>, AgreeError> {
    let world = coll.world();
    if primary {
        let mut check = |dir: &Path| -> Result<Result<Verified, CheckpointError>, CollectiveError> {
            let (manifest, state) = match precheck(dir) {
                Err(e) => return Ok(Err(e)),
                Ok(Prechecked::Legacy(state)) => return Ok(Ok(Verified { state, unverified_legacy: true })),
                Ok(Prechecked::Listed { manifest, state }) => (manifest, state),
            };
            let rest: Vec<FileDigest> = manifest.files.into_iter().filter(|f| f.name != "train_state.json").collect();
            let shares = shares(&rest, world);
            let own = shares[0].clone();
            send(coll, &Round::Hash { dir: dir.to_path_buf(), shares })?;
            let mine = hash_share(dir, &own); // while the others hash theirs
            let reports = coll.all_gather_bytes(&serde_json::to_vec(&mine).expect("a report serialises"))?;
            for (r, b) in reports.iter().enumerate() {
                let report: HashReport = serde_json::from_slice(b)
                    .unwrap_or_else(|e| Err((dir.to_path_buf(), format!("rank {r}'s report: {e}"))));
                if let Err((path, msg)) = report {
                    return Ok(Err(CheckpointError::Invalid { path, msg }));
                }
            }
            Ok(Ok(Verified { state, unverified_legacy: false }))
        };
        let chosen = choose_with(root, resume, &mut check)?;
        send(coll, &Round::Done(chosen.as_ref().map(|c| c.as_ref().map(|c| c.dir.clone())).map_err(Clone::clone)))?;
        return Ok(chosen?.map(|c| (c.dir, c.state)));
    }
    loop {
        match receive(coll)? {
            Round::Hash { dir, shares } => {
                let mine = shares.get(coll.rank()).map_or(Ok(()), |files| hash_share(&dir, files));
                coll.all_gather_bytes(&serde_json::to_vec(&mine).expect("a report serialises"))?;
            }
            Round::Done(Ok(Some(dir))) => {
                let state = super::read_train_state(&dir)?;
                return Ok(Some((dir, state)));
            }
            Round::Done(Ok(None)) => return Ok(None),
            Round::Done(Err(e)) => return Err(e.into()),
        }
    }
}

/// Rank 0's side of a round: its message to every rank.
fn send(coll: &mut dyn Collective, round: &Round) -> Result<(), CollectiveError> {
    coll.all_gather_bytes(&serde_json::to_vec(round).expect("a round serialises")).map(|_| ())
}

/// The other ranks' side: rank 0's message.
fn receive(coll: &mut dyn Collective) -> Result<Round, CollectiveError> {
    let all = coll.all_gather_bytes(&[])?;
    serde_json::from_slice(&all[0]).map_err(|e| CollectiveError::Bootstrap(format!("rank 0's resume message: {e}")))
}

fn set_aside_logged(dir: &Path, why: String) -> (PathBuf, String) {
    match set_aside(dir) {
        Ok(to) => {
            tracing::warn!("set the invalid checkpoint {} aside as {}", dir.display(), to.display());
            (to, why)
        }
        Err(e) => {
            tracing::warn!("could not set the invalid checkpoint {} aside: {e}; it stays where it is", dir.display());
            (dir.to_path_buf(), why)
        }
    }
}
