//! Faults injected into real `coordinator launch --workers 2 --cpu` jobs
//! (the real `worker train`, tiny preset, 8×8 synthetic latents, a few
//! steps), and what must hold afterwards. docs/fault-tolerance.md has the
//! table; kill -9, SIGSTOP and a killed coordinator are in `launch_train.rs`.
//!
//! - a crash between a checkpoint's data files and its pointer
//!   (`NF_FAULT_CRASH_BEFORE_COMMIT`): `latest` still names the previous
//!   checkpoint, the resumed run removes the partial directory and ends
//!   bit-identical to an uninterrupted run;
//! - failed saves (the checkpoint directory cannot be created; a commit
//!   that cannot rename into place): logged on every rank, counted in
//!   `nf_checkpoint_failures_total`, training continues, later saves
//!   succeed, and the run ends bit-identical;
//! - non-finite losses on one rank (`NF_FAULT_NONFINITE`): isolated ones are
//!   skipped on both ranks and counted; `job.max_nonfinite_steps`
//!   consecutive ones stop the job with exit 5;
//! - SIGTERM (preemption): checkpoint, exit 6, and the next launch resumes
//!   from that checkpoint bit-identically;
//! - hostile rendezvous clients during a real run: refused and logged, the
//!   job unaffected; the rendezvous binds loopback and the token travels
//!   only in the workers' environment;
//! - a real `worker train` without the token, or with a wrong one: it does
//!   not start (exit 2), the coordinator logs the refusal, and the job still
//!   completes with the right worker.
//!
//! The `worker` and `coordinator` binaries come from `nf_testkit::bin`
//! (`NF_TEST_BIN_DIR`, or built with the cargo that built the test).

mod common;

use common::train::*;
use common::*;
use nf_worker::checkpoint::{latest, read_tensors, read_train_state};
use nf_worker::exit::Exit;
use nf_worker::protocol::{CoordMsg, WorkerMsg, PROTOCOL_VERSION};
use nf_worker::trainer::FAULT_NONFINITE;

/// The worker's hook that aborts rank 0 inside `save_checkpoint`, after every
/// rank's files are in `step-N.partial/` and before `train_state.json`, the
/// rename and the `latest` pointer.
const FAULT_CRASH_BEFORE_COMMIT: &str = "NF_FAULT_CRASH_BEFORE_COMMIT";

/// No core files from the deliberate abort (children inherit the limit;
/// nextest runs each test in its own process).
fn no_core_dumps() {
    let zero = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
    // SAFETY: setrlimit with a valid struct; only this test process and its children.
    assert_eq!(unsafe { libc::setrlimit(libc::RLIMIT_CORE, &zero) }, 0);
}

/// The lines of `log` containing `needle`.
fn count(log: &str, needle: &str) -> usize {
    log.lines().filter(|l| l.contains(needle)).count()
}

#[test]
fn a_crash_between_the_checkpoint_files_and_the_pointer_keeps_the_previous_checkpoint() {
    no_core_dumps();
    let job = TrainJob::new();
    // Rank 0 aborts while saving step 4, once both ranks' files are written.
    let mut c = job.launch_env(6, 2, &["--max-restarts", "0"], &[(FAULT_CRASH_BEFORE_COMMIT, "4")]);
    let code = c.wait_exit(T);
    let dump = || format!("{}\n--- rank 0 ---\n{}", c.dump(), job.log(0));
    assert_ne!(code, 0, "{}", dump());
    assert!(job.log(0).contains("NF_FAULT_CRASH_BEFORE_COMMIT: aborting at step 4"), "{}", dump());
    assert!(c.stderr().contains("exited with 134 (killed by signal 6)"), "{}", dump());

    // The partial directory holds the data files but no marker; `latest` was not moved.
    let partial = job.checkpoints().join("step-00000004.partial");
    for f in ["model.safetensors", "optimizer-00000-of-00001.safetensors"] {
        assert!(partial.join(f).is_file(), "{} has no {f}\n{}", partial.display(), dump());
    }
    assert!(!partial.join("train_state.json").exists());
    assert!(!job.checkpoint(4).exists());
    let pointer = std::fs::read_to_string(job.checkpoints().join("latest")).unwrap();
    assert_eq!(pointer.trim(), "step-00000002");
    assert_eq!(latest(&job.checkpoints()), Some(job.checkpoint(2)));

    // The next launch (no hook) removes the partial directory, resumes from step 2, finishes.
    let mut c2 = job.launch(6, 2, &[]);
    assert_eq!(c2.wait_exit(T), 0, "{}", c2.dump());
    let log = job.last_launch_log(0);
    assert!(log.contains(&format!("removed incomplete checkpoint {}", partial.display())), "{log}");
    assert!(log.contains(&format!("resumed from {} at step 2", job.checkpoint(2).display())), "{log}");
    assert!(!partial.exists());
    let reference = job.reference(6, 2, &[], &[]);
    assert_bit_identical(&job.checkpoints(), &reference, 6, &|| format!("{}\n--- rank 0 ---\n{log}", c2.dump()));
}

