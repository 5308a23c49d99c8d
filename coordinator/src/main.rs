//! `coordinator` — launches, rendezvous-es, supervises and restarts the
//! workers of a Next Forcing training job.
//!
//! ```text
//! # N worker processes on this host (GPU i -> worker i), restarted on failure:
//! coordinator launch --workers N --config run.toml [--cpu] [--set k=v ...]
//!     [--max-restarts R] [--rdzv-host 127.0.0.1] [--rdzv-port 29400]
//!     [--heartbeat-timeout-ms 10000] [--tee rank0|all|none] [--log-dir D]
//!     [--metrics-port 9399] [--worker-bin PATH] [--print-config]
//!
//! # the whole job in this process, ranks as threads (CPU):
//! coordinator launch --cpu --world-size N --config run.toml [--set k=v ...]
//!
//! # MCP vs teacher forcing at several frame rates (results in the study's out_dir):
//! coordinator study --config configs/study.toml [--summarize]
//!
//! # the scaling model: step time and efficiency at 1-64 GPUs (docs/scaling.md):
//! coordinator plan --preset wan5b --forward-ms F --backward-ms B --optimizer-ms O [--json]
//! coordinator plan --check-tcp
//!
//! # multi-node: rendezvous + supervision only; srun / a Kubernetes Indexed
//! # Job starts the workers, which join with their launcher's variables:
//! coordinator serve --world-size N [--rdzv-host 0.0.0.0] [--rdzv-port 29400]
//!     [--token T | NF_JOB_TOKEN=T] [--max-restarts R] [--config run.toml] [--out-dir D]
//! ```
//!
//! `launch` generates a random job token, serves rendezvous on
//! `--rdzv-host:--rdzv-port` (loopback by default; port 0 picks one), and
//! starts `worker train --config C [--set ...]` N times (the `worker` binary
//! next to this one, or `--worker-bin`) with `NF_RDZV_ENDPOINT`,
//! `NF_JOB_TOKEN`, `NF_RANK`, `LOCAL_RANK`, `NF_LOCAL_WORLD_SIZE`,
//! `NF_RESTART_COUNT`... Each worker's stdout and stderr go to
//! `<log-dir>/rank-<r>.log` (default `<job.out_dir>/logs`; appended, a
//! header per generation), and the ranks `--tee` picks are followed on this
//! process's stdout, prefixed `[rank r]`. `serve` prints the exact
//! variables workers need at start. Job-level metrics are served on
//! `--metrics-port` and the workers' scrape targets are written to
//! `<job.out_dir>/prometheus-targets.json`. The addresses bound are printed
//! on stderr, one stable line each: `coordinator: rendezvous listening on
//! HOST:PORT` and `coordinator: metrics listening on HOST:PORT`
//! (docs/observability.md).
//!
//! One job per out_dir: `launch` holds an `flock` on
//! `<job.out_dir>/nf-train.lock` for the job's life (with `--cpu
//! --world-size`, the rank threads' process does), and a second job on the
//! same out_dir exits 2 naming the holder (`nf_worker::outdir_lock`). Under
//! `serve`, rank 0 of the workers holds it.
//!
//! A signal to the coordinator in `launch` forwards SIGTERM to the workers
//! (they checkpoint and exit 6), waits up to `--kill-grace-ms`, then
//! SIGKILLs; a second signal SIGKILLs at once.
//!
//! On a worker failure (non-zero exit, lost connection, or no heartbeat for
//! `--heartbeat-timeout-ms`) every worker is stopped (`Stop`, SIGTERM after
//! `--stop-grace-ms`, SIGKILL after `--kill-grace-ms`; a silent worker gets
//! SIGKILL at once) and, if the failure is retryable and restarts remain, a
//! new generation starts and resumes from the latest checkpoint, after a
//! back-off that doubles per restart (1 s, 2 s, 4 s... at most 30 s).
//!
//! Exit codes:
//! - 0 — every worker finished;
//! - the first failing worker's exit code when the job fails for good
//!   (1 failure, 2 usage, 3 data, 4 peer, 5 non-finite, 7 stopped, 8 resume;
//!   see `nf_worker::exit::Exit`), `128 + n` when signal n killed it; a
//!   worker silent past the heartbeat timeout, or a rendezvous that timed
//!   out, counts as 4;
//! - 2 — bad command line or config (nothing started), including a
//!   rendezvous address that cannot be bound (the port is taken: the
//!   message names the address and `--rdzv-port`);
//! - 6 — the coordinator got SIGTERM/SIGINT: workers were told to checkpoint
//!   and stop (requeue to resume); `study` too: its run in progress
//!   checkpoints at its next step, and the next `study` resumes it there;
//! - 1 — the coordinator itself failed (e.g. `/dev/urandom` is unreadable).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Context};
use clap::{Args, Parser, Subcommand};
use nf_coordinator::job::{self, Plan};
use nf_coordinator::metrics::{JobMetrics, TargetsPlan, DEFAULT_METRICS_PORT};
use nf_coordinator::spawn::{default_worker_bin, Tee, WorkerCommand};
use nf_coordinator::supervise::SupervisorConfig;
use nf_coordinator::{server, threads, token};
use nf_worker::config::MetricsPort;
use nf_worker::env::{bracket_v6, DEFAULT_RDZV_PORT};
use nf_worker::exit::Exit;
use nf_worker::RunConfig;

