//! `worker` — one rank of a Next Forcing training job.
//!
//! ```text
//! worker train --config configs/tiny-cpu.toml [--set section.field=value ...] [--print-config]
//! worker eval-loss --config C --weights model.safetensors --batch batch.safetensors
//! worker generate --config C --checkpoint DIR|step-N --data URL --clip-index 0 --chunks 6 --mode parallel --out gen.parquet
//! worker rollout-eval --config C --checkpoint DIR|step-N --data URL --clips 16 --mode both --json eval.json --png eval.png
//! ```
//!
//! `worker train` runs standalone (world size 1) unless its environment
//! names a rendezvous: `NF_RDZV_ENDPOINT` + `NF_JOB_TOKEN` (set by
//! `coordinator launch`), or torchrun / Slurm / Kubernetes variables pointing
//! at a `coordinator serve`. SIGTERM or SIGINT makes every rank stop at the
//! next step boundary, write a checkpoint and exit with code 6.
//!
//! Exit codes (see `nf_worker::exit::Exit`): 0 finished; 1 failure; 2 bad
//! command line or config; 3 no usable data or wrong schema; 4 a peer or
//! collective failed (retryable); 5 too many non-finite steps; 6 preempted,
//! checkpoint written; 7 stopped by / lost the coordinator; 8 checkpoint does
//! not fit the config.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use clap::{Parser, Subcommand};
use nf_worker::env::LaunchEnv;
use nf_worker::exit::Exit;
use nf_worker::rdzv::Session;
use nf_worker::{RunConfig, StopFlag, TrainError};

#[derive(Parser)]
#[command(name = "worker", version, about = "One rank of a Next Forcing training job")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(clap::Args, Clone)]
struct ConfigArgs {
    /// Run config (TOML).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override a config field: `--set job.steps=10` (TOML value syntax).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
}

#[derive(Subcommand)]
enum Cmd {
    /// Train (standalone, or as a rank of a job when the environment names a rendezvous).
    Train {
        #[command(flatten)]
        cfg: ConfigArgs,
        /// Print the resolved config and exit.
        #[arg(long)]
        print_config: bool,
    },
    /// Loss terms of one explicit batch (weights, batch and every random draw
    /// from files), as JSON: checks the objective against another implementation.
    EvalLoss {
        #[command(flatten)]
        cfg: ConfigArgs,
        /// Model weights (safetensors, parameter names as in WEIGHTS.md).
        #[arg(long)]
        weights: PathBuf,
        /// Explicit batch (safetensors; see `nf_model::explicit`).
        #[arg(long)]
        batch: PathBuf,
    },
    /// Generate K chunks after the first chunks of clips (KV-cached
    /// autoregressive rollout, `nf_worker::generate`), written as Parquet or safetensors.
    Generate {
        #[command(flatten)]
        cfg: ConfigArgs,
        /// Checkpoint: a step-N/ directory, a checkpoint root (its latest), step-N, or a .safetensors file.
        #[arg(long)]
        checkpoint: String,
        /// Clips to take the context (and text, actions) from; default: the config's data.urls.
        #[arg(long)]
        data: Vec<String>,
        /// Which clip (0-based, dataset order).
        #[arg(long, conflicts_with = "all", required_unless_present = "all")]
        clip_index: Option<usize>,
        /// Every clip of the data.
        #[arg(long)]
        all: bool,
        #[command(flatten)]
        rollout: nf_worker::generate::RolloutArgs,
        /// Chunks K to generate per clip.
        #[arg(long)]
        chunks: usize,
        /// standard (MCP unused) or parallel (depth-1 MCP denoises the next chunk).
        #[arg(long, default_value = "standard")]
        mode: nf_model::sample::Mode,
        /// Output file: .parquet (dataset schema) or .safetensors.
        #[arg(long)]
        out: PathBuf,
    },
    /// Roll out held-out clips and report per-chunk MSE and the physics
    /// abnormal ratio as JSON, plus a PNG of one rollout beside its ground truth.
    RolloutEval {
        #[command(flatten)]
        cfg: ConfigArgs,
        #[arg(long)]
        checkpoint: String,
        /// Held-out clips (e.g. `dataset synth --seed 7`); default: the config's data.urls.
        #[arg(long)]
        data: Vec<String>,
        /// Clips to evaluate (the first n, dataset order).
        #[arg(long, default_value_t = 16)]
        clips: usize,
        #[command(flatten)]
        rollout: nf_worker::generate::RolloutArgs,
        /// Chunks per clip (default: every whole chunk after the context).
        #[arg(long)]
        chunks: Option<usize>,
        #[arg(long, value_enum, default_value = "standard")]
        mode: nf_worker::eval::EvalMode,
        /// Abnormal when the rollout's law-fit RMS exceeds the ground truth's by more than this, cells.
        #[arg(long, default_value_t = nf_worker::eval::DEFAULT_TOLERANCE_CELLS)]
        tolerance: f64,
        #[arg(long)]
        json: PathBuf,
        #[arg(long)]
        png: Option<PathBuf>,
    },
    /// Per-depth loss curves of a run (`<run>/metrics.jsonl`) as a PNG, without Grafana.
    Plot {
        /// Run directory (its `job.out_dir`) or a `metrics.jsonl` file.
        #[arg(long)]
        run: PathBuf,
        /// Output PNG (default `<run>/loss.png`).
        #[arg(long)]
        out: Option<PathBuf>,
        /// EMA smoothing factor in [0, 1); 0 draws the raw points.
        #[arg(long, default_value_t = 0.0)]
        smooth: f64,
        /// Picture size, WIDTHxHEIGHT pixels.
        #[arg(long, default_value = "1200x800", value_parser = nf_worker::plot::parse_size)]
        size: (u32, u32),
        /// Title (default: the run directory's name and step count).
        #[arg(long)]
        title: Option<String>,
    },
}

fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_target(false)
        .with_ansi(ansi)
        .with_writer(std::io::stderr)
        .try_init();
}

/// SIGTERM / SIGINT → preempt at the next step boundary.
fn install_signals(stop: Arc<StopFlag>) {
    let flag = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
        let _ = signal_hook::flag::register(sig, flag.clone());
    }
    std::thread::spawn(move || loop {
        if flag.load(Ordering::Relaxed) {
            stop.preempt("SIGTERM/SIGINT received");
            return;
        }
        std::thread::sleep(Duration::from_millis(50));
    });
}

fn exit_for(e: &TrainError) -> ExitCode {
    ExitCode::from(e.exit().code() as u8)
}

fn main() -> ExitCode {
    init_tracing();
    let cli = Cli::parse();
    match cli.cmd {
        Cmd::Train { cfg, print_config } => {
            let run = match RunConfig::load(cfg.config.as_deref(), &cfg.set) {
                Ok(r) => r,
                Err(e) => {
                    eprintln!("worker: {e}");
                    return ExitCode::from(Exit::Usage.code() as u8);
                }
            };
            if print_config {
                print!("{}", run.to_toml());
                return ExitCode::SUCCESS;
            }
            let stop = Arc::new(StopFlag::default());
            install_signals(stop.clone());
            let env = match LaunchEnv::from_process() {
                Ok(e) => e,
                Err(e) => {
                    eprintln!("worker: launch environment: {e}");
                    return ExitCode::from(Exit::Usage.code() as u8);
                }
            };
            if env.needs_rendezvous() {
                return train_in_job(&run, &env, stop);
            }
            match nf_worker::launch::run_single(&run, stop) {
                Ok(s) => {
                    tracing::info!("finished {} steps", s.steps);
                    ExitCode::SUCCESS
                }
                Err(e) => {
                    eprintln!("worker: {e}");
                    exit_for(&e)
                }
            }
        }
        Cmd::Plot { run, out, smooth, size, title } => {
            let opts = nf_worker::plot::PlotOptions { size, smooth, title };
            match nf_worker::plot::run(&run, out.as_deref(), &opts) {
                Ok(png) => {
                    println!("{}", png.display());
                    ExitCode::SUCCESS
                }
                Err(e) => {
                    eprintln!("worker plot: {e}");
                    ExitCode::from(e.exit().code() as u8)
                }
            }
        }
        Cmd::EvalLoss { cfg, weights, batch } => match eval_loss(&cfg, &weights, &batch) {
            Ok(json) => {
                println!("{json}");
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("worker eval-loss: {e:#}");
                ExitCode::from(Exit::Usage.code() as u8)
            }
        },
        Cmd::Generate { cfg, checkpoint, data, clip_index, all, rollout, chunks, mode, out } => {
            let result = nf_worker::generate::load_run_config(cfg.config.as_deref(), &cfg.set).and_then(|run| {
                let urls = if data.is_empty() { run.data.urls.clone() } else { data };
                let index = if all { None } else { clip_index };
                nf_worker::generate::run(&run, &checkpoint, &urls, index, &rollout, chunks, mode, &out)
            });
            match result {
                Ok(summary) => {
                    println!("{}", serde_json::to_string_pretty(&summary).expect("summary serialises"));
                    ExitCode::SUCCESS
                }
                Err(e) => {
                    eprintln!("worker generate: {e}");
                    ExitCode::from(e.exit().code() as u8)
                }
            }
        }
        Cmd::RolloutEval { cfg, checkpoint, data, clips, rollout, chunks, mode, tolerance, json, png } => {
            let result = nf_worker::generate::load_run_config(cfg.config.as_deref(), &cfg.set).and_then(|run| {
                let urls = if data.is_empty() { run.data.urls.clone() } else { data };
                nf_worker::eval::run(&run, &checkpoint, &urls, clips, &rollout, chunks, mode, tolerance, &json, png.as_deref())
            });
            match result {
                Ok(text) => {
                    println!("{text}");
                    ExitCode::SUCCESS
                }
                Err(e) => {
                    eprintln!("worker rollout-eval: {e}");
                    ExitCode::from(e.exit().code() as u8)
                }
            }
        }
    }
}

