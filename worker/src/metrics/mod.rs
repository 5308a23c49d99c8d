//! Metrics: one small interface ([`Metrics`]), a no-op implementation for
//! tests, the Prometheus implementation, and the `/metrics` endpoint.
//!
//! Names are part of the interface (DESIGN §6): prefix `nf_`, base units,
//! counters end in `_total`, the `depth` label is `0` for the main model
//! and `1..K` for MCP depths.
//!
//! - [`http`] — the `/metrics` endpoint (hyper on its own thread and runtime)
//! - [`prom`] — the Prometheus registry of a worker

pub mod http;
pub mod prom;

use std::collections::BTreeMap;

use nf_model::LossValues;

/// Everything measured in one training step (global values: averaged or
/// summed over ranks).
#[derive(Clone, Debug, Default)]
pub struct StepReport {
    /// Steps completed after this one.
    pub step: u64,
    pub losses: Option<LossValues>,
    /// Samples and tokens of the global batch.
    pub samples: u64,
    pub tokens: u64,
    pub step_seconds: f64,
    pub data_wait_seconds: f64,
    /// The forward's and the backward's time: on CUDA the device's, between
    /// events on the compute stream (the host does not wait between the
    /// phases); on the CPU the host's.
    pub forward_seconds: f64,
    pub backward_seconds: f64,
    /// Host seconds to issue the forward's and the backward's work, before
    /// the first wait on the device. On CUDA an issue time well under its
    /// phase means the GPU bounds it; close to it, either the host's
    /// launches do or the launch queue filled and blocked them (an upper
    /// bound of the host's own work).
    pub forward_issue_seconds: f64,
    pub backward_issue_seconds: f64,
    /// Seconds in gradient collectives (with `parallel.overlap`, most of
    /// them while the backward ran).
    pub allreduce_seconds: f64,
    /// Seconds the step waited for communication: what of it the backward
    /// did not hide (all of it without overlap).
    pub comm_wait_seconds: f64,
    /// The optimizer's time. On CUDA with a world of one the step does not
    /// wait for it, so this is the device's time of the *previous* step's
    /// optimizer (its events complete during this step; the first step's
    /// is the host's time to issue its own); otherwise this step's.
    pub optimizer_seconds: f64,
    pub grad_norm: f64,
    pub learning_rate: f64,
    /// Model FLOPs utilisation (0–1), if a peak is known.
    pub mfu: Option<f64>,
    pub chunk_size: usize,
}

/// The metrics a worker emits. Implementations must be cheap: they are
/// called on the training thread every step.
pub trait Metrics: Send + Sync {
    fn step(&self, r: &StepReport);
    fn nonfinite_step(&self);
    /// Running totals of skipped data rows by reason.
    fn data_skipped(&self, totals: &BTreeMap<String, u64>);
    fn checkpoint_saved(&self, unix_seconds: f64);
    fn checkpoint_failed(&self);
}

/// Metrics that go nowhere (tests, non-reporting ranks).
#[derive(Debug, Default)]
pub struct NoMetrics;

impl Metrics for NoMetrics {
    fn step(&self, _: &StepReport) {}
    fn nonfinite_step(&self) {}
    fn data_skipped(&self, _: &BTreeMap<String, u64>) {}
    fn checkpoint_saved(&self, _: f64) {}
    fn checkpoint_failed(&self) {}
}
