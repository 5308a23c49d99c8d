//! The scaling model behind `coordinator plan`: predicted step time and
//! weak-scaling efficiency of data-parallel training at N GPUs on M nodes,
//! from a measured one-GPU step profile, the gradient buckets, the reduce
//! dtype and the link bandwidths. Pure arithmetic; docs/scaling.md states
//! the model, its assumptions and a hand-computed example that
//! `tests::the_docs_hand_computed_example` reproduces.
//!
//! The model, in one place:
//! - one collective over a bucket of `bytes` at W ranks costs
//!   `latency + bytes · f / busbw`, with NCCL's bus factor f = 2(W−1)/W for
//!   an all-reduce and (W−1)/W for a reduce-scatter or an all-gather (so
//!   reduce-scatter + all-gather move what one all-reduce moves);
//! - busbw is the intra-node bus bandwidth when the job fits one node, else
//!   min(intra, gpus_per_node × network bandwidth per GPU): NCCL's rings
//!   cross the network on one NIC per GPU, each carrying 1/gpus_per_node of
//!   the buffer, so a node's whole network bandwidth is what limits them;
//! - without overlap the buckets are reduced one after another once
//!   backward has ended: exposed = Σ tᵢ; with overlap, one at a time on one
//!   stream as soon as each is final: finishᵢ = max(readyᵢ, finishᵢ₋₁) + tᵢ,
//!   exposed = max(0, finish_last − backward_end);
//! - with accumulation k a step computes k micro-batches and reduces once,
//!   overlapping only the last micro-batch's backward;
//! - `shard = "optimizer"`: reduce-scatter instead of all-reduce, AdamW on
//!   1/W of the values, then an all-gather of the parameters (exposed: the
//!   next forward needs them);
//! - `shard = "full"`: as `optimizer`, with the parameters gathered twice
//!   (each block before its forward and again for its recomputed backward),
//!   counted as exposed: an upper bound, prefetching hides part of it;
//! - efficiency = T(1 GPU) / T(N GPUs) at the same per-GPU micro-batch and k.
//!
//! Modules:
//! - [`params`]    — parameter counts from the config, profile extrapolation across layer counts
//! - [`sweep`]     — the table `coordinator plan` prints, and the network a target needs
//! - [`cli`]       — `coordinator plan`'s arguments and output
//! - [`tcp_check`] — the model against the CPU TCP all-reduce measured on this host

pub mod cli;
pub mod params;
pub mod sweep;
pub mod tcp_check;

use nf_worker::parallel::ShardMode;
use serde::{Deserialize, Serialize};
use thiserror::Error;

#[derive(Debug, Error)]
pub enum PlanError {
    #[error("{what} must be at least 1 (got {value})")]
    Count { what: &'static str, value: usize },
    #[error("{what} must be a positive, finite number of {unit} (got {value})")]
    Positive { what: &'static str, unit: &'static str, value: f64 },
    #[error("{what} must be a finite number of {unit}, zero or more (got {value})")]
    NonNegative { what: &'static str, unit: &'static str, value: f64 },
    #[error("{gpus} GPUs do not fill nodes of {per_node}: a job past one node must use whole nodes")]
    PartialNode { gpus: usize, per_node: usize },
    #[error("profile bucket {index}: {msg}")]
    Bucket { index: usize, msg: String },
    #[error("profile: {0}")]
    Profile(String),
    #[error("{0}")]
    Input(String),
    #[error("measuring the TCP all-reduce: {0}")]
    Measure(String),
}

impl PlanError {
    /// Whether the command line or its files were wrong (exit 2), rather
    /// than a measurement failing (exit 1).
    pub fn is_usage(&self) -> bool {
        !matches!(self, PlanError::Measure(_))
    }
}

pub type Result<T> = std::result::Result<T, PlanError>;

fn positive(what: &'static str, unit: &'static str, value: f64) -> Result<()> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(PlanError::Positive { what, unit, value })
    }
}

fn non_negative(what: &'static str, unit: &'static str, value: f64) -> Result<()> {
    if value.is_finite() && value >= 0.0 {
        Ok(())
    } else {
        Err(PlanError::NonNegative { what, unit, value })
    }
}

/// Element type of the values on the wire.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum WireDtype {
    F32,
    Bf16,
}

