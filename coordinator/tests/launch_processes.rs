//! `coordinator launch --workers N` with stand-in workers: small shell
//! scripts passed as `--worker-bin`, so spawning, the environment, log
//! files, tee, exit-code propagation, restarts and signal escalation are
//! tested on real processes without the trainer. (Real `worker train` runs
//! are in `launch_train.rs`.)

mod common;

use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use common::*;
use nf_worker::exit::Exit;

const T: Duration = Duration::from_secs(30);

/// A job directory with a stand-in worker script.
struct Job {
    dir: tempfile::TempDir,
}

impl Job {
    fn new(script: &str) -> Job {
        let dir = tempfile::tempdir().unwrap();
        let bin = dir.path().join("fake-worker");
        std::fs::write(&bin, format!("#!/bin/sh\n{script}\n")).unwrap();
        std::fs::set_permissions(&bin, std::fs::Permissions::from_mode(0o755)).unwrap();
        Job { dir }
    }

    fn path(&self) -> &Path {
        self.dir.path()
    }

    fn log(&self, rank: usize) -> String {
        std::fs::read_to_string(self.path().join(format!("logs/rank-{rank}.log"))).unwrap_or_default()
    }

    /// `coordinator launch --workers N` with this job's script, a free port,
    /// no metrics endpoint, output under the temp dir, and `extra`.
    fn launch(&self, workers: usize, extra: &[&str]) -> Proc {
        self.launch_env(workers, extra, &[])
    }

