//! Worker processes of `coordinator launch`: the command line and
//! environment each one gets, a task per child that reaps it and delivers
//! signals to it, and its output forwarded line by line to
//! `<log-dir>/rank-<r>.log` and (for the ranks `--tee` selects) the console
//! with a `[rank r]` prefix.
//!
//! Environment of worker i of N (torchrun's names verbatim, plus ours,
//! which take precedence in the worker, see `nf_worker::env`):
//! `NF_RDZV_ENDPOINT`, `NF_JOB_TOKEN`, `NF_RANK=i`, `NF_WORLD_SIZE=N`,
//! `NF_LOCAL_RANK=i`, `NF_LOCAL_WORLD_SIZE=N`, `NF_NODE_RANK=0`,
//! `NF_RESTART_COUNT` (like `TORCHELASTIC_RESTART_COUNT`), `RANK`,
//! `LOCAL_RANK`, `WORLD_SIZE`, `LOCAL_WORLD_SIZE`, `GROUP_RANK=0`.
//! `CUDA_VISIBLE_DEVICES` is left as it is: worker i takes GPU `LOCAL_RANK`.
//! Launcher variables inherited from an enclosing torchrun / Slurm step /
//! Kubernetes pod ([`STRIPPED_ENV`]) are removed so they cannot confuse the
//! worker. Each child runs in its own process group, so a Ctrl-C on the
//! terminal reaches only the coordinator, which forwards one SIGTERM;
//! SIGKILL goes to the whole group, so helpers a worker started die with it.

use std::io::Write;
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::sync::{Arc, Mutex};

use tokio::io::{AsyncBufRead, AsyncBufReadExt, BufReader};
use tokio::process::Command;
use tokio::sync::mpsc;

/// Inherited launcher variables removed from a worker's environment.
pub const STRIPPED_ENV: &[&str] = &[
    "MASTER_ADDR",
    "MASTER_PORT",
    "TORCHELASTIC_RUN_ID",
    "TORCHELASTIC_RESTART_COUNT",
    "TORCHELASTIC_MAX_RESTARTS",
    "PET_NNODES",
    "PET_NPROC_PER_NODE",
    "PET_NODE_RANK",
    "PET_MASTER_ADDR",
    "PET_MASTER_PORT",
    "SLURM_PROCID",
    "SLURM_LOCALID",
    "SLURM_NTASKS",
    "SLURM_NTASKS_PER_NODE",
    "SLURM_NODEID",
    "SLURM_RESTART_COUNT",
    "JOB_COMPLETION_INDEX",
];

/// Longest line forwarded as one; longer output is split.
pub const MAX_LINE_BYTES: usize = 64 * 1024;

/// How long a worker's output may keep flowing after it exited (a
/// process it started may hold the pipes) before its exit is reported.
pub const OUTPUT_DRAIN: std::time::Duration = std::time::Duration::from_secs(2);

/// Which ranks' output also goes to the console.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Tee {
    Rank0,
    All,
    None,
}

impl Tee {
    pub fn shows(self, rank: usize) -> bool {
        match self {
            Tee::Rank0 => rank == 0,
            Tee::All => true,
            Tee::None => false,
        }
    }
}

/// How to start workers.
#[derive(Clone, Debug)]
pub struct WorkerCommand {
    /// The `worker` binary.
    pub bin: PathBuf,
    /// Arguments after the binary (`train --config C --set ...`).
    pub args: Vec<String>,
    pub log_dir: PathBuf,
    pub tee: Tee,
}

/// Everything one spawn needs to know about the job.
#[derive(Clone, Debug)]
pub struct SpawnSpec {
    pub rank: usize,
    pub world: usize,
    pub generation: u64,
    pub restarts: u32,
    pub endpoint: String,
    pub token: String,
}

/// Reaping result, sent to the driver.
#[derive(Debug)]
pub struct ChildExit {
    pub generation: u64,
    pub rank: usize,
    pub pid: u32,
    /// The exit code, or `128 + signal` when a signal ended it.
    pub code: i32,
}

/// A running worker process.
#[derive(Debug)]
pub struct ChildHandle {
    pub pid: u32,
    signals: mpsc::UnboundedSender<i32>,
}

impl ChildHandle {
    /// Sends `signal` (libc number) to the child if it is still running.
    /// The reaping task delivers it, so a reaped pid is never signalled.
    pub fn signal(&self, signal: i32) {
        let _ = self.signals.send(signal);
    }
}

