//! The tool commands of `worker`, beside training: generation, evaluation,
//! plots, benchmarks and device checks. Their command line is [`cli`]
//! (flattened into `worker`'s own, so `worker generate ...` etc.).
//!
//! Modules (the table of contents):
//! - [`cli`]        — the tools' subcommands (`ToolCmd`), their arguments and `run`: the benches' tables
//! - [`generate`]   — `worker generate`: checkpoint → autoregressive rollouts (standard / parallel) → Parquet or safetensors
//! - [`eval`]       — `worker rollout-eval`: per-chunk MSE, physics abnormal ratio, PNG figure
//! - [`plot`]       — `worker plot`: a run's per-depth loss curves (metrics.jsonl) as a PNG
//! - [`bench`]      — `worker bench` / `check-device`: one-device training-step benchmark and device-vs-CPU check
//! - [`gen_bench`]  — `worker bench-generate`: one-device generation benchmark (standard / parallel, CFG off / on)
//! - `kernels_check` — (feature `cuda`) `worker check-kernels`: fused kernels vs composite ops, errors and times
//! - `rng_check`    — (feature `cuda`) part of `check-kernels`: the device generator vs the host's

pub mod bench;
pub mod cli;
pub mod eval;
pub mod gen_bench;
pub mod generate;
#[cfg(feature = "cuda")]
pub mod kernels_check;
pub mod plot;
#[cfg(feature = "cuda")]
pub mod rng_check;