impl WireDtype {
    pub fn bytes(self) -> f64 {
        match self {
            WireDtype::F32 => 4.0,
            WireDtype::Bf16 => 2.0,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            WireDtype::F32 => "f32",
            WireDtype::Bf16 => "bf16",
        }
    }
}

/// One measured gradient bucket.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BucketTiming {
    /// Gradient values in the bucket (bytes on the wire = values × the reduce dtype's size).
    pub values: u64,
    /// When the bucket's last gradient is final, ms after backward began (0..=backward_ms).
    pub ready_ms: f64,
}

/// What one GPU's training step costs, measured alone (world size 1).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StepProfile {
    /// Forward of one micro-batch, ms.
    pub forward_ms: f64,
    /// Backward of one micro-batch, ms (gradients taken included).
    pub backward_ms: f64,
    /// Gradient norm, clip and AdamW over all parameters, ms.
    pub optimizer_ms: f64,
    /// Waiting for one micro-batch's data, ms.
    #[serde(default)]
    pub data_ms: f64,
    /// Tokens one GPU trains per micro-batch (batch × sequence length), for
    /// tokens/s; 0 = unknown.
    #[serde(default)]
    pub tokens: f64,
    /// Main-model layers of the model the profile was measured on
    /// (`worker bench --layers`); 0 = those of the planned model.
    #[serde(default)]
    pub layers: usize,
    /// Measured buckets in the order they become final in backward; absent:
    /// the config's buckets, final in flat order, each when the share of
    /// backward proportional to its values has passed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub buckets: Option<Vec<BucketTiming>>,
}

impl StepProfile {
    pub fn validate(&self) -> Result<()> {
        non_negative("forward_ms (--forward-ms)", "ms", self.forward_ms)?;
        non_negative("backward_ms (--backward-ms)", "ms", self.backward_ms)?;
        non_negative("optimizer_ms (--optimizer-ms)", "ms", self.optimizer_ms)?;
        non_negative("data_ms (--data-ms)", "ms", self.data_ms)?;
        non_negative("tokens", "tokens", self.tokens)?;
        if let Some(b) = &self.buckets {
            check_buckets(b, self.backward_ms)?;
        }
        Ok(())
    }

    /// Compute of one micro-batch: data wait, forward, backward (ms).
    pub fn micro_batch_ms(&self) -> f64 {
        self.data_ms + self.forward_ms + self.backward_ms
    }
}

fn check_buckets(b: &[BucketTiming], backward_ms: f64) -> Result<()> {
    if b.is_empty() {
        return Err(PlanError::Profile(
            "`buckets` is empty; leave it out to derive the buckets from the config".into(),
        ));
    }
    for (i, bk) in b.iter().enumerate() {
        if bk.values == 0 {
            return Err(PlanError::Bucket { index: i, msg: "values is 0".into() });
        }
        if !(bk.ready_ms.is_finite() && (0.0..=backward_ms).contains(&bk.ready_ms)) {
            return Err(PlanError::Bucket {
                index: i,
                msg: format!("ready_ms {} is not within backward's 0..={backward_ms} ms", bk.ready_ms),
            });
        }
    }
    Ok(())
}

/// The config's buckets (values each, in flat order) as the model takes
/// them without a measured timing: final in flat order — the trainer lays
/// the flat space out in reverse execution order (worker/src/order.rs),
/// so bucket 0 is final first — bucket b once `backward_ms × (values of
/// buckets ..=b) / total` has passed. Returned in the order they become
/// final (the flat order).
pub fn buckets_in_flat_order(values: &[u64], backward_ms: f64) -> Vec<BucketTiming> {
    let total: u64 = values.iter().sum();
    let mut done = 0u64;
    values
        .iter()
        .map(|&v| {
            done += v;
            BucketTiming { values: v, ready_ms: backward_ms * done as f64 / total.max(1) as f64 }
        })
        .collect()
}

/// The machines: how many GPUs a node has and how fast they talk.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Cluster {
    pub gpus_per_node: usize,
    /// NCCL bus bandwidth among the GPUs of one node, GB/s (10⁹ B/s).
    pub intra_gbps: f64,
    /// Network bandwidth per GPU between nodes, GB/s: one NIC's rate with
    /// a NIC per GPU, else the node's network bandwidth ÷ its GPUs.
    pub inter_gbps_per_gpu: f64,
    /// Fixed cost of one collective inside a node, µs.
    pub latency_us: f64,
    /// Fixed cost of one collective spanning nodes, µs.
    pub inter_latency_us: f64,
}