    fn launch_env(&self, workers: usize, extra: &[&str], envs: &[(&str, &str)]) -> Proc {
        let bin: PathBuf = self.path().join("fake-worker");
        let out = format!("job.out_dir={}", self.path().display());
        let logs = self.path().join("logs");
        let n = workers.to_string();
        let mut args = vec![
            "launch",
            "--workers",
            &n,
            "--worker-bin",
            bin.to_str().unwrap(),
            "--rdzv-port",
            "0",
            "--metrics-port",
            "0",
            "--set",
            &out,
            "--log-dir",
            logs.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        coordinator(&args, envs)
    }
}

#[test]
fn workers_get_the_documented_environment_and_rank0_is_teed() {
    let job = Job::new(
        r#"echo "env rank=$NF_RANK world=$NF_WORLD_SIZE local=$LOCAL_RANK/$NF_LOCAL_WORLD_SIZE torch=$RANK/$WORLD_SIZE restart=$NF_RESTART_COUNT token=${NF_JOB_TOKEN:+set} master=${MASTER_ADDR:-unset} slurm=${SLURM_PROCID:-unset} endpoint=$NF_RDZV_ENDPOINT args=$*"
echo "to stderr" >&2
exit 0"#,
    );
    // Launcher variables inherited from an enclosing job must not reach the workers.
    let mut c = job.launch_env(2, &[], &[("MASTER_ADDR", "elsewhere"), ("SLURM_PROCID", "5")]);
    assert_eq!(c.wait_exit(T), 0, "{}", c.dump());
    for r in 0..2 {
        let log = job.log(r);
        assert!(log.contains(&format!("env rank={r} world=2 local={r}/2 torch={r}/2 restart=0 token=set master=unset slurm=unset endpoint=127.0.0.1:")), "{log}\n{}", c.dump());
        assert!(log.contains("args=train --set job.out_dir="), "{log}");
        assert!(log.contains("to stderr"), "{log}");
        assert!(log.starts_with("=== generation 0 (restart 0), rank"), "{log}");
    }
    let out = c.stdout();
    assert!(out.contains("[rank 0] env rank=0"), "{}", c.dump());
    assert!(!out.contains("[rank 1]"), "only rank 0 is teed by default\n{}", c.dump());
    assert!(
        out.contains("[rank 0] to stderr"),
        "a worker's stderr shares its log and the console stream\n{}",
        c.dump()
    );
}

#[test]
fn tee_all_and_none() {
    let job = Job::new("echo hello from $NF_RANK");
    let mut c = job.launch(2, &["--tee", "all"]);
    assert_eq!(c.wait_exit(T), 0, "{}", c.dump());
    assert!(
        c.stdout().contains("[rank 0] hello from 0") && c.stdout().contains("[rank 1] hello from 1"),
        "{}",
        c.dump()
    );
    let mut c = job.launch(2, &["--tee", "none"]);
    assert_eq!(c.wait_exit(T), 0, "{}", c.dump());
    assert!(!c.stdout().contains("[rank"), "{}", c.dump());
    assert_eq!(job.log(1).matches("hello from 1").count(), 2, "logs append across runs");
}

#[test]
fn a_fatal_exit_code_is_the_jobs_and_is_not_retried() {
    // rank 1 has no data (3); rank 0 would wait for its peer forever.
    let job = Job::new(r#"if [ "$NF_RANK" = 1 ]; then exit 3; fi; sleep 30"#);
    let mut c = job.launch(2, &["--max-restarts", "2", "--stop-grace-ms", "200", "--kill-grace-ms", "500"]);
    let t = Instant::now();
    assert_eq!(c.wait_exit(T), Exit::Data.code(), "{}", c.dump());
    assert!(t.elapsed() < Duration::from_secs(10), "{:?}", t.elapsed());
    assert!(c.stderr().contains("rank 1 exited with 3 (no usable data or wrong schema)"), "{}", c.dump());
    assert!(c.stderr().contains("not retryable"), "{}", c.dump());
    assert_eq!(job.log(0).matches("=== generation").count(), 1, "no restart");
}

#[test]
fn retryable_failures_restart_up_to_max_restarts_with_the_restart_count() {
    let job = Job::new(r#"echo "restart=$NF_RESTART_COUNT"; exit 4"#);
    let mut c = job.launch(2, &["--max-restarts", "2"]);
    assert_eq!(c.wait_exit(T), Exit::Peer.code(), "{}", c.dump());
    let err = c.stderr();
    assert!(err.contains("restart 1 of 2") && err.contains("restart 2 of 2"), "{}", c.dump());
    assert!(err.contains("no restarts left (2 of 2 used)"), "{}", c.dump());
    let log = job.log(0);
    assert_eq!(log.matches("=== generation").count(), 3, "{log}");
    for k in 0..3 {
        assert!(log.contains(&format!("restart={k}")), "{log}");
    }
}

#[test]
fn a_signal_death_is_128_plus_the_signal_and_retryable() {
    let job = Job::new(r#"if [ "$NF_RESTART_COUNT" = 0 ] && [ "$NF_RANK" = 0 ]; then kill -9 $$; fi; exit 0"#);
    let mut c = job.launch(2, &["--max-restarts", "1"]);
    assert_eq!(c.wait_exit(T), 0, "restarted once, then everyone exited 0\n{}", c.dump());
    assert!(c.stderr().contains("exited with 137 (killed by signal 9)"), "{}", c.dump());
    let mut c = job.launch(2, &["--max-restarts", "0"]);
    assert_eq!(c.wait_exit(T), 137, "{}", c.dump());
}

#[test]
fn sigterm_is_forwarded_to_workers_and_the_job_exits_6() {
    let job = Job::new(
        r#"trap 'echo "rank $NF_RANK checkpointing"; exit 6' TERM; echo ready; while true; do sleep 0.05; done"#,
    );
    let mut c = job.launch(2, &[]);
    c.wait_stdout("[rank 0] ready", T);
    std::thread::sleep(Duration::from_millis(200));
    c.signal(libc::SIGTERM);
    assert_eq!(c.wait_exit(T), Exit::Preempted.code(), "{}", c.dump());
    for r in 0..2 {
        assert!(job.log(r).contains(&format!("rank {r} checkpointing")), "{}", job.log(r));
    }
}

#[test]
fn stuck_and_stopped_workers_are_escalated_to_sigkill() {
    // Rank 0 ignores SIGTERM; rank 1 SIGSTOPs itself (SIGTERM cannot reach it).
    // Neither joins, so the rendezvous times out, and Stop → SIGTERM → SIGKILL.
    let job =
        Job::new(r#"trap '' TERM; if [ "$NF_RANK" = 1 ]; then kill -STOP $$; fi; while true; do sleep 0.05; done"#);
    let mut c = job.launch(
        2,
        &["--rdzv-timeout-ms", "500", "--stop-grace-ms", "300", "--kill-grace-ms", "500", "--max-restarts", "0"],
    );
    let t = Instant::now();
    assert_eq!(c.wait_exit(T), Exit::Peer.code(), "{}", c.dump());
    assert!(t.elapsed() < Duration::from_secs(8), "{:?}\n{}", t.elapsed(), c.dump());
    let err = c.stderr();
    assert!(err.contains("rendezvous timed out: 0 of 2"), "{}", c.dump());
    assert!(err.contains("SIGTERM") && err.contains("SIGKILL"), "{}", c.dump());
    assert!(err.contains("exited with 137"), "{}", c.dump());
}

#[test]
fn a_missing_worker_binary_is_a_usage_error() {
    let mut c = coordinator(
        &["launch", "--workers", "1", "--worker-bin", "/nonexistent/worker", "--metrics-port", "0", "--rdzv-port", "0"],
        &[],
    );
    assert_eq!(c.wait_exit(T), Exit::Usage.code(), "{}", c.dump());
    assert!(c.stderr().contains("/nonexistent/worker"), "{}", c.dump());
}

#[test]
fn a_bad_config_is_a_usage_error_before_anything_starts() {
    let job = Job::new("exit 0");
    let mut c = job.launch(1, &["--set", "job.no_such_field=1"]);
    assert_eq!(c.wait_exit(T), Exit::Usage.code(), "{}", c.dump());
    assert!(job.log(0).is_empty());
    let mut c = coordinator(&["launch", "--metrics-port", "0"], &[]);
    assert_eq!(c.wait_exit(T), Exit::Usage.code(), "{}", c.dump());
    assert!(c.stderr().contains("--workers N"), "{}", c.dump());
}

#[test]
fn print_config_shows_the_resolved_config() {
    let mut c = coordinator(&["launch", "--cpu", "--world-size", "2", "--set", "job.steps=7", "--print-config"], &[]);
    assert_eq!(c.wait_exit(T), 0, "{}", c.dump());
    let out = c.stdout();
    assert!(out.contains("steps = 7") && out.contains("device = \"cpu\""), "{}", c.dump());
}
