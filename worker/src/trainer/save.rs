//! Checkpoints from the trainer's side: which one a run resumes from (every
//! rank the same), and saving one (every rank its files, rank 0 the manifest
//! and the commit). The format and the protocol are [`crate::checkpoint`]'s.

use std::path::PathBuf;

use std::collections::HashMap;

use candle_core::{Device, Tensor};

use super::{unix_now, TrainError, Trainer};
use crate::checkpoint::{self, CheckpointError, TrainState, TRAIN_STATE_VERSION};
use crate::collective::Collective;
use crate::config::RunConfig;
use crate::parallel::{FlatLayout, Parallelism, ShardMode};

/// Rank 0 chooses the checkpoint to resume from (verified against its
/// manifest, every rank hashing a share; falling back to older ones:
/// `checkpoint::resume`) and tells the others, so every rank loads the same
/// one. No valid checkpoint where some exist is `TrainError::Resume` (exit
/// 8) on every rank.
pub(super) fn choose_resume(
    cfg: &RunConfig,
    par: &Parallelism,
    coll: &mut dyn Collective,
) -> Result<(Option<PathBuf>, Option<TrainState>), TrainError> {
    use checkpoint::resume::AgreeError;
    match checkpoint::resume::agree(&cfg.checkpoint_dir(), &cfg.checkpoint.resume, par.is_primary(), coll) {
        Ok(Some((dir, state))) => Ok((Some(dir), Some(state))),
        Ok(None) => Ok((None, None)),
        Err(AgreeError::Resume(e)) => Err(TrainError::Resume(e.to_string())),
        Err(AgreeError::Collective(e)) => Err(e.into()),
        Err(AgreeError::Checkpoint(e)) => Err(e.into()),
    }
}

impl Trainer {
    /// Writes a checkpoint of the current step (a collective call: every
    /// rank must make it). An I/O failure is logged and counted, and
    /// training continues; a collective failure is an error.
    pub fn save_checkpoint(&mut self) -> Result<Option<PathBuf>, TrainError> {
        let root = self.cfg.checkpoint_dir();
        let cursor = self.data.global_cursor(self.coll.as_mut())?;
        let primary = self.par.is_primary();
        // rank 0 makes the partial directory
        let begun = if primary {
            checkpoint::begin(&root, self.step).map_err(|e| e.to_string())
        } else {
            Ok(checkpoint::partial_dir(&root, self.step))
        };
        let fail0 = self.coll.all_reduce_f64(&[begun.is_err() as u8 as f64])?[0];
        if fail0 > 0.0 {
            return self.checkpoint_failed(
                begun.err().unwrap_or_else(|| "rank 0 could not create the checkpoint directory".into()),
            );
        }
        let partial = begun.expect("checked above");
        // every rank writes its files and hashes them; rank 0 gets every digest for the manifest
        // shard = "full": every rank gathers the full model unit by unit, rank 0 keeps it
        let gathered = match &self.fsdp {
            Some(units) => {
                Some(crate::fsdp::gather_named(self.coll.as_mut(), units, &self.layout, &self.opt.master, primary)?)
            }
            None => None,
        };
        let mine = self.write_shard_files(&partial, gathered);
        if let Err(e) = &mine {
            tracing::error!("rank {}: writing checkpoint files into {}: {e}", self.par.rank, partial.display());
        }
        let sent: Result<&Vec<checkpoint::FileDigest>, String> = mine.as_ref().map_err(|e| e.to_string());
        let all = self.coll.all_gather_bytes(&serde_json::to_vec(&sent).expect("digests serialise"))?;
        let reported: Vec<Result<Vec<checkpoint::FileDigest>, String>> = all
            .iter()
            .map(|b| serde_json::from_slice(b).unwrap_or_else(|e| Err(format!("undecodable digests: {e}"))))
            .collect();
        let fails = reported.iter().filter(|r| r.is_err()).count();
        if fails > 0 {
            if primary {
                let _ = std::fs::remove_dir_all(&partial);
            }
            return self.checkpoint_failed(format!("{fails} rank(s) failed to write their checkpoint files"));
        }
        if let Ok(step) = std::env::var("NF_FAULT_CRASH_BEFORE_COMMIT") {
            if step.parse::<u64>().ok() == Some(self.step) && primary {
                eprintln!(
                    "NF_FAULT_CRASH_BEFORE_COMMIT: aborting at step {} after the data files, before the pointer",
                    self.step
                );
                std::process::abort();
            }
        }
        let committed = if primary {
            let state = TrainState {
                version: TRAIN_STATE_VERSION,
                step: self.step,
                seed: self.cfg.job.seed,
                world: self.par.world,
                shard: self.par.shard,
                bucket_elems: self.layout.bucket_elems,
                data_cursor: serde_json::to_value(&cursor).expect("cursor serialises"),
                config_hash: self.cfg.resume_hash(),
                param_fingerprint: self.index.fingerprint(),
                samples_seen: self.samples_seen,
                tokens_seen: self.tokens_seen,
                nonfinite_steps: self.nonfinite_total,
                saved_at_unix: unix_now(),
            };
            let files = reported.into_iter().flat_map(|r| r.unwrap_or_default()).collect();
            checkpoint::commit(&root, &partial, &state, files, self.cfg.checkpoint.keep).map_err(|e| e.to_string())
        } else {
            Ok(root.join(checkpoint::step_name(self.step)))
        };
        let fail = self.coll.all_reduce_f64(&[committed.is_err() as u8 as f64])?[0];
        match committed {
            Ok(dir) if fail == 0.0 => {
                self.metrics.checkpoint_saved(unix_now());
                if primary {
                    self.progress.note(&format!("checkpoint {}", dir.display()));
                }
                self.last_checkpoint = Some(dir.clone());
                Ok(Some(dir))
            }
            Ok(_) => self.checkpoint_failed("rank 0 failed to commit the checkpoint".into()),
            Err(e) => self.checkpoint_failed(e),
        }
    }