#[test]
fn failed_checkpoint_saves_are_logged_and_counted_and_training_continues() {
    // Both ranks serve /metrics on ports the kernel picks.
    let job = TrainJob::new();
    // The checkpoint directory's parent is a regular file: creating it fails
    // with ENOTDIR for every user, root included (CI runs as root, which a
    // chmod 0555 directory would not stop).
    let blocker = job.dir.path().join("blocked");
    std::fs::write(&blocker, b"a file where a directory should be").unwrap();
    let ckpt = blocker.join("checkpoints");
    let set = format!("checkpoint.dir={}", ckpt.display());
    let mut c = job.launch(8, 1, &["--set", &set, "--set", "metrics.port=any"]);
    let addrs = job.metrics_addrs(&mut c);
    let failures = |r: usize| scrape(&addrs[r].to_string(), "nf_checkpoint_failures_total");
    job.wait_for("two failed saves counted on both ranks", &c, || {
        (0..2).all(|r| failures(r).is_some_and(|n| n >= 2.0))
    });
    assert!(!ckpt.exists());
    // The disk is back, so the next saves succeed, except step 6's commit:
    // a regular file where its final directory goes cannot be replaced.
    std::fs::remove_file(&blocker).unwrap();
    std::fs::create_dir_all(&ckpt).unwrap();
    std::fs::write(ckpt.join("step-00000006"), b"in the way").unwrap();
    assert_eq!(c.wait_exit(T), 0, "{}", c.dump());

    let log = job.log(0);
    let failed = count(&log, "failed: checkpoint");
    let early = (1..=8).take_while(|s| log.contains(&format!("checkpoint at step {s} failed"))).count();
    assert!(early >= 2 && log.contains("training continues"), "{log}");
    assert!(
        log.contains(&format!("checkpoint at step 1 failed: checkpoint {}: Not a directory", ckpt.display())),
        "{log}"
    );
    assert!(log.contains("checkpoint at step 6 failed: checkpoint"), "{log}");
    assert_eq!(failed, early + 1, "failed saves: steps 1..={early} (no directory) and 6 (commit)\n{log}");
    assert!(
        job.log(1).contains("checkpoint at step 6 failed: rank 0 failed to commit the checkpoint"),
        "{}",
        job.log(1)
    );
    assert_eq!(job.steps_done(), 8, "training went on through the failed saves\n{log}");
    let reference = job.reference(8, 1, &[], &[]);
    assert_bit_identical(&ckpt, &reference, 8, &|| format!("{}\n--- rank 0 ---\n{log}", c.dump()));
}

#[test]
fn isolated_nonfinite_steps_on_one_rank_are_skipped_on_every_rank() {
    let shard = "parallel.shard=\"optimizer\""; // each rank then saves its own optimizer shard

    // Both ranks serve /metrics on ports the kernel picks.
    let job = TrainJob::new();
    // Rank 1's loss is NaN in step attempts 1 and 3: steps 1 and 2 are each skipped once.
    let mut c = job.launch_env(6, 3, &["--set", shard, "--set", "metrics.port=any"], &[(FAULT_NONFINITE, "1:1,3")]);
    let addrs = job.metrics_addrs(&mut c);
    let nonfinite = |r: usize| scrape(&addrs[r].to_string(), "nf_nonfinite_steps_total");
    job.wait_for("both ranks to count 2 non-finite steps", &c, || (0..2).all(|r| nonfinite(r) == Some(2.0)));
    assert_eq!(c.wait_exit(T), 0, "{}", c.dump());

    for r in 0..2 {
        let log = job.log(r);
        for step in [1, 2] {
            let line = format!("step {step}: non-finite loss or gradient on 1 rank(s)");
            assert_eq!(count(&log, &line), 1, "rank {r}: {line:?}\n{log}");
        }
        assert_eq!(count(&log, "skipped on every rank"), 2, "rank {r}\n{log}");
    }
    assert_eq!(count(&job.log(1), "(this rank: loss NaN"), 2, "{}", job.log(1));
    assert_eq!(count(&job.log(0), "(this rank: loss NaN"), 0, "{}", job.log(0));
    assert_eq!(job.steps_done(), 6);

    // Both ranks applied the same 6 updates to their shards.
    let last = latest(&job.checkpoints()).unwrap();
    let st = read_train_state(&last).unwrap();
    assert_eq!((st.step, st.nonfinite_steps), (6, 2));
    for r in 0..2 {
        let (t, _) = read_tensors(&last.join(format!("optimizer-{r:05}-of-00002.safetensors"))).unwrap();
        assert_eq!(
            t["step"].flatten_all().unwrap().to_vec1::<i64>().unwrap(),
            vec![6],
            "rank {r}'s optimizer step count"
        );
    }
    // Skipping is the job's decision, not the rank's: the same faults on rank 0
    // give the same parameters, bit for bit.
    let reference = job.reference(6, 3, &["--set", shard], &[(FAULT_NONFINITE, "0:1,3")]);
    assert_bit_identical(&job.checkpoints(), &reference, 6, &|| c.dump());
}

