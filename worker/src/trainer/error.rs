//! How a rank's training fails: [`TrainError`], each kind with its
//! documented exit code, and the phase a tensor error happened in.

use nf_model::ModelError;
use thiserror::Error;

use crate::checkpoint::CheckpointError;
use crate::collective::CollectiveError;
use crate::exit::Exit;

#[derive(Debug, Error)]
pub enum TrainError {
    #[error("config: {0}")]
    Config(String),
    #[error("data: {0}")]
    Data(String),
    #[error(transparent)]
    Collective(#[from] CollectiveError),
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error("tensor: {0}")]
    Tensor(#[from] candle_core::Error),
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    #[error(
        "{count} consecutive non-finite steps (last at step {step}); stopping (job.max_nonfinite_steps = {limit})"
    )]
    NonFinite { count: u64, step: u64, limit: u64 },
    #[error("preempted at step {step}: {reason}")]
    Preempted { step: u64, reason: String },
    #[error("stopped at step {step}: {reason}")]
    Stopped { step: u64, reason: String },
    #[error("resume: {0}")]
    Resume(String),
    #[error(transparent)]
    Init(#[from] crate::init::InitError),
    #[error(transparent)]
    OutDirLocked(#[from] crate::outdir_lock::LockError),
}

impl TrainError {
    /// The documented exit code of this failure.
    pub fn exit(&self) -> Exit {
        match self {
            TrainError::Config(_) => Exit::Usage,
            TrainError::Data(_) => Exit::Data,
            TrainError::Collective(_) => Exit::Peer,
            TrainError::Model(ModelError::Config(_)) => Exit::Usage,
            TrainError::Model(_) | TrainError::Tensor(_) | TrainError::Checkpoint(_) => Exit::Failure,
            TrainError::NonFinite { .. } => Exit::NonFinite,
            TrainError::Preempted { .. } => Exit::Preempted,
            TrainError::Stopped { .. } => Exit::Stopped,
            TrainError::Resume(_) => Exit::Resume,
            TrainError::Init(e) => e.exit(),
            TrainError::OutDirLocked(_) => Exit::Usage,
        }
    }
}

impl TrainError {
    /// The error with `what` the step was doing when a tensor operation
    /// failed ("step 12, backward of micro-batch 0 (4 samples × 2176
    /// tokens)"), so an out-of-memory names the phase as well as the
    /// allocation; other errors are returned as they are.
    pub fn during(self, what: impl std::fmt::Display + Send + Sync + 'static) -> Self {
        match self {
            TrainError::Tensor(e) => TrainError::Tensor(e.context(what)),
            TrainError::Model(ModelError::Candle(e)) => TrainError::Model(ModelError::Candle(e.context(what))),
            other => other,
        }
    }
}