#[derive(Parser)]
#[command(name = "coordinator", version, about = "Launch, rendezvous, supervise and restart Next Forcing workers")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Start the workers on this host (or, with --cpu --world-size, ranks as threads).
    Launch(LaunchArgs),
    /// Rendezvous and supervision for workers started by a scheduler (srun, Kubernetes).
    Serve(ServeArgs),
    /// MCP vs teacher-forcing convergence across frame rates (see configs/study.toml).
    Study {
        /// Study config (TOML).
        #[arg(long)]
        config: PathBuf,
        /// Only rewrite the summary and plots from the recorded results.
        #[arg(long)]
        summarize: bool,
        /// Run only these frame rates (repeatable; default: every one).
        #[arg(long = "fps")]
        fps: Vec<f32>,
        /// Run only these methods (repeatable).
        #[arg(long = "method")]
        methods: Vec<String>,
        /// Run only these seeds (repeatable).
        #[arg(long = "seed")]
        seeds: Vec<u64>,
        /// Only generate the data sets and pretrain the backbone, then stop:
        /// what processes running disjoint selections at once need first.
        #[arg(long)]
        prepare: bool,
    },
    /// Predicted step time and weak-scaling efficiency at 1–64 GPUs from a one-GPU profile.
    Plan(nf_coordinator::plan::cli::PlanArgs),
}

/// Supervision options shared by `launch` and `serve`.
#[derive(Args, Clone)]
struct SuperviseArgs {
    /// Restarts after retryable failures (torchrun's default: 0).
    #[arg(long, default_value_t = 0)]
    max_restarts: u32,
    /// Address the rendezvous server binds.
    #[arg(long)]
    rdzv_host: Option<String>,
    /// Rendezvous port (torchrun's c10d default; 0 = pick a free one).
    #[arg(long, default_value_t = DEFAULT_RDZV_PORT)]
    rdzv_port: u16,
    /// A running worker silent for longer than this is failed.
    #[arg(long, default_value_t = 10_000)]
    heartbeat_timeout_ms: u64,
    /// All workers must have joined and started within this long (0 = forever;
    /// torchrun's join timeout is 600 s).
    #[arg(long, default_value_t = 600_000)]
    rdzv_timeout_ms: u64,
    /// From Stop to SIGTERM for workers that have not exited.
    #[arg(long, default_value_t = 5_000)]
    stop_grace_ms: u64,
    /// From SIGTERM to SIGKILL; also what preempted workers get to checkpoint
    /// (Slurm's KillWait default is 30 s).
    #[arg(long, default_value_t = 30_000)]
    kill_grace_ms: u64,
    /// Port of the coordinator's job-level /metrics, bound on the rendezvous
    /// host: a port, `any` (the kernel picks; the bound address is printed)
    /// or 0 = off.
    #[arg(long, default_value_t = MetricsPort::Base(DEFAULT_METRICS_PORT))]
    metrics_port: MetricsPort,
}

#[derive(Args)]
struct LaunchArgs {
    /// Worker processes to start on this host.
    #[arg(long, conflicts_with = "world_size")]
    workers: Option<usize>,
    /// With --cpu: ranks as threads of this process.
    #[arg(long, requires = "cpu")]
    world_size: Option<usize>,
    /// CPU tensors (`job.device = "cpu"`).
    #[arg(long)]
    cpu: bool,
    /// Run config (TOML); defaults only when absent.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override a config field: `--set job.steps=10` (TOML value syntax).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Print the resolved config and exit.
    #[arg(long)]
    print_config: bool,
    /// Which ranks' output is also shown on the console.
    #[arg(long, value_enum, default_value_t = Tee::Rank0)]
    tee: Tee,
    /// Directory of the per-rank logs (default `<job.out_dir>/logs`).
    #[arg(long)]
    log_dir: Option<PathBuf>,
    /// The worker binary (default: `worker` next to this executable).
    #[arg(long)]
    worker_bin: Option<PathBuf>,
    #[command(flatten)]
    sup: SuperviseArgs,
}

