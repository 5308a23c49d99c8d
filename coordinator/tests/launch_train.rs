//! `coordinator launch --workers 2` with the real `worker train` on the
//! tiny CPU config: a job end to end, and the failures the coordinator is
//! for — a worker killed with SIGKILL mid-run (restart from the latest
//! checkpoint, the run completes with parameters bit-identical to an
//! uninterrupted run), a SIGSTOPped worker (alive but silent: caught by the
//! heartbeat timeout, killed, restarted, again bit-identical), and a killed
//! coordinator (workers notice and exit cleanly on their own). More faults
//! (a crash mid-checkpoint, failed saves, non-finite losses, preemption and
//! resume, hostile rendezvous clients) are in `fault_tolerance.rs`.
//!
//! The `worker` and `coordinator` binaries come from `nf_testkit::bin`
//! (`NF_TEST_BIN_DIR`, or built with the cargo that built the test).

mod common;

use std::time::{Duration, Instant};

use common::train::*;
use common::*;
use nf_worker::exit::Exit;

#[test]
fn launch_two_workers_end_to_end() {
    // Each rank binds a port the kernel picks (metrics.port = "any") and
    // reports it: the coordinator's targets file lists what each bound.
    let job = TrainJob::new();
    let mut c = job.launch(4, 2, &["--set", "metrics.port=any", "--tee", "all"]);
    let addrs = job.metrics_addrs(&mut c);
    assert_eq!(c.wait_exit(T), 0, "{}", c.dump());
    assert!(job.checkpoint(4).is_dir(), "{}", c.dump());
    for r in 0..2 {
        assert!(job.log(r).contains("=== generation 0 (restart 0), rank"), "{}", job.log(r));
    }
    let out = c.stdout();
    assert!(out.contains("[rank 0] ") && out.contains("[rank 1] "), "{}", c.dump());
    assert!(c.stderr().contains("all 2 workers finished"), "{}", c.dump());
    let targets: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(job.out().join("prometheus-targets.json")).unwrap()).unwrap();
    let groups = targets.as_array().unwrap();
    assert_eq!(groups.len(), 2);
    for (r, g) in groups.iter().enumerate() {
        assert_eq!(g["labels"]["rank"], r.to_string());
        assert_eq!(g["targets"][0].as_str().unwrap(), addrs[r].to_string(), "{targets}");
    }
}

#[test]
fn kill_9_of_a_worker_restarts_from_the_checkpoint_and_the_run_completes() {
    let job = TrainJob::new();
    let mut c = job.launch(8, 2, &["--max-restarts", "1"]);
    let pids = worker_pids(&c, 0);
    job.wait_for("the first checkpoint", &c, || job.checkpoint(2).is_dir());
    signal(pids[1], libc::SIGKILL);
    let killed_at = Instant::now();
    c.wait_stderr("stopping all workers", T);
    // well within the default heartbeat timeout (10 s): the exit itself is the signal
    assert!(killed_at.elapsed() < Duration::from_secs(10), "noticed after {:?}\n{}", killed_at.elapsed(), c.dump());
    assert_eq!(c.wait_exit(T), 0, "{}", c.dump());
    let err = c.stderr();
    assert!(err.contains(&format!("rank 1 (pid {}) exited with 137 (killed by signal 9)", pids[1])), "{}", c.dump());
    assert!(err.contains("restart 1 of 1"), "{}", c.dump());
    let log = job.log(0);
    let gen1 = log.split("=== generation 1 (restart 1)").nth(1).unwrap_or_else(|| panic!("no generation 1 in\n{log}"));
    assert!(gen1.contains("resumed from"), "generation 1 did not resume:\n{log}");
    assert!(job.checkpoint(8).is_dir(), "{}", c.dump());
    // deterministic resume: the same parameters as a run that was never killed
    let reference = job.reference(8, 2, &[], &[]);
    assert_bit_identical(&job.checkpoints(), &reference, 8, &|| format!("{}\n--- rank 0 ---\n{log}", c.dump()));
}

#[test]
fn a_sigstopped_worker_is_caught_by_the_heartbeat_timeout_and_the_job_restarts() {
    let job = TrainJob::new();
    let timeout_ms = 2_000u64;
    let mut c = job.launch(8, 2, &["--max-restarts", "1", "--heartbeat-timeout-ms", &timeout_ms.to_string()]);
    let pids = worker_pids(&c, 0);
    job.wait_for("the first checkpoint", &c, || job.checkpoint(2).is_dir());
    signal(pids[1], libc::SIGSTOP);
    let stopped_at = Instant::now();
    let line = c.wait_stderr("rank 1 sent no heartbeat", T);
    let detected = stopped_at.elapsed();
    assert!(detected < Duration::from_millis(timeout_ms + 3_000), "detected after {detected:?}: {line}\n{}", c.dump());
    assert_eq!(c.wait_exit(T), 0, "{}", c.dump());
    let err = c.stderr();
    assert!(err.contains(&format!("SIGKILL to silent rank 1 (pid {})", pids[1])), "{}", c.dump());
    assert!(err.contains("restart 1 of 1"), "{}", c.dump());
    assert!(job.checkpoint(8).is_dir(), "{}", c.dump());
    let reference = job.reference(8, 2, &[], &[]);
    assert_bit_identical(&job.checkpoints(), &reference, 8, &|| {
        format!("{}\n--- rank 0 ---\n{}", c.dump(), job.log(0))
    });
}

