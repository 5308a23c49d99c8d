//! `worker` — one rank of a Next Forcing training job.
//!
//! ```text
//! worker train --config configs/tiny-cpu.toml [--set section.field=value ...] [--print-config]
//! worker eval-loss --config C --weights model.safetensors --batch batch.safetensors
//! worker generate --config C --checkpoint DIR|step-N --data URL --clip-index 0 --chunks 6 --mode parallel --out gen.parquet
//! worker rollout-eval --config C --checkpoint DIR|step-N --data URL --clips 16 --mode both --json eval.json --png eval.png
//! ```
//!
//! This file holds `train` and `eval-loss`; the tools (generate,
//! rollout-eval, plot, bench, bench-generate, check-kernels, check-device)
//! are `nf_worker::tools`, their subcommands flattened into this command
//! line. Every command ends in one `Result<Done, Failed>` (`nf_worker::command`),
//! which `main` alone turns into output and an exit code.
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
//! checkpoint written; 7 stopped by / lost the coordinator; 8 no valid
//! checkpoint to resume (every one failed verification), or it does not fit
//! the config. A second job on a `job.out_dir` in use exits 2
//! (`nf_worker::outdir_lock`).

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use clap::{Parser, Subcommand};
use nf_worker::command::{ConfigArgs, Done, Failed};
use nf_worker::env::LaunchEnv;
use nf_worker::exit::Exit;
use nf_worker::rdzv::Session;
use nf_worker::tools::cli::ToolCmd;
use nf_worker::{RunConfig, StopFlag};

#[derive(Parser)]
#[command(name = "worker", version, about = "One rank of a Next Forcing training job")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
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
    // generate, rollout-eval, plot, bench, bench-generate, check-kernels,
    // check-device: the tools (`nf_worker::tools::cli`), same command line
    #[command(flatten)]
    Tool(ToolCmd),
}

fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr()) && std::env::var_os("NO_COLOR").is_none();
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

fn main() -> ExitCode {
    init_tracing();
    match run(Cli::parse()) {
        Ok(Done::Quiet(code)) => code,
        Ok(Done::Print(text)) => {
            println!("{text}");
            ExitCode::SUCCESS
        }
        Err(f) => {
            eprintln!("{}: {}", f.cmd, f.msg);
            ExitCode::from(f.exit.code() as u8)
        }
    }
}

fn run(cli: Cli) -> Result<Done, Failed> {
    let ok = || Ok(Done::Quiet(ExitCode::SUCCESS));
    match cli.cmd {
        Cmd::Train { cfg, print_config } => {
            let run = RunConfig::load(cfg.config.as_deref(), &cfg.set)
                .map_err(|e| Failed::new("worker", Exit::Usage)(e.to_string()))?;
            if print_config {
                print!("{}", run.to_toml());
                return ok();
            }
            let stop = Arc::new(StopFlag::default());
            install_signals(stop.clone());
            let env = LaunchEnv::from_process()
                .map_err(|e| Failed::new("worker", Exit::Usage)(format!("launch environment: {e}")))?;
            if env.needs_rendezvous() {
                return Ok(Done::Quiet(train_in_job(&run, &env, stop)));
            }
            let s = nf_worker::launch::run_single(&run, stop)
                .map_err(|e| Failed::new("worker", e.exit())(e.to_string()))?;
            tracing::info!("finished {} steps", s.steps);
            ok()
        }
        Cmd::EvalLoss { cfg, weights, batch } => eval_loss(&cfg, &weights, &batch)
            .map(Done::Print)
            .map_err(|e| Failed::new("worker eval-loss", Exit::Usage)(format!("{e:#}"))),
        Cmd::Tool(t) => nf_worker::tools::cli::run(t),
    }
}

fn eval_loss(cfg: &ConfigArgs, weights: &std::path::Path, batch: &std::path::Path) -> anyhow::Result<String> {
    use anyhow::Context;
    let run = RunConfig::load(cfg.config.as_deref(), &cfg.set)?;
    let dev = candle_core::Device::Cpu;
    let model = nf_model::WanModel::load(&run.model, weights, candle_core::DType::F32, &dev)
        .with_context(|| format!("loading weights {}", weights.display()))?;
    let model = nf_worker::init::with_null_text(&run, model)?;
    let (b, draws) = nf_model::explicit::load(batch, &run.model, &dev)
        .with_context(|| format!("loading batch {}", batch.display()))?;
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