#[derive(Args)]
struct ServeArgs {
    /// Workers the job has.
    #[arg(long)]
    world_size: usize,
    /// The job token workers present (default: a fresh random one, printed).
    /// Prefer the environment variable: arguments are visible in `ps`.
    #[arg(long, env = "NF_JOB_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// Run config, for the output directory, job name and workers' metrics port.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Config overrides, as the workers get them.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Where `prometheus-targets.json` goes (default `<job.out_dir>` with --config).
    #[arg(long)]
    out_dir: Option<PathBuf>,
    #[command(flatten)]
    sup: SuperviseArgs,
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

/// A failure before anything started: a bad command line or config.
#[derive(Debug)]
struct Usage(String);

impl std::fmt::Display for Usage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for Usage {}

fn usage(msg: impl Into<String>) -> anyhow::Error {
    Usage(msg.into()).into()
}

fn main() -> ExitCode {
    init_tracing();
    let cli = Cli::parse();
    let rt = match tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build() {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("coordinator: starting the async runtime: {e}");
            return ExitCode::from(Exit::Failure.code() as u8);
        }
    };
    let result = rt.block_on(async {
        match cli.cmd {
            Cmd::Launch(a) => launch(a).await,
            Cmd::Serve(a) => serve(a).await,
            Cmd::Study { config, summarize, fps, methods, seeds, prepare } => {
                // SIGTERM (a device call's deadline, `timeout`): the run in
                // progress checkpoints where it is, and the study exits 6
                let stop = std::sync::Arc::new(nf_worker::StopFlag::default());
                nf_coordinator::threads::spawn_preempt_on_signal(stop.clone());
                tokio::task::spawn_blocking(move || -> anyhow::Result<i32> {
                    let c = nf_coordinator::study::StudyConfig::load(&config)?;
                    if summarize {
                        nf_coordinator::study::summarize(&c)?;
                    } else {
                        let only = nf_coordinator::study::Selection { fps, methods, seeds, prepare };
                        nf_coordinator::study::run_until(&c, &only, stop)?;
                    }
                    Ok(0)
                })
                .await
                .map_err(|e| anyhow::anyhow!("study thread: {e}"))
                .and_then(|r| r)
            }
            Cmd::Plan(a) => tokio::task::spawn_blocking(move || match nf_coordinator::plan::cli::run(&a) {
                Ok(()) => Ok(0),
                Err(e) if e.is_usage() => Err(usage(format!("plan: {e}"))),
                Err(e) => Err(anyhow::Error::new(e).context("plan")),
            })
            .await
            .map_err(|e| anyhow::anyhow!("plan thread: {e}"))
            .and_then(|r| r),
        }
    });
    let code = match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("coordinator: {e:#}");
            if e.downcast_ref::<Usage>().is_some() {
                Exit::Usage.code()
            } else if let Some(t) = e.downcast_ref::<nf_worker::TrainError>() {
                t.exit().code()
            } else {
                Exit::Failure.code()
            }
        }
    };
    // Workers may hold blocking tasks; do not wait for them.
    rt.shutdown_timeout(std::time::Duration::from_millis(100));
    ExitCode::from(code.clamp(0, 255) as u8)
}

fn supervisor_config(a: &SuperviseArgs, world: usize, owns_processes: bool) -> anyhow::Result<SupervisorConfig> {
    if world == 0 {
        return Err(usage("the world size must be at least 1"));
    }
    Ok(SupervisorConfig {
        world,
        heartbeat_timeout_ms: a.heartbeat_timeout_ms,
        rdzv_timeout_ms: a.rdzv_timeout_ms,
        max_restarts: a.max_restarts,
        stop_grace_ms: a.stop_grace_ms,
        kill_grace_ms: a.kill_grace_ms,
        owns_processes,
    })
}

fn load_config(path: Option<&std::path::Path>, set: &[String]) -> anyhow::Result<RunConfig> {
    RunConfig::load(path, set).map_err(|e| usage(format!("config: {e}")))
}

/// Heartbeats every `interval_ms` must fit several times in the timeout.
fn check_heartbeats(cfg: &RunConfig, timeout_ms: u64) -> anyhow::Result<()> {
    let interval = cfg.parallel.heartbeat_interval_ms;
    if interval > 0 && timeout_ms < 2 * interval {
        return Err(usage(format!(
            "--heartbeat-timeout-ms {timeout_ms} is less than twice parallel.heartbeat_interval_ms = {interval}: every worker would look silent"
        )));
    }
    Ok(())
}

