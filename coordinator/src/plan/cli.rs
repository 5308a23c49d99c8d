//! `coordinator plan`: the scaling model's table for a config and a
//! measured one-GPU profile (or `--check-tcp`: the model against the TCP
//! all-reduce measured on this host).
//!
//! ```text
//! coordinator plan --preset wan5b --set parallel.batch_size=4 \
//!     --forward-ms 87 --backward-ms 185 --optimizer-ms 37.6 --profile-layers 4 [--json]
//! coordinator plan --config run.toml --profile profile.json --gpus 8,64 --inter-gbps 25
//! coordinator plan --check-tcp [--tcp-mb 16] [--tcp-worlds 2,4,8]
//! ```

use std::path::PathBuf;

use nf_model::flops::SampleTokens;
use nf_worker::parallel::{FlatLayout, ShardMode};
use nf_worker::RunConfig;
use serde::Serialize;

use super::params::{extrapolate, param_count, Extrapolation, ParamCount};
use super::sweep::{self, Needs, Sweep};
use super::tcp_check;
use super::{
    buckets_in_flat_order, BucketTiming, Cluster, PlanError, Prediction, Result, Scenario, StepProfile, WireDtype,
};

/// Latent height and width of `worker bench`'s default sample, used for
/// tokens/s when the config leaves `data.height` / `data.width` at 0.
pub const BENCH_LATENT_HW: (usize, usize) = (24, 20);

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Shard {
    None,
    Optimizer,
    Full,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Overlap {
    Off,
    On,
    Both,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Reduce {
    F32,
    Bf16,
    Both,
}

#[derive(clap::Args, Debug, Clone)]
pub struct PlanArgs {
    /// Run config (TOML): the model, `parallel.bucket_mb`, `parallel.batch_size`, `data.frames/height/width`.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Model preset (as `--set model.preset=NAME`, before the other overrides).
    #[arg(long)]
    pub preset: Option<String>,
    /// Override a config field: `--set parallel.bucket_mb=50` (TOML value syntax).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Measured one-GPU step profile (JSON: forward_ms, backward_ms,
    /// optimizer_ms, data_ms, tokens, layers, buckets); the flags below override it.
    #[arg(long)]
    pub profile: Option<PathBuf>,
    /// Forward of one micro-batch on one GPU, ms.
    #[arg(long, allow_negative_numbers = true)]
    pub forward_ms: Option<f64>,
    /// Backward of one micro-batch on one GPU, ms.
    #[arg(long, allow_negative_numbers = true)]
    pub backward_ms: Option<f64>,
    /// Optimizer phase on one GPU, ms.
    #[arg(long, allow_negative_numbers = true)]
    pub optimizer_ms: Option<f64>,
    /// Data wait per micro-batch, ms.
    #[arg(long, allow_negative_numbers = true)]
    pub data_ms: Option<f64>,
    /// The profile was measured with this many main layers (`worker bench
    /// --layers`): scale it to the config's layers (an extrapolation).
    #[arg(long)]
    pub profile_layers: Option<usize>,
    /// GPU counts to plan for.
    #[arg(long, value_delimiter = ',', default_values_t = [1usize, 2, 4, 8, 16, 32, 64])]
    pub gpus: Vec<usize>,
    #[arg(long, default_value_t = 8)]
    pub gpus_per_node: usize,
    /// NCCL bus bandwidth inside a node, GB/s (DESIGN §8: ~350 at 8 H100s over NVLink).
    #[arg(long, default_value_t = 350.0, allow_negative_numbers = true)]
    pub intra_gbps: f64,
    /// Network bandwidth per GPU between nodes, GB/s (one 400 Gb/s NIC per GPU: 50).
    #[arg(long, default_value_t = 50.0, allow_negative_numbers = true)]
    pub inter_gbps: f64,
    /// Fixed cost of one collective inside a node, µs (an assumption).
    #[arg(long, default_value_t = 15.0, allow_negative_numbers = true)]
    pub latency_us: f64,
    /// Fixed cost of one collective across nodes, µs (an assumption).
    #[arg(long, default_value_t = 40.0, allow_negative_numbers = true)]
    pub inter_latency_us: f64,
    /// Micro-batches per optimizer step (one reduction per step).
    #[arg(long, default_value_t = 1)]
    pub accumulate: usize,
    /// Optimizer sharding (default: the config's `parallel.shard`).
    #[arg(long, value_enum)]
    pub shard: Option<Shard>,
    #[arg(long, value_enum, default_value_t = Overlap::Both)]
    pub overlap: Overlap,
    /// Gradient reduction dtype.
    #[arg(long, value_enum, default_value_t = Reduce::Both)]
    pub reduce: Reduce,
    /// All-gather dtype with `--shard optimizer` (today's trainer gathers the f32 master).
    #[arg(long, value_enum, default_value_t = WireDtype::F32)]
    pub gather: WireDtype,
    /// Efficiency the largest multi-node job should reach: prints the network bandwidth it needs.
    #[arg(long, default_value_t = 0.9, allow_negative_numbers = true)]
    pub target_efficiency: f64,
    /// JSON instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Measure the TCP all-reduce here (ranks as threads, loopback) and compare with the model.
    #[arg(long)]
    pub check_tcp: bool,
    /// --check-tcp payload, MiB of f32.
    #[arg(long, default_value_t = 16.0)]
    pub tcp_mb: f64,
    /// --check-tcp timed repetitions per world size.
    #[arg(long, default_value_t = 5)]
    pub tcp_reps: usize,
    /// --check-tcp world sizes; the first is the one the model is fitted to.
    #[arg(long, value_delimiter = ',', default_values_t = [2usize, 4, 8])]
    pub tcp_worlds: Vec<usize>,
}

/// Everything `--json` prints.
#[derive(Debug, Serialize)]
pub struct PlanReport {
    pub model_layers: usize,
    pub params: ParamCount,
    /// Values per bucket (`parallel.bucket_mb` MiB of f32).
    pub bucket_elems: usize,
    pub buckets: usize,
    /// Whether bucket timings came from the profile (else: derived).
    pub measured_buckets: bool,
    /// The profile the model used (after any extrapolation).
    pub profile: StepProfile,
    pub extrapolation: Option<Extrapolation>,
    pub samples_per_gpu: usize,
    pub tokens_per_sample: usize,
    pub cluster: Cluster,
    pub rows: Vec<Prediction>,
    pub needs: Vec<Needs>,
}

fn input(msg: impl Into<String>) -> PlanError {
    PlanError::Input(msg.into())
}

/// The profile from `--profile` and the flags.
fn load_profile(a: &PlanArgs) -> Result<StepProfile> {
    let mut p = match &a.profile {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .map_err(|e| input(format!("reading --profile {}: {e}", path.display())))?;
            serde_json::from_str::<StepProfile>(&text)
                .map_err(|e| PlanError::Profile(format!("{}: {e}", path.display())))?
        }
        None => {
            let (Some(f), Some(b), Some(o)) = (a.forward_ms, a.backward_ms, a.optimizer_ms) else {
                return Err(input(
                    "no step profile: give --profile FILE, or --forward-ms, --backward-ms and --optimizer-ms",
                ));
            };
            StepProfile {
                forward_ms: f,
                backward_ms: b,
                optimizer_ms: o,
                data_ms: 0.0,
                tokens: 0.0,
                layers: 0,
                buckets: None,
            }
        }
    };
    for (flag, into) in [
        (a.forward_ms, &mut p.forward_ms),
        (a.backward_ms, &mut p.backward_ms),
        (a.optimizer_ms, &mut p.optimizer_ms),
        (a.data_ms, &mut p.data_ms),
    ] {
        if let Some(v) = flag {
            *into = v;
        }
    }
    if let Some(l) = a.profile_layers {
        p.layers = l;
    }
    p.validate()?;
    Ok(p)
}

/// Builds the plan from the arguments (no output).
pub fn plan(a: &PlanArgs) -> Result<PlanReport> {
    let mut set: Vec<String> = a.preset.iter().map(|p| format!("model.preset={p}")).collect();
    set.extend(a.set.iter().cloned());
    let cfg = RunConfig::load(a.config.as_deref(), &set).map_err(|e| input(format!("config: {e}")))?;
    let cluster = Cluster {
        gpus_per_node: a.gpus_per_node,
        intra_gbps: a.intra_gbps,
        inter_gbps_per_gpu: a.inter_gbps,
        latency_us: a.latency_us,
        inter_latency_us: a.inter_latency_us,
    };
    cluster.validate()?;
    let (h, w) = match (cfg.data.height, cfg.data.width) {
        (0, _) | (_, 0) => BENCH_LATENT_HW,
        hw => hw,
    };
    let tokens_per_sample = SampleTokens::new(&cfg.model, cfg.data.frames, h, w).seq_len();
    let raw = load_profile(a)?;
    let (mut profile, extrapolation) = extrapolate(&raw, &cfg.model, (cfg.data.frames, h, w))?;
    if profile.tokens == 0.0 {
        profile.tokens = (cfg.parallel.batch_size * tokens_per_sample) as f64;
    }
    let params = param_count(&cfg.model);
    let bucket_elems = cfg.parallel.bucket_elems();
    let layout = FlatLayout::new(params.total() as usize, bucket_elems, 1).map_err(|e| input(e.to_string()))?;
    let (buckets, measured_buckets): (Vec<BucketTiming>, bool) = match &profile.buckets {
        Some(b) => (b.clone(), true),
        None => {
            let lens: Vec<u64> = layout.buckets.iter().map(|b| b.len as u64).collect();
            (buckets_in_flat_order(&lens, profile.backward_ms), false)
        }
    };
    let shard = match a.shard {
        Some(Shard::None) => ShardMode::None,
        Some(Shard::Optimizer) => ShardMode::Optimizer,
        Some(Shard::Full) => ShardMode::Full,
        None => cfg.parallel.shard,
    };
    let base =
        Scenario { gpus: 1, overlap: false, accumulate: a.accumulate, reduce: WireDtype::F32, shard, gather: a.gather };
    base.validate()?;
    let overlaps = match a.overlap {
        Overlap::Off => vec![false],
        Overlap::On => vec![true],
        Overlap::Both => vec![false, true],
    };
    let reduces = match a.reduce {
        Reduce::F32 => vec![WireDtype::F32],
        Reduce::Bf16 => vec![WireDtype::Bf16],
        Reduce::Both => vec![WireDtype::F32, WireDtype::Bf16],
    };
    let sweep_in = Sweep { gpus: a.gpus.clone(), overlaps: overlaps.clone(), reduces: reduces.clone(), base };
    let rows = sweep::run(&profile, &buckets, &cluster, &sweep_in)?;
    let mut needs = vec![];
    if let Some(&largest) = a.gpus.iter().max() {
        for &overlap in &overlaps {
            for &reduce in &reduces {
                let s = Scenario { gpus: largest, overlap, reduce, ..base };
                needs.extend(sweep::needed_network(&profile, &buckets, &cluster, &s, a.target_efficiency)?);
            }
        }
    }
    Ok(PlanReport {
        model_layers: cfg.model.layers,
        params,
        bucket_elems,
        buckets: buckets.len(),
        measured_buckets,
        profile: StepProfile { buckets: None, ..profile },
        extrapolation,
        samples_per_gpu: cfg.parallel.batch_size,
        tokens_per_sample,
        cluster,
        rows,
        needs,
    })
}

/// The report as text.
pub fn render(r: &PlanReport) -> String {
    let p = &r.profile;
    let c = &r.cluster;
    let mut out = format!(
        "model: {} main layers, {:.3} G parameters ({:.3} G main + {:.3} G MCP); {} gradient buckets of ≤ {} values\n",
        r.model_layers,
        r.params.total() as f64 * 1e-9,
        r.params.main as f64 * 1e-9,
        r.params.mcp as f64 * 1e-9,
        r.buckets,
        r.bucket_elems,
    );
    out += &format!(
        "one GPU, per micro-batch of {} samples × {} tokens: forward {:.1} ms, backward {:.1} ms, optimizer {:.1} ms, data {:.1} ms\n",
        r.samples_per_gpu, r.tokens_per_sample, p.forward_ms, p.backward_ms, p.optimizer_ms, p.data_ms
    );
    if let Some(e) = &r.extrapolation {
        out += &format!(
            "  extrapolated from {} layers (not a measurement): forward and backward × {:.3} (training FLOPs), optimizer × {:.3} (parameters, {:.3} G → {:.3} G)\n",
            e.measured_layers,
            e.flop_ratio,
            e.param_ratio,
            e.measured_params as f64 * 1e-9,
            e.planned_params as f64 * 1e-9
        );
    }
    out += if r.measured_buckets {
        "buckets: measured timings from the profile\n"
    } else {
        "buckets: final in flat order (reverse execution order), each after its share of backward by values (no measured timing)\n"
    };
    out += &format!(
        "cluster: {} GPUs a node, {:.0} GB/s bus inside, {:.1} GB/s network per GPU (multi-node bus ≤ {:.0} GB/s); latency {:.0} µs, {:.0} µs across nodes\n",
        c.gpus_per_node,
        c.intra_gbps,
        c.inter_gbps_per_gpu,
        c.intra_gbps.min(c.gpus_per_node as f64 * c.inter_gbps_per_gpu),
        c.latency_us,
        c.inter_latency_us
    );
    if let Some(first) = r.rows.first() {
        let s = &first.scenario;
        let shard = match s.shard {
            ShardMode::None => "none",
            ShardMode::Optimizer => "optimizer (reduce-scatter, AdamW on 1/W, all-gather)",
            ShardMode::Full => "full (per-block all-gathers in forward and backward, reduce-scatter, AdamW on 1/W)",
        };
        out += &format!("accumulate {}, shard {shard}, gather {}\n\n", s.accumulate, s.gather.name());
    }
    out += &sweep::render(&r.rows);
    for n in &r.needs {
        let s = &n.scenario;
        let what = format!("{} GPUs, overlap {}, {}", s.gpus, if s.overlap { "on" } else { "off" }, s.reduce.name());
        out += &match n.inter_gbps_per_gpu {
            Some(g) => format!(
                "\n{what}: efficiency ≥ {:.0}% needs ≥ {g:.2} GB/s network per GPU ({:.1}% at most, when the network matches NVLink)",
                n.target_efficiency * 100.0,
                n.best_efficiency * 100.0
            ),
            None => format!(
                "\n{what}: efficiency ≥ {:.0}% is out of reach at any network bandwidth ({:.1}% at most: NVLink, latency and the unhidden steps limit it)",
                n.target_efficiency * 100.0,
                n.best_efficiency * 100.0
            ),
        };
    }
    out.push('\n');
    out
}

/// `coordinator plan`.
pub fn run(a: &PlanArgs) -> Result<()> {
    if a.check_tcp {
        let report =
            tcp_check::check(&tcp_check::TcpCheck { mib: a.tcp_mb, reps: a.tcp_reps, worlds: a.tcp_worlds.clone() })?;
        if a.json {
            println!("{}", serde_json::to_string_pretty(&report).expect("report serialises"));
        } else {
            print!("{}", tcp_check::render(&report));
        }
        return Ok(());
    }
    let report = plan(a)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report).expect("report serialises"));
    } else {
        print!("{}", render(&report));
    }
    Ok(())
}