/// Becomes the reaper of orphaned descendants, so the workers of a killed
/// coordinator can be waited for here.
fn become_subreaper() {
    // SAFETY: prctl(PR_SET_CHILD_SUBREAPER, 1) only changes who reaps our orphans.
    assert_eq!(unsafe { libc::prctl(libc::PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0) }, 0);
}

/// Waits for the exit code of an adopted process.
fn wait_pid(pid: u32, within: Duration) -> Option<i32> {
    let t = Instant::now();
    while t.elapsed() < within {
        let mut status = 0;
        // SAFETY: waitpid on a process reparented to us (see become_subreaper).
        let r = unsafe { libc::waitpid(pid as i32, &mut status, libc::WNOHANG) };
        if r == pid as i32 {
            return Some(if libc::WIFEXITED(status) {
                libc::WEXITSTATUS(status)
            } else {
                128 + libc::WTERMSIG(status)
            });
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    None
}

#[test]
fn workers_of_a_killed_coordinator_exit_cleanly_on_their_own() {
    become_subreaper();
    let job = TrainJob::new();
    let mut c = job.launch(1_000, 1_000, &[]);
    let pids = worker_pids(&c, 0);
    c.wait_stderr("Start sent to all 2 workers", T);
    job.wait_for("training to start", &c, || job.log(0).contains("nf-train: world 2"));
    std::thread::sleep(Duration::from_secs(2));
    c.signal(libc::SIGKILL);
    c.wait_exit(T);
    let killed_at = Instant::now();
    for (r, pid) in pids.into_iter().enumerate() {
        let code = wait_pid(pid, Duration::from_secs(60)).unwrap_or_else(|| {
            signal(pid, libc::SIGKILL);
            panic!("rank {r} (pid {pid}) still running 60 s after its coordinator died\n{}", job.log(r))
        });
        assert_eq!(code, Exit::Stopped.code(), "rank {r} exited with {code}:\n{}", job.log(r));
        assert!(job.log(r).contains("lost the coordinator"), "{}", job.log(r));
    }
    assert!(killed_at.elapsed() < Duration::from_secs(60));
}

#[test]
fn threads_mode_runs_the_whole_job_in_one_process() {
    let job = TrainJob::new();
    let sets = [
        format!("job.out_dir={}", job.out().display()),
        format!("data.urls=[\"{}\"]", job.dir.path().join("data").display()),
        format!("synth.out={:?}", job.dir.path().join("data").display().to_string()),
        "job.steps=2".to_string(),
        "checkpoint.every=2".to_string(),
        "metrics.port=0".to_string(),
    ];
    let config = config();
    let mut args = vec!["launch", "--cpu", "--world-size", "2", "--config", &config];
    for s in &sets {
        args.extend(["--set", s.as_str()]);
    }
    let mut c = coordinator(&args, &[]);
    assert_eq!(c.wait_exit(T), 0, "{}", c.dump());
    assert!(job.checkpoint(2).is_dir(), "{}", c.dump());
    assert!(c.stderr().contains("running 2 ranks as threads"), "{}", c.dump());
}

#[test]
fn sigterm_to_the_coordinator_makes_workers_checkpoint_and_the_job_exit_6() {
    let job = TrainJob::new();
    let mut c = job.launch(1_000, 1_000, &[]);
    c.wait_stderr("Start sent to all 2 workers", T);
    job.wait_for("training to start", &c, || job.log(0).contains("nf-train: world 2"));
    std::thread::sleep(Duration::from_secs(2));
    c.signal(libc::SIGTERM);
    assert_eq!(c.wait_exit(T), Exit::Preempted.code(), "{}", c.dump());
    let ckpts: Vec<_> = std::fs::read_dir(job.out().join("checkpoints"))
        .map(|d| {
            d.filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.starts_with("step-") && !n.contains("partial"))
                .collect()
        })
        .unwrap_or_default();
    assert!(!ckpts.is_empty(), "no checkpoint written on preemption\n{}\n{}", job.log(0), c.dump());
    for r in 0..2 {
        assert!(c.stderr().contains(&format!("rank {r} done with exit code 6")), "{}", c.dump());
    }
}