fn eval_loss(cfg: &ConfigArgs, weights: &std::path::Path, batch: &std::path::Path) -> anyhow::Result<String> {
    use anyhow::Context;
    let run = RunConfig::load(cfg.config.as_deref(), &cfg.set)?;
    let dev = candle_core::Device::Cpu;
    let model = nf_model::WanModel::load(&run.model, weights, candle_core::DType::F32, &dev)
        .with_context(|| format!("loading weights {}", weights.display()))?;
    let (b, draws) = nf_model::explicit::load(batch, &run.model, &dev).with_context(|| format!("loading batch {}", batch.display()))?;
    let obj = nf_model::Objective::new(&run.objective);
    let losses = obj.forward_train(&model, &b, &draws)?.values()?;
    Ok(serde_json::to_string_pretty(&losses)?)
}

/// A rank of a job: rendezvous with the coordinator, bootstrap the
/// collective, heartbeat, train, report.
fn train_in_job(run: &RunConfig, env: &LaunchEnv, stop: Arc<StopFlag>) -> ExitCode {
    let timeout = Duration::from_millis(run.parallel.collective_timeout_ms);
    let session = match Session::join_env(env, timeout) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("worker: rendezvous: {e}");
            return ExitCode::from(e.exit().code() as u8);
        }
    };
    let result = nf_worker::launch::run_in_job(run, env, &session, stop);
    let (code, msg) = match &result {
        Ok(s) => (Exit::Ok, format!("finished {} steps", s.steps)),
        Err(e) => (e.exit(), e.to_string()),
    };
    if let Err(e) = &result {
        eprintln!("worker rank {}: {e}", session.rank());
    }
    if let Err(e) = session.done(code.code(), &msg) {
        tracing::warn!("reporting the end of the run to the coordinator: {e}");
    }
    ExitCode::from(code.code() as u8)
}