fn start_metrics(
    a: &SuperviseArgs,
    host: &str,
) -> anyhow::Result<(JobMetrics, Option<nf_worker::metrics::http::MetricsServer>)> {
    let metrics = JobMetrics::new().context("creating the metrics registry")?;
    let server = if let Some(port) = a.metrics_port.for_local_rank(0).map_err(usage)? {
        let bind = format!("{}:{port}", bracket_v6(host));
        match metrics.serve(&bind) {
            Ok(s) => {
                // A stable line (no log prefix, whatever RUST_LOG says): the
                // address actually bound, for scripts and the tests
                // (docs/observability.md).
                eprintln!("coordinator: metrics listening on {}", s.addr());
                Some(s)
            }
            // Training matters more than its job-level metrics: say so and go on.
            Err(e) => {
                tracing::warn!("cannot serve job metrics on {bind}: {e}; continuing without them (--metrics-port 0 turns them off)");
                None
            }
        }
    } else {
        None
    };
    Ok((metrics, server))
}

/// Binds the rendezvous listener on `bind` (`host:port`). An address that
/// cannot be bound is the command line's to fix (exit 2): the message names
/// it and the flags that change it.
async fn bind_rendezvous(bind: &str) -> anyhow::Result<tokio::net::TcpListener> {
    use std::io::ErrorKind;
    match server::bind(bind).await {
        Ok(l) => Ok(l),
        Err(e) if e.kind() == ErrorKind::AddrInUse => Err(usage(format!(
            "the rendezvous address {bind} is already in use (another job or coordinator on this host?): \
             choose another port with --rdzv-port (0 picks a free one)"
        ))),
        Err(e)
            if matches!(
                e.kind(),
                ErrorKind::AddrNotAvailable | ErrorKind::PermissionDenied | ErrorKind::InvalidInput
            ) =>
        {
            Err(usage(format!("cannot bind the rendezvous server on {bind}: {e}; change --rdzv-host or --rdzv-port")))
        }
        Err(e) => Err(anyhow::Error::new(e).context(format!("binding the rendezvous server on {bind}"))),
    }
}

async fn launch(a: LaunchArgs) -> anyhow::Result<i32> {
    let mut set = a.set.clone();
    if a.cpu {
        set.push("job.device=cpu".into());
    }
    let cfg = load_config(a.config.as_deref(), &set)?;
    if a.print_config {
        print!("{}", cfg.to_toml());
        return Ok(0);
    }
    if let Some(world) = a.world_size {
        if world == 0 {
            return Err(usage("--world-size must be at least 1"));
        }
        return Ok(threads::run(cfg, world).await);
    }
    let Some(workers) = a.workers else {
        return Err(usage("launch needs --workers N (processes) or --cpu --world-size N (threads)"));
    };
    let sup = supervisor_config(&a.sup, workers, true)?;
    check_heartbeats(&cfg, sup.heartbeat_timeout_ms)?;
    let bin = match a.worker_bin.clone().or_else(default_worker_bin) {
        Some(b) => b,
        None => return Err(usage("cannot find the `worker` binary next to this one or on PATH; pass --worker-bin")),
    };
    if !bin.is_file() {
        return Err(usage(format!("--worker-bin {}: no such file", bin.display())));
    }
    let out_dir = cfg.out_dir();
    // One job per out_dir: held here for the job's life; the workers (and
    // their restarts) recognise it by the job token's tag.
    let token = token::generate().context("reading /dev/urandom for the job token")?;
    let me = nf_worker::outdir_lock::Holder::this_process(Some(nf_worker::outdir_lock::job_tag(&token)), true);
    let _lock = nf_worker::outdir_lock::acquire(&out_dir, &me).map_err(|e| usage(e.to_string()))?;
    let log_dir = a.log_dir.clone().unwrap_or_else(|| out_dir.join("logs"));
    let mut args = vec!["train".to_string()];
    if let Some(c) = &a.config {
        args.push("--config".into());
        args.push(c.display().to_string());
    }
    for s in &set {
        args.push("--set".into());
        args.push(s.clone());
    }

    let host = a.sup.rdzv_host.clone().unwrap_or_else(|| "127.0.0.1".into());
    let bind = format!("{}:{}", bracket_v6(&host), a.sup.rdzv_port);
    let listener = bind_rendezvous(&bind).await?;
    let local = listener.local_addr()?;
    // The address bound (port 0 picks one), as a stable line (docs/observability.md).
    eprintln!("coordinator: rendezvous listening on {local}");
    let endpoint = match local.ip() {
        ip if ip.is_unspecified() && ip.is_ipv4() => format!("127.0.0.1:{}", local.port()),
        ip if ip.is_unspecified() => format!("[::1]:{}", local.port()),
        _ => local.to_string(),
    };
    let job_id = token::job_id()?;
    let (metrics, _metrics_server) = start_metrics(&a.sup, &host)?;
    tracing::info!("job {job_id}: rendezvous on {local}; {workers} workers; max {} restarts", sup.max_restarts);
    let plan = Plan {
        sup,
        token,
        job_id,
        launch: Some((WorkerCommand { bin, args, log_dir, tee: a.tee }, endpoint)),
        targets: cfg
            .metrics
            .port
            .is_on()
            .then(|| TargetsPlan { path: out_dir.join("prometheus-targets.json"), job: cfg.job.name.clone() }),
        metrics,
    };
    Ok(job::run(listener, plan).await)
}