    /// Writes this rank's files into `partial`; returns their digests (read back from disk).
    /// `gathered`: the full model by name (`shard = "full"`, on rank 0).
    fn write_shard_files(
        &self,
        partial: &std::path::Path,
        gathered: Option<HashMap<String, Tensor>>,
    ) -> Result<Vec<checkpoint::FileDigest>, CheckpointError> {
        let mut written = vec![];
        if self.par.is_primary() {
            let named = match gathered {
                Some(named) => named,
                None => {
                    let full = match &self.full_params {
                        Some(t) => t.clone(),
                        None => self.index.values(&Device::Cpu)?,
                    };
                    self.index.named(&full)?
                }
            };
            let p = partial.join("model.safetensors");
            checkpoint::write_tensors(&p, &named, Default::default())?;
            written.push(checkpoint::manifest::digest_file(&p)?);
        }
        let (write, file_rank, file_world) = match self.par.shard {
            ShardMode::None => (self.par.is_primary(), 0, 1),
            ShardMode::Optimizer | ShardMode::Full => (true, self.par.rank, self.par.world),
        };
        if write {
            let layout = match self.par.shard {
                ShardMode::None => {
                    FlatLayout::new(self.layout.numel, self.layout.bucket_elems, 1).expect("world 1 layout")
                }
                ShardMode::Optimizer | ShardMode::Full => self.layout.clone(),
            };
            let meta = checkpoint::optimizer_meta(file_rank, &layout, self.par.shard, self.index.order);
            let t = self.opt.state_tensors()?;
            let p = partial.join(checkpoint::optimizer_file(file_rank, file_world));
            checkpoint::write_tensors(&p, &t, meta)?;
            written.push(checkpoint::manifest::digest_file(&p)?);
        }
        Ok(written)
    }

    fn checkpoint_failed(&self, why: String) -> Result<Option<PathBuf>, TrainError> {
        tracing::error!("checkpoint at step {} failed: {why}; training continues", self.step);
        if self.par.is_primary() {
            self.progress.note(&format!("checkpoint at step {} FAILED: {why}", self.step));
        }
        self.metrics.checkpoint_failed();
        Ok(None)
    }
}
