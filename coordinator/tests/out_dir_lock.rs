//! One job per out_dir, with the real binaries (tiny preset, 8×8 synthetic
//! latents): while `coordinator launch --workers 2` trains (the coordinator
//! holds the lock; its workers pass it), a second `coordinator launch
//! --workers`, a `coordinator launch --cpu --world-size` and a standalone
//! `worker train` on the same out_dir each exit 2 naming the holder, and the
//! first job ends bit-identical to an uninterrupted run. Under `coordinator
//! serve` rank 0 holds the lock, and a `kill -9` of it frees the out_dir at
//! once (no stale lock).

mod common;

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use common::train::*;
use common::*;
use nf_worker::exit::Exit;

/// `worker train` on the tiny config writing to `out`, with only `envs`
/// (and `RUST_LOG`) in its environment; stdout and stderr go to `log`.
fn spawn_worker(job: &TrainJob, out: &Path, steps: u64, envs: &[(&str, &str)], log: &Path) -> (Child, String) {
    let mut cmd = Command::new(worker_bin());
    cmd.args(["train", "--config"]).arg(tiny_config());
    for s in job.sets(out, steps, 1_000).iter().chain([&"job.device=\"cpu\"".to_string()]) {
        cmd.args(["--set", s]);
    }
    let f = std::fs::File::create(log).unwrap();
    cmd.env_clear().env("RUST_LOG", "info").envs(envs.iter().copied()).stdin(Stdio::null());
    cmd.stdout(Stdio::from(f.try_clone().unwrap())).stderr(Stdio::from(f));
    let shown = format!("{cmd:?}");
    (cmd.spawn().unwrap_or_else(|e| panic!("{shown}: {e}")), shown)
}

/// Waits for `child` (at most `T`); its exit code.
fn wait(child: &mut Child, shown: &str) -> i32 {
    let t = Instant::now();
    loop {
        if let Some(st) = child.try_wait().unwrap() {
            return st.code().unwrap_or(-1);
        }
        if t.elapsed() > T {
            let _ = child.kill();
            panic!("{shown} did not exit within {T:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// A standalone `worker train` of `steps` steps on `out`: (exit code, output).
fn worker_train(job: &TrainJob, out: &Path, steps: u64, name: &str) -> (i32, String) {
    let log = job.dir.path().join(format!("{name}.log"));
    let (mut child, shown) = spawn_worker(job, out, steps, &[], &log);
    let code = wait(&mut child, &shown);
    (code, format!("command: {shown}\n{}", std::fs::read_to_string(&log).unwrap_or_default()))
}

fn in_use_by(pid: u32) -> String {
    format!("is in use by another job: pid {pid} on host ")
}

#[test]
fn a_second_job_on_the_same_out_dir_exits_2_naming_the_holder_and_the_first_is_unaffected() {
    let job = TrainJob::new();
    let mut first = job.launch(6, 2, &[]);
    // Start is sent once rank 0 is past the lock: the workers accepted their launcher's.
    first.wait_stderr("Start sent to all 2 workers", T);
    let holder = in_use_by(first.pid());
    let lock = job.out().join("nf-train.lock");

    // another coordinator with worker processes: refused before it starts any
    let mut second = job.launch(6, 2, &[]);
    assert_eq!(second.wait_exit(T), Exit::Usage.code(), "{}", second.dump());
    let err = second.stderr();
    assert!(err.contains(&holder) && err.contains("coordinator launch --workers 2"), "{}", second.dump());
    assert!(err.contains(&format!("(lock {})", lock.display())), "{}", second.dump());
    assert!(!err.contains("started 2 workers"), "{}", second.dump());

    // ranks as threads of one process
    let (sets, config) = (job.sets(&job.out(), 6, 2), config());
    let mut args: Vec<&str> = vec!["launch", "--cpu", "--world-size", "1", "--config", &config, "--metrics-port", "0"];
    for s in &sets {
        args.extend(["--set", s.as_str()]);
    }
    let mut threads = coordinator(&args, &[]);
    assert_eq!(threads.wait_exit(T), Exit::Usage.code(), "{}", threads.dump());
    assert!(threads.stderr().contains(&holder), "{}", threads.dump());

    // a standalone worker
    let (code, out) = worker_train(&job, &job.out(), 6, "standalone");
    assert_eq!(code, Exit::Usage.code(), "{out}");
    assert!(out.contains(&holder), "{out}");

    // The first job: unaffected, every step trained once, and only by it.
    assert_eq!(first.wait_exit(T), 0, "{}", first.dump());
    assert_eq!(job.steps_done(), 6, "metrics.jsonl has lines from another job\n{}", first.dump());
    assert_eq!(job.log(0).matches("=== generation 0").count(), 1, "{}", job.log(0));
    let reference = job.reference(6, 2, &[], &[]);
    assert_bit_identical(&job.checkpoints(), &reference, 6, &|| first.dump());
    // Released at the end: the out_dir can be used again.
    let (code, out) = worker_train(&job, &job.out(), 7, "after");
    assert_eq!(code, 0, "{out}");
}

#[test]
fn under_serve_rank_0_holds_the_lock_and_a_kill_9_frees_it() {
    let job = TrainJob::new();
    let (_serve, ep) = serve(1, &[]);
    let log = job.dir.path().join("rank0.log");
    let env = [("NF_RDZV_ENDPOINT", ep.as_str()), ("NF_JOB_TOKEN", TOKEN), ("NF_RANK", "0"), ("NF_WORLD_SIZE", "1")];
    let (mut rank0, shown) = spawn_worker(&job, &job.out(), 1_000, &env, &log);
    let t = Instant::now();
    while job.steps_done() < 1 {
        if let Some(st) = rank0.try_wait().unwrap() {
            panic!("{shown} exited with {st}\n{}", std::fs::read_to_string(&log).unwrap_or_default());
        }
        assert!(t.elapsed() < T, "no step within {T:?}\n{}", std::fs::read_to_string(&log).unwrap_or_default());
        std::thread::sleep(Duration::from_millis(50));
    }

    let (code, out) = worker_train(&job, &job.out(), 2, "second");
    assert_eq!(code, Exit::Usage.code(), "{out}");
    assert!(out.contains(&in_use_by(rank0.id())) && out.contains("worker train"), "{out}");

    // No stale lock: the kernel drops it with the process.
    signal(rank0.id(), libc::SIGKILL);
    let _ = rank0.wait();
    let (code, out) = worker_train(&job, &job.out(), 2, "after-kill");
    assert_eq!(code, 0, "{out}");
}