/// The worker's environment for `spec` (set, then removed).
pub fn worker_env(spec: &SpawnSpec) -> Vec<(String, String)> {
    let (r, n) = (spec.rank.to_string(), spec.world.to_string());
    [
        ("NF_RDZV_ENDPOINT", spec.endpoint.clone()),
        ("NF_JOB_TOKEN", spec.token.clone()),
        ("NF_RANK", r.clone()),
        ("NF_WORLD_SIZE", n.clone()),
        ("NF_LOCAL_RANK", r.clone()),
        ("NF_LOCAL_WORLD_SIZE", n.clone()),
        ("NF_NODE_RANK", "0".into()),
        ("NF_RESTART_COUNT", spec.restarts.to_string()),
        ("RANK", r.clone()),
        ("LOCAL_RANK", r),
        ("WORLD_SIZE", n.clone()),
        ("LOCAL_WORLD_SIZE", n),
        ("GROUP_RANK", "0".into()),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect()
}

/// Starts worker `spec.rank`; its exit is reported on `exits`.
pub fn spawn_worker<E: From<ChildExit> + Send + 'static>(
    cmd: &WorkerCommand,
    spec: &SpawnSpec,
    exits: mpsc::UnboundedSender<E>,
) -> std::io::Result<ChildHandle> {
    std::fs::create_dir_all(&cmd.log_dir)?;
    let log_path = cmd.log_dir.join(format!("rank-{}.log", spec.rank));
    let mut log = std::fs::OpenOptions::new().create(true).append(true).open(&log_path)?;
    let mut c = Command::new(&cmd.bin);
    c.args(&cmd.args).stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped()).process_group(0).kill_on_drop(false);
    for k in STRIPPED_ENV {
        c.env_remove(k);
    }
    c.envs(worker_env(spec));
    let mut child = c.spawn().map_err(|e| std::io::Error::new(e.kind(), format!("starting {}: {e}", cmd.bin.display())))?;
    let pid = child.id().unwrap_or(0);
    writeln!(
        log,
        "=== generation {} (restart {}), rank {} of {}, pid {pid}: {} {} ===",
        spec.generation,
        spec.restarts,
        spec.rank,
        spec.world,
        cmd.bin.display(),
        cmd.args.join(" ")
    )?;
    let log = Arc::new(Mutex::new(log));
    let show = cmd.tee.shows(spec.rank);
    let rank = spec.rank;
    let stdout = child.stdout.take().expect("piped");
    let stderr = child.stderr.take().expect("piped");
    let out_task = tokio::spawn(forward(BufReader::new(stdout), rank, log.clone(), show.then_some(Console::Stdout)));
    let err_task = tokio::spawn(forward(BufReader::new(stderr), rank, log, show.then_some(Console::Stderr)));

    let (sig_tx, mut sig_rx) = mpsc::unbounded_channel::<i32>();
    let generation = spec.generation;
    tokio::spawn(async move {
        let status = loop {
            tokio::select! {
                st = child.wait() => break st,
                Some(sig) = sig_rx.recv() => {
                    // Not yet reaped (wait has not returned), so the pid is still ours.
                    if let Some(pid) = child.id() {
                        // SAFETY: kill(2) with a pid we own and a valid signal number.
                        unsafe { libc::kill(pid as libc::pid_t, sig) };
                        if sig == libc::SIGKILL {
                            // and whatever it started (its own process group).
                            // SAFETY: as above; the group is led by our unreaped child.
                            unsafe { libc::kill(-(pid as libc::pid_t), sig) };
                        }
                    }
                }
            }
        };
        let code = match status {
            Ok(s) => s.code().unwrap_or_else(|| 128 + s.signal().unwrap_or(0)),
            Err(e) => {
                tracing::error!(rank, pid, "waiting for the worker: {e}");
                1
            }
        };
        // Let the output drain first, so a crash's last lines precede the
        // verdict; but a grandchild holding the pipes open must not hide the exit.
        let _ = tokio::time::timeout(OUTPUT_DRAIN, async {
            let _ = out_task.await;
            let _ = err_task.await;
        })
        .await;
        let _ = exits.send(ChildExit { generation, rank, pid, code }.into());
    });
    Ok(ChildHandle { pid, signals: sig_tx })
}

#[derive(Clone, Copy, Debug)]
enum Console {
    Stdout,
    Stderr,
}