impl Default for Cluster {
    /// DESIGN §8: 8 H100s a node, ~350 GB/s NCCL bus bandwidth over
    /// NVLink; 50 GB/s a GPU is one 400 Gb/s NIC per GPU. The latencies are
    /// assumptions, not measurements (take them from nccl-tests on the cluster).
    fn default() -> Self {
        Self { gpus_per_node: 8, intra_gbps: 350.0, inter_gbps_per_gpu: 50.0, latency_us: 15.0, inter_latency_us: 40.0 }
    }
}

/// The link a job of `gpus` GPUs reduces over.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Link {
    pub gpus: usize,
    pub nodes: usize,
    /// Bus bandwidth, GB/s.
    pub busbw_gbps: f64,
    pub latency_us: f64,
}

impl Link {
    /// One collective moving `bytes × bus_factor` per rank, ms.
    pub fn collective_ms(&self, bytes: f64, bus_factor: f64) -> f64 {
        self.latency_us * 1e-3 + bytes * bus_factor / (self.busbw_gbps * 1e6)
    }
}

impl Cluster {
    pub fn validate(&self) -> Result<()> {
        if self.gpus_per_node == 0 {
            return Err(PlanError::Count { what: "gpus_per_node (--gpus-per-node)", value: 0 });
        }
        positive("intra_gbps (--intra-gbps, the bus bandwidth inside a node)", "GB/s", self.intra_gbps)?;
        positive("inter_gbps_per_gpu (--inter-gbps, the network bandwidth per GPU)", "GB/s", self.inter_gbps_per_gpu)?;
        non_negative("latency_us (--latency-us)", "µs", self.latency_us)?;
        non_negative("inter_latency_us (--inter-latency-us)", "µs", self.inter_latency_us)
    }

    /// The link of a job of `gpus` GPUs: one node up to `gpus_per_node`,
    /// else whole nodes.
    pub fn link(&self, gpus: usize) -> Result<Link> {
        self.validate()?;
        if gpus == 0 {
            return Err(PlanError::Count { what: "gpus (--gpus)", value: 0 });
        }
        let g = self.gpus_per_node;
        if gpus <= g {
            return Ok(Link { gpus, nodes: 1, busbw_gbps: self.intra_gbps, latency_us: self.latency_us });
        }
        if !gpus.is_multiple_of(g) {
            return Err(PlanError::PartialNode { gpus, per_node: g });
        }
        let busbw = self.intra_gbps.min(g as f64 * self.inter_gbps_per_gpu);
        Ok(Link { gpus, nodes: gpus / g, busbw_gbps: busbw, latency_us: self.inter_latency_us })
    }
}

/// The "what if": how a step of N GPUs is run.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    pub gpus: usize,
    /// Reduce each bucket as soon as it is final, while backward runs.
    pub overlap: bool,
    /// Micro-batches per optimizer step (one reduction per step).
    pub accumulate: usize,
    /// Element type of the gradient reduction.
    pub reduce: WireDtype,
    pub shard: ShardMode,
    /// Element type of the parameter all-gather with `shard = "optimizer"`
    /// (today's trainer gathers the f32 master).
    pub gather: WireDtype,
}

impl Scenario {
    pub fn validate(&self) -> Result<()> {
        if self.gpus == 0 {
            return Err(PlanError::Count { what: "gpus (--gpus)", value: 0 });
        }
        if self.accumulate == 0 {
            return Err(PlanError::Count { what: "accumulate (--accumulate, micro-batches per step)", value: 0 });
        }
        Ok(())
    }
}

/// Small collectives of a step, latency only: the skip/stop/loss agreement
/// every step makes, and with `shard = "optimizer"` the gradient norm's sum.
fn small_collectives(shard: ShardMode) -> usize {
    match shard {
        ShardMode::None => 1,
        ShardMode::Optimizer | ShardMode::Full => 2,
    }
}