#[test]
fn consecutive_nonfinite_steps_stop_the_job_with_exit_5() {
    let job = TrainJob::new();
    // Three NaN attempts in a row at step 2, with a limit of 3: fatal, never retried.
    let mut c = job.launch_env(
        6,
        2,
        &["--max-restarts", "2", "--set", "job.max_nonfinite_steps=3"],
        &[(FAULT_NONFINITE, "0:2,3,4")],
    );
    assert_eq!(c.wait_exit(T), Exit::NonFinite.code(), "{}", c.dump());
    let msg = "3 consecutive non-finite steps (last at step 2); stopping (job.max_nonfinite_steps = 3)";
    for r in 0..2 {
        assert!(job.log(r).contains(&format!("worker rank {r}: {msg}")), "rank {r}:\n{}", job.log(r));
    }
    let err = c.stderr();
    assert!(err.contains(msg), "{}", c.dump());
    assert!(err.contains("exit code 5 is not retryable"), "{}", c.dump());
    assert!(!err.contains("generation 1"), "restarted a fatal failure\n{}", c.dump());
    // Nothing lost: the checkpoint before the bad steps is the latest.
    assert_eq!(latest(&job.checkpoints()), Some(job.checkpoint(2)), "{}", c.dump());
}

#[test]
fn a_preempted_job_resumes_from_its_sigterm_checkpoint_bit_identical() {
    let job = TrainJob::new();
    // No periodic checkpoints: the one to resume from is the preemption's.
    let mut c = job.launch(6, 1_000, &[]);
    job.wait_for("two steps", &c, || job.steps_done() >= 2);
    c.signal(libc::SIGTERM);
    assert_eq!(c.wait_exit(T), Exit::Preempted.code(), "{}", c.dump());
    let saved = latest(&job.checkpoints())
        .unwrap_or_else(|| panic!("no checkpoint written on preemption\n{}\n{}", c.dump(), job.log(0)));
    let k = read_train_state(&saved).unwrap().step;
    assert!((2..6).contains(&k), "preempted at step {k}\n{}", c.dump());

    let mut c2 = job.launch(6, 1_000, &[]);
    assert_eq!(c2.wait_exit(T), 0, "{}", c2.dump());
    let log = job.last_launch_log(0);
    assert!(log.contains(&format!("resumed from {} at step {k}", saved.display())), "{log}");
    let reference = job.reference(6, 1_000, &[], &[]);
    assert_bit_identical(&job.checkpoints(), &reference, 6, &|| format!("{}\n--- rank 0 ---\n{log}", c2.dump()));
}

/// `name` from the environment of process `pid`.
fn environ_var(pid: u32, name: &str) -> Option<String> {
    let env = std::fs::read(format!("/proc/{pid}/environ")).ok()?;
    env.split(|&b| b == 0)
        .find_map(|kv| kv.strip_prefix(format!("{name}=").as_bytes()).map(|v| String::from_utf8_lossy(v).into_owned()))
}