/// Copies lines from a child's pipe to its log file and, if asked, to the console.
async fn forward<R: AsyncBufRead + Unpin>(mut r: R, rank: usize, log: Arc<Mutex<std::fs::File>>, console: Option<Console>) {
    let mut line = Vec::with_capacity(256);
    loop {
        match next_line(&mut r, &mut line).await {
            Ok(false) => return,
            Ok(true) => {}
            Err(e) => {
                tracing::warn!(rank, "reading worker output: {e}");
                return;
            }
        }
        if let Ok(mut f) = log.lock() {
            let _ = f.write_all(&line);
        }
        let prefixed = |w: &mut dyn Write| {
            let _ = w.write_all(format!("[rank {rank}] ").as_bytes());
            let _ = w.write_all(&line);
            let _ = w.flush();
        };
        match console {
            Some(Console::Stdout) => prefixed(&mut std::io::stdout().lock()),
            Some(Console::Stderr) => prefixed(&mut std::io::stderr().lock()),
            None => {}
        }
    }
}

/// Reads one line (with its `\n`, added if missing) of at most
/// [`MAX_LINE_BYTES`]; false at end of input.
async fn next_line<R: AsyncBufRead + Unpin>(r: &mut R, line: &mut Vec<u8>) -> std::io::Result<bool> {
    line.clear();
    loop {
        let buf = r.fill_buf().await?;
        if buf.is_empty() {
            if line.is_empty() {
                return Ok(false);
            }
            line.push(b'\n');
            return Ok(true);
        }
        if let Some(i) = buf.iter().position(|&b| b == b'\n') {
            let take = (i + 1).min(MAX_LINE_BYTES - line.len());
            line.extend_from_slice(&buf[..take]);
            r.consume(take);
        } else {
            let take = buf.len().min(MAX_LINE_BYTES - line.len());
            line.extend_from_slice(&buf[..take]);
            r.consume(take);
        }
        if line.last() == Some(&b'\n') {
            return Ok(true);
        }
        if line.len() >= MAX_LINE_BYTES {
            line.push(b'\n');
            return Ok(true);
        }
    }
}

/// The `worker` binary next to this executable (`target/debug/coordinator`
/// → `target/debug/worker`).
pub fn default_worker_bin() -> Option<PathBuf> {
    let me = std::env::current_exe().ok()?;
    let dir = me.parent()?;
    let candidate = dir.join("worker");
    if candidate.is_file() {
        return Some(candidate);
    }
    // `cargo test` runs binaries from target/debug/deps; the worker is one up.
    dir.parent().map(|p| p.join("worker")).filter(|p| p.is_file()).or_else(|| which(Path::new("worker")))
}

fn which(name: &Path) -> Option<PathBuf> {
    std::env::var_os("PATH").and_then(|paths| std::env::split_paths(&paths).map(|d| d.join(name)).find(|p| p.is_file()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn lines_are_split_and_bounded() {
        let mut input = b"one\ntwo".to_vec();
        input.extend(std::iter::repeat_n(b'x', MAX_LINE_BYTES + 10));
        input.extend_from_slice(b"\nlast");
        let mut r = BufReader::new(&input[..]);
        let mut line = Vec::new();
        let mut lines = Vec::new();
        while next_line(&mut r, &mut line).await.unwrap() {
            assert!(line.len() <= MAX_LINE_BYTES + 1);
            assert_eq!(line.last(), Some(&b'\n'));
            lines.push(line.clone());
        }
        assert_eq!(lines[0], b"one\n");
        assert!(lines[1].starts_with(b"two"));
        assert_eq!(lines.last().unwrap(), b"last\n");
        assert_eq!(lines.iter().map(|l| l.len() - 1).sum::<usize>(), input.len() - 2);
    }

    #[test]
    fn env_names_rank_world_and_endpoint() {
        let spec = SpawnSpec { rank: 1, world: 2, generation: 3, restarts: 3, endpoint: "127.0.0.1:9".into(), token: "t".into() };
        let env: std::collections::HashMap<String, String> = worker_env(&spec).into_iter().collect();
        let detected = nf_worker::env::LaunchEnv::detect(&env).unwrap();
        assert_eq!(detected.source, nf_worker::env::Source::Coordinator);
        assert_eq!((detected.rank, detected.world, detected.local_rank, detected.local_world), (Some(1), Some(2), 1, 2));
        assert_eq!(detected.rdzv_endpoint.as_deref(), Some("127.0.0.1:9"));
        assert_eq!(detected.restart_count, 3);
    }
}