async fn serve(a: ServeArgs) -> anyhow::Result<i32> {
    let sup = supervisor_config(&a.sup, a.world_size, false)?;
    let cfg = match &a.config {
        Some(p) => {
            let c = load_config(Some(p), &a.set)?;
            check_heartbeats(&c, sup.heartbeat_timeout_ms)?;
            Some(c)
        }
        None => None,
    };
    let (token, generated) = match a.token.clone().filter(|t| !t.is_empty()) {
        Some(t) => (t, false),
        None => (token::generate().context("reading /dev/urandom for the job token")?, true),
    };
    if token.len() < 16 {
        bail!(usage("the job token must be at least 16 characters (use the generated one: omit --token)"));
    }
    let host = a.sup.rdzv_host.clone().unwrap_or_else(|| "0.0.0.0".into());
    let bind = format!("{}:{}", bracket_v6(&host), a.sup.rdzv_port);
    let listener = bind_rendezvous(&bind).await?;
    let local = listener.local_addr()?;
    eprintln!("coordinator: rendezvous listening on {local}");
    if local.ip().is_unspecified() && a.sup.rdzv_host.is_none() {
        tracing::warn!(
            "the rendezvous listens on every interface ({local}): --rdzv-host was not given. Anyone who reaches this port can \
             try to join (the job token is checked); pass --rdzv-host <this host's cluster address> to listen on that network only"
        );
    }
    let public = if local.ip().is_unspecified() {
        format!("{}:{}", nf_worker::env::local_hostname().unwrap_or_else(|| "localhost".into()), local.port())
    } else {
        local.to_string()
    };
    let job_id = token::job_id()?;
    let (metrics, _metrics_server) = start_metrics(&a.sup, &host)?;
    let out_dir = a.out_dir.clone().or_else(|| cfg.as_ref().map(|c| c.out_dir()));
    // Without a config, assume the workers serve /metrics; the targets list
    // the address each one reports binding.
    let (serving, job) = match &cfg {
        Some(c) => (c.metrics.port.is_on(), c.job.name.clone()),
        None => (true, "nf-train".to_string()),
    };
    if let Some(bind) = cfg.as_ref().filter(|c| c.metrics.port.is_on()).map(|c| &c.metrics.bind) {
        if bind.parse::<std::net::IpAddr>().is_ok_and(|ip| ip.is_loopback()) {
            tracing::warn!("workers bind /metrics on {bind} (metrics.bind): Prometheus on another host cannot scrape them; set metrics.bind = \"0.0.0.0\"");
        }
    }
    let targets = out_dir.filter(|_| serving).map(|d| TargetsPlan { path: d.join("prometheus-targets.json"), job });
    println!("coordinator serve: job {job_id}, waiting for {} workers (rendezvous bound on {local})", a.world_size);
    println!("join with, on every worker:");
    println!("  export NF_RDZV_ENDPOINT={public}");
    if generated {
        println!("  export NF_JOB_TOKEN={token}");
    } else {
        println!("  export NF_JOB_TOKEN=<the token given to this coordinator>");
    }
    println!("  worker train --config <run.toml>   # ranks from RANK/WORLD_SIZE, SLURM_PROCID/SLURM_NTASKS, or JOB_COMPLETION_INDEX");
    use std::io::Write;
    let _ = std::io::stdout().flush();
    let plan = Plan { sup, token, job_id, launch: None, targets, metrics };
    Ok(job::run(listener, plan).await)
}