#[test]
fn hostile_rendezvous_clients_are_refused_and_logged_while_a_launched_job_trains_on() {
    let job = TrainJob::new();
    let mut c = job.launch(4, 4, &[]);
    let ep = rendezvous_addr(&mut c, T);
    assert!(ep.starts_with("127.0.0.1:"), "a local launch must bind loopback: {ep}");
    let pids = worker_pids(&c, 0);
    c.wait_stderr("Start sent to all 2 workers", T);

    // The token: generated, 128 bits, in the workers' environment only.
    let token = environ_var(pids[0], "NF_JOB_TOKEN").expect("NF_JOB_TOKEN in rank 0's environment");
    assert!(token.len() == 32 && token.bytes().all(|b| b.is_ascii_hexdigit()), "{token:?}");
    for &pid in &pids {
        assert_eq!(environ_var(pid, "NF_JOB_TOKEN").as_deref(), Some(token.as_str()));
        let cmdline = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap();
        assert!(!String::from_utf8_lossy(&cmdline).contains(&token), "the token is on pid {pid}'s command line");
    }

    let refused = |m: Option<CoordMsg>, needle: &str| {
        assert!(
            matches!(&m, Some(CoordMsg::Refused { reason }) if reason.contains(needle)),
            "{needle:?}: got {m:?}\n{}",
            c.dump()
        );
    };
    refused(send_first(&ep, &join_msg("not-the-token", Some(0))), "wrong job token");
    let mut j = join_msg(&token, Some(0));
    if let WorkerMsg::Join { version, .. } = &mut j {
        *version = PROTOCOL_VERSION + 1;
    }
    refused(send_first(&ep, &j), "protocol version");
    // The right token from a process this coordinator did not start...
    refused(send_first(&ep, &join_msg(&token, Some(1))), "is not a worker this coordinator spawned");
    // ...and a second claimant of rank 1 with its pid.
    let mut j = join_msg(&token, Some(1));
    if let WorkerMsg::Join { pid, .. } = &mut j {
        *pid = pids[1];
    }
    refused(send_first(&ep, &j), "rank 1 is already taken");
    // Oversized, malformed and foreign frames: dropped without an answer.
    assert_bad_frames_get_no_answer(&ep);

    // The job is unaffected.
    assert_eq!(c.wait_exit(T), 0, "{}", c.dump());
    assert!(job.checkpoint(4).is_dir(), "{}", c.dump());
    assert!(!c.stderr().contains("generation 1"), "{}", c.dump());
    let err = c.stderr();
    for needle in [
        "wrong job token",
        "protocol version",
        "is not a worker this coordinator spawned",
        "already taken",
        "exceeds",
        "malformed",
        "not a Join",
        "all 2 workers finished",
    ] {
        assert!(err.contains(needle), "no log line with {needle:?}\n{}", c.dump());
    }
    for (what, text) in [
        ("coordinator stdout", c.stdout()),
        ("coordinator stderr", err),
        ("rank 0 log", job.log(0)),
        ("rank 1 log", job.log(1)),
    ] {
        assert!(!text.contains(&token), "the token appears in the {what}");
    }
}

/// Runs the real `worker train` (2 steps, outputs and data under `dir`) with
/// only `envs` in its environment; (exit code, stderr).
fn worker_train(envs: &[(&str, &str)], dir: &std::path::Path) -> (i32, String) {
    let mut cmd = std::process::Command::new(worker_bin());
    cmd.args(["train", "--config"]).arg(tiny_config());
    let data = format!("data.urls=[\"{}\"]", dir.join("data").display());
    let synth = format!("synth.out={:?}", dir.join("data").display().to_string());
    for s in [
        &format!("job.out_dir={}", dir.join("out").display()),
        &data,
        &synth,
        "job.steps=2",
        "metrics.port=0",
        "job.device=\"cpu\"",
    ] {
        cmd.args(["--set", s]);
    }
    cmd.env_clear().envs(envs.iter().copied());
    let (code, _, stderr) = run(&mut cmd, T);
    (code, stderr)
}

#[test]
fn a_worker_without_the_right_token_does_not_join() {
    let tmp = tempfile::tempdir().unwrap();
    let (dir, out) = (tmp.path(), tmp.path().join("out"));
    let (mut c, ep) = serve(1, &[]);
    // No token at all: the worker refuses to start.
    let (code, err) = worker_train(&[("NF_RDZV_ENDPOINT", &ep), ("NF_RANK", "0"), ("NF_WORLD_SIZE", "1")], dir);
    assert_eq!(code, Exit::Usage.code(), "{err}");
    assert!(err.contains("NF_JOB_TOKEN is not set"), "{err}");
    // A wrong token: refused by the coordinator, which logs it; fatal for the worker.
    let (code, err) = worker_train(
        &[("NF_RDZV_ENDPOINT", &ep), ("NF_JOB_TOKEN", "not-the-job-token"), ("NF_RANK", "0"), ("NF_WORLD_SIZE", "1")],
        dir,
    );
    assert_eq!(code, Exit::Usage.code(), "{err}\n{}", c.dump());
    assert!(err.contains("wrong job token"), "{err}");
    c.wait_stderr("refused join", T);
    assert!(!out.exists(), "the refused worker wrote outputs");
    // The job still waits for its worker: a correct one finishes it.
    let (code, err) = worker_train(
        &[("NF_RDZV_ENDPOINT", &ep), ("NF_JOB_TOKEN", TOKEN), ("NF_RANK", "0"), ("NF_WORLD_SIZE", "1")],
        dir,
    );
    assert_eq!(code, 0, "{err}\n{}", c.dump());
    assert_eq!(c.wait_exit(T), 0, "{}", c.dump());
}