/// The predicted step of one scenario.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Prediction {
    pub scenario: Scenario,
    pub link: Link,
    /// Predicted optimizer step, ms.
    pub step_ms: f64,
    /// The same step on one GPU (same micro-batch, same accumulation), ms.
    pub single_gpu_step_ms: f64,
    /// k micro-batches of data, forward and backward, ms.
    pub compute_ms: f64,
    /// All gradient-reduction collectives end to end, ms.
    pub reduce_ms: f64,
    /// Communication the step waits for: the reduction backward did not
    /// hide, the small collectives and the all-gather, ms.
    pub exposed_comm_ms: f64,
    /// The parameter all-gather (`shard = "optimizer"`), ms.
    pub gather_ms: f64,
    pub optimizer_ms: f64,
    /// T(1 GPU) / T(N GPUs).
    pub efficiency: f64,
    /// Tokens per second over all GPUs (0 when the profile's tokens are unknown).
    pub tokens_per_s: f64,
}

/// Predicts one scenario. `buckets`: the gradient buckets in the order
/// they become final, `ready_ms` from the start of backward.
pub fn predict(profile: &StepProfile, buckets: &[BucketTiming], cluster: &Cluster, s: &Scenario) -> Result<Prediction> {
    profile.validate()?;
    check_buckets(buckets, profile.backward_ms)?;
    s.validate()?;
    let link = cluster.link(s.gpus)?;
    let w = s.gpus;
    let k = s.accumulate as f64;
    let compute_ms = k * profile.micro_batch_ms();
    let single_gpu_step_ms = compute_ms + profile.optimizer_ms;
    if w == 1 {
        // a world of one exchanges nothing (the trainer skips every collective)
        let tokens_per_s = per_second(profile.tokens * k, single_gpu_step_ms);
        return Ok(Prediction {
            scenario: *s,
            link,
            step_ms: single_gpu_step_ms,
            single_gpu_step_ms,
            compute_ms,
            reduce_ms: 0.0,
            exposed_comm_ms: 0.0,
            gather_ms: 0.0,
            optimizer_ms: profile.optimizer_ms,
            efficiency: 1.0,
            tokens_per_s,
        });
    }
    let wf = w as f64;
    let (factor, padded): (f64, fn(u64, u64) -> u64) = match s.shard {
        ShardMode::None => (2.0 * (wf - 1.0) / wf, |v, _| v),
        // each bucket is padded to a multiple of the world (FlatLayout)
        ShardMode::Optimizer | ShardMode::Full => ((wf - 1.0) / wf, |v, w| v.div_ceil(w) * w),
    };
    let times: Vec<f64> = buckets
        .iter()
        .map(|b| link.collective_ms(padded(b.values, w as u64) as f64 * s.reduce.bytes(), factor))
        .collect();
    let reduce_ms: f64 = times.iter().sum();
    // the last micro-batch's backward runs over [b0, b0 + backward_ms]
    let backward_end = compute_ms;
    let b0 = backward_end - profile.backward_ms;
    let exposed_reduce = if s.overlap {
        let mut finish = b0;
        for (b, t) in buckets.iter().zip(&times) {
            finish = finish.max(b0 + b.ready_ms) + t;
        }
        (finish - backward_end).max(0.0)
    } else {
        reduce_ms
    };
    let small = small_collectives(s.shard) as f64 * link.latency_us * 1e-3;
    let (optimizer_ms, gather_ms) = match s.shard {
        ShardMode::None => (profile.optimizer_ms, 0.0),
        ShardMode::Optimizer | ShardMode::Full => {
            let g: f64 = buckets
                .iter()
                .map(|b| link.collective_ms(padded(b.values, w as u64) as f64 * s.gather.bytes(), (wf - 1.0) / wf))
                .sum();
            // full: every parameter is gathered twice (forward, and again for the recomputed backward)
            let gathers = if s.shard == ShardMode::Full { 2.0 } else { 1.0 };
            (profile.optimizer_ms / wf, gathers * g)
        }
    };
    let exposed_comm_ms = exposed_reduce + small + gather_ms;
    let step_ms = compute_ms + exposed_comm_ms + optimizer_ms;
    Ok(Prediction {
        scenario: *s,
        link,
        step_ms,
        single_gpu_step_ms,
        compute_ms,
        reduce_ms,
        exposed_comm_ms,
        gather_ms,
        optimizer_ms,
        efficiency: single_gpu_step_ms / step_ms,
        tokens_per_s: per_second(profile.tokens * k * wf, step_ms),
    })
}

fn per_second(tokens: f64, ms: f64) -> f64 {
    if ms > 0.0 {
        tokens / (ms * 1e-3)
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests;
