//! # nf-worker — one rank of a Next Forcing training job
//!
//! A worker trains the main model and the MCP chain on its share of the
//! data, all-reduces gradients with its peers, optionally holds one shard
//! of the fp32 optimizer state, checkpoints, and serves `/metrics`.
//!
//! Modules (the table of contents):
//! - [`config`]     — the run config (TOML + `--set` overrides), one struct per concern
//! - [`parallel`]   — world/rank/shard as a validated value; buckets and shards of the flat space
//! - [`flat`]       — parameters and gradients as one flat f32 space
//! - [`order`]      — that space's order: reverse execution order (the backward's), from names
//! - [`collective`] — the `Collective` trait: threads, TCP, NCCL backends
//! - [`optim`]      — AdamW with fp32 master weights and moments, LR schedule, clipping
//! - [`data`]       — this rank's data streams, global cursor
//! - [`synth`]      — the `[synth]` set generated into `synth.out` on first use (never replacing data)
//! - [`checkpoint`] — atomic `step-N/` checkpoints with manifests, verified resume, `latest`, rotation, resharding
//! - [`outdir_lock`] — one job per `job.out_dir` (an `flock` held for the job's life)
//! - [`weights`]    — pretrained weights: one file, a `step-N/`, or diffusers-style shards + index
//! - [`init`]       — `[init]`: warm start of a fresh run from a pretrained backbone
//! - [`trainer`]    — `Trainer::new` (the recipe) and `train_step`
//! - [`overlap`]    — gradient buckets reduced on a communication thread while the backward runs
//! - [`update`]     — one step's data-parallel update: reduce buckets, clip, AdamW, gather
//! - [`fsdp`]       — `shard = "full"` (ZeRO-3): shard units, per-block gathers and reduce-scatters
//! - [`command`]    — what every subcommand shares: `--config`/`--set`, its outcome (`Done` / `Failed`)
//! - [`tools`]      — generate, rollout-eval, plot, benches, device checks: the tool commands and their CLI
//! - [`launch`]     — ranks as threads (`launch --cpu`), single-rank runs
//! - [`metrics`]    — metrics interface, Prometheus registry, `/metrics` server
//! - [`peak`]       — the FLOP/s MFU is reported against: the card's datasheet peak, the measured matmul rate
//! - [`progress`]   — console progress on rank 0
//! - [`env`]        — launcher environment detection (torchrun, Slurm, Kubernetes, coordinator)
//! - [`exit`]       — documented process exit codes (retry vs fatal)
//! - [`protocol`]   — worker ⇄ coordinator messages and framing
//! - [`rdzv`]       — rendezvous client: join, bootstrap, heartbeats, done

pub mod checkpoint;
pub mod collective;
pub mod command;
pub mod config;
pub mod data;
pub mod env;
pub mod exit;
pub mod flat;
pub mod fsdp;
pub mod init;
pub mod launch;
pub mod metrics;
pub mod optim;
pub mod order;
pub mod outdir_lock;
pub mod overlap;
pub mod parallel;
pub mod peak;
pub mod progress;
pub mod protocol;
pub mod rdzv;
pub mod synth;
pub mod tools;
pub mod trainer;
pub mod update;
pub mod weights;

pub use config::RunConfig;
pub use trainer::{RunSummary, StopFlag, TrainError, Trainer, WorkerContext};
