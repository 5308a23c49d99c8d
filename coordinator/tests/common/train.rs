//! Real training jobs for the launch tests: `coordinator launch --workers 2
//! --cpu` with the real `worker train` on the tiny CPU config (8×8
//! synthetic latents, [`tiny_sets`]), each job in its own temp dir, fast
//! heartbeats and short grace periods for the faults the tests inject.
//! The readers of what they leave behind (rank logs here; checkpoints and
//! the bit-for-bit comparison with an uninterrupted run in nf-testkit).

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use super::coordinator;
use nf_testkit::*;

/// Generous: two workers share two cores (~1.5 s per step), and other tests
/// and jobs may run beside these.
pub const T: Duration = Duration::from_secs(240);

/// The tiny CPU config, as a `--config` argument.
pub fn config() -> String {
    tiny_config().display().to_string()
}

pub fn worker_bin() -> PathBuf {
    bin("worker")
}

/// A training job in a temp dir: its own data, outputs and logs.
pub struct TrainJob {
    pub dir: tempfile::TempDir,
}

impl TrainJob {
    pub fn new() -> Self {
        Self { dir: tempfile::tempdir().unwrap() }
    }

    pub fn out(&self) -> PathBuf {
        self.dir.path().join("out")
    }

    /// Rank `rank`'s log (every generation and launch of this job, appended).
    pub fn log(&self, rank: usize) -> String {
        std::fs::read_to_string(self.out().join(format!("logs/rank-{rank}.log"))).unwrap_or_default()
    }

    /// The part of rank `rank`'s log written by the last `launch` (each
    /// launch starts again at generation 0).
    pub fn last_launch_log(&self, rank: usize) -> String {
        let log = self.log(rank);
        log.rsplit("=== generation 0 (restart 0)").next().unwrap_or_default().to_string()
    }

    pub fn checkpoints(&self) -> PathBuf {
        self.out().join("checkpoints")
    }

    pub fn checkpoint(&self, step: u64) -> PathBuf {
        self.checkpoints().join(format!("step-{step:08}"))
    }

    /// Steps rank 0 has finished so far (lines of `metrics.jsonl`).
    pub fn steps_done(&self) -> usize {
        std::fs::read_to_string(self.out().join("metrics.jsonl")).map(|s| s.lines().count()).unwrap_or(0)
    }

    /// The `--set` overrides of a job writing to `out`: this job's data,
    /// `steps` steps, a checkpoint every `every`, fast heartbeats.
    pub fn sets(&self, out: &Path, steps: u64, every: u64) -> Vec<String> {
        let mut sets = tiny_sets(&self.dir.path().join("data"), out);
        sets.extend([
            format!("job.steps={steps}"),
            format!("checkpoint.every={every}"),
            "parallel.heartbeat_interval_ms=200".to_string(),
            "parallel.collective_timeout_ms=30000".to_string(),
        ]);
        sets
    }

    /// `coordinator launch --workers 2 --cpu` on the tiny config for `steps`
    /// steps, a checkpoint every `every`, plus `extra` arguments.
    pub fn launch(&self, steps: u64, every: u64, extra: &[&str]) -> Proc {
        self.launch_env(steps, every, extra, &[])
    }

    /// [`Self::launch`] with environment variables for the coordinator
    /// (which the workers inherit: the fault hooks).
    pub fn launch_env(&self, steps: u64, every: u64, extra: &[&str], envs: &[(&str, &str)]) -> Proc {
        self.launch_into(&self.out(), steps, every, extra, envs)
    }

    /// [`Self::launch`] with workers held back until the file `gate` exists
    /// (at most 120 s): the real `worker`, behind a shell script in the job
    /// dir that waits, then `exec`s it (same pid, so the coordinator still
    /// knows its workers).
    pub fn launch_gated(&self, gate: &Path, steps: u64, every: u64, extra: &[&str]) -> Proc {
        use std::os::unix::fs::PermissionsExt;
        let script = self.dir.path().join("gated-worker");
        let body = format!(
            "#!/bin/sh\ni=0\nwhile [ ! -e '{}' ] && [ $i -lt 2400 ]; do sleep 0.05; i=$((i+1)); done\nexec '{}' \"$@\"\n",
            gate.display(),
            worker_bin().display()
        );
        std::fs::write(&script, body).unwrap();
        std::fs::set_permissions(&script, std::fs::Permissions::from_mode(0o755)).unwrap();
        self.launch_bin(&script, &self.out(), steps, every, extra, &[])
    }

    fn launch_into(&self, out: &Path, steps: u64, every: u64, extra: &[&str], envs: &[(&str, &str)]) -> Proc {
        self.launch_bin(&worker_bin(), out, steps, every, extra, envs)
    }

    fn launch_bin(
        &self,
        bin: &Path,
        out: &Path,
        steps: u64,
        every: u64,
        extra: &[&str],
        envs: &[(&str, &str)],
    ) -> Proc {
        let sets = self.sets(out, steps, every);
        let config = config();
        let mut args: Vec<&str> =
            vec!["launch", "--workers", "2", "--cpu", "--config", &config, "--worker-bin", bin.to_str().unwrap()];
        args.extend(["--rdzv-port", "0", "--metrics-port", "0", "--stop-grace-ms", "2000", "--kill-grace-ms", "5000"]);
        for s in &sets {
            args.extend(["--set", s.as_str()]);
        }
        args.extend_from_slice(extra);
        coordinator(&args, envs)
    }

    /// Runs the same job uninterrupted (same data, seed and `--set`s from
    /// `extra`, no faults) into `<dir>/reference`; returns its checkpoint root.
    pub fn reference(&self, steps: u64, every: u64, extra: &[&str], envs: &[(&str, &str)]) -> PathBuf {
        let out = self.dir.path().join("reference");
        let mut c = self.launch_into(&out, steps, every, extra, envs);
        assert_eq!(c.wait_exit(T), 0, "the uninterrupted reference run failed\n{}", c.dump());
        out.join("checkpoints")
    }

    pub fn wait_for(&self, what: &str, c: &Proc, cond: impl Fn() -> bool) {
        wait_for(what, T, || c.dump(), cond)
    }

    /// The `/metrics` address of each of the 2 ranks of `c` (a launch of
    /// this job with `metrics.port = "any"`), from the line each printed in
    /// its log; panics with the job's output if one is missing.
    pub fn metrics_addrs(&self, c: &mut Proc) -> Vec<SocketAddr> {
        let logs = || format!("{}\n{}", self.log(0), self.log(1));
        (0..2)
            .map(|r| {
                c.listening_in(&format!("rank {r}: metrics"), T, logs)
                    .unwrap_or_else(|e| panic!("rank {r}: {e:?}\n{}\n{}", c.dump(), logs()))
            })
            .collect()
    }
}

/// The worker pids of `generation`, from the coordinator's log.
pub fn worker_pids(c: &Proc, generation: u64) -> Vec<u32> {
    let line = c.wait_stderr(&format!("generation {generation}: started 2 workers (pids ["), T);
    let list = line.split("pids [").nth(1).unwrap().split(']').next().unwrap();
    list.split(',').map(|p| p.trim().parse().unwrap()).collect()
}
