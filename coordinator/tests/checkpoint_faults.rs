//! Damaged checkpoints on disk, resumed by the real binaries (tiny preset,
//! 8×8 synthetic latents, a few steps). docs/fault-tolerance.md has the table.
//!
//! - a flipped byte in one rank's optimizer shard of the latest checkpoint
//!   (`coordinator launch --workers 2`, shard = optimizer): detected by its
//!   digest, that checkpoint is skipped and set aside, the previous one is
//!   resumed, and the run ends bit-identical to an uninterrupted one;
//! - a truncated latest checkpoint (`coordinator launch --cpu --world-size 2`,
//!   ranks as threads): the same fallback, not a config error;
//! - every checkpoint damaged (standalone `worker train`): exit 8 naming each
//!   damaged file, nothing moved; `checkpoint.resume = { path = ... }` to a
//!   damaged one: exit 8 naming the file.
//!
//! The `worker` and `coordinator` binaries come from `nf_testkit::bin`
//! (`NF_TEST_BIN_DIR`, or built with the cargo that built the test).

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::train::*;
use common::*;
use nf_worker::checkpoint::{latest, read_train_state};
use nf_worker::exit::Exit;

fn flip_byte(p: &Path, at: usize) {
    let mut b = std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    b[at] ^= 0x5a;
    std::fs::write(p, b).unwrap();
}

fn truncate_to(p: &Path, len: u64) {
    std::fs::OpenOptions::new().write(true).open(p).unwrap().set_len(len).unwrap();
}

fn size(p: &Path) -> u64 {
    std::fs::metadata(p).unwrap_or_else(|e| panic!("{}: {e}", p.display())).len()
}

/// `coordinator launch --cpu --world-size 2` (ranks as threads of the
/// coordinator) on the tiny config, writing to `out`.
fn launch_threads(job: &TrainJob, out: &Path, steps: u64, every: u64) -> Proc {
    let (sets, config) = (job.sets(out, steps, every), config());
    let mut args: Vec<&str> = vec!["launch", "--cpu", "--world-size", "2", "--config", &config, "--metrics-port", "0"];
    for s in &sets {
        args.extend(["--set", s.as_str()]);
    }
    coordinator(&args, &[])
}

/// The real `worker train` on its own (world 1) writing to `out`; (exit
/// code, stderr). Only `RUST_LOG` is in its environment.
fn worker_train(job: &TrainJob, out: &Path, steps: u64, every: u64, extra: &[String]) -> (i32, String) {
    let mut cmd = Command::new(worker_bin());
    cmd.args(["train", "--config"]).arg(tiny_config());
    for s in job.sets(out, steps, every).iter().chain(extra).chain([&"job.device=\"cpu\"".to_string()]) {
        cmd.args(["--set", s]);
    }
    cmd.env_clear().env("RUST_LOG", "info");
    let shown = format!("{cmd:?}");
    let (code, _, stderr) = run(&mut cmd, T);
    (code, format!("command: {shown}\n{stderr}"))
}

fn set_aside(job: &TrainJob, step: u64) -> PathBuf {
    job.checkpoints().join(format!("step-{step:08}.invalid"))
}

#[test]
fn a_flipped_byte_in_a_ranks_optimizer_shard_is_detected_and_the_previous_checkpoint_resumed() {
    let job = TrainJob::new();
    let shard = ["--set", "parallel.shard=\"optimizer\""]; // each rank writes its own shard
    let mut c = job.launch(4, 2, &shard);
    assert_eq!(c.wait_exit(T), 0, "{}", c.dump());
    // One byte in the middle of rank 1's shard (tensor data, not the header).
    let damaged = job.checkpoint(4).join("optimizer-00001-of-00002.safetensors");
    flip_byte(&damaged, size(&damaged) as usize / 2);

    let mut c2 = job.launch(6, 2, &shard);
    assert_eq!(c2.wait_exit(T), 0, "{}", c2.dump());
    let log = job.last_launch_log(0);
    let context = || format!("{}\n--- rank 0 ---\n{log}", c2.dump());
    let warning = format!(
        "checkpoint {} is invalid, skipped: checkpoint {}: SHA-256 ",
        job.checkpoint(4).display(),
        damaged.display()
    );
    assert!(log.contains(&warning), "no warning {warning:?}\n{}", context());
    assert!(log.contains("the manifest says"), "{}", context());
    assert!(log.contains(&format!("resumed from {} at step 2", job.checkpoint(2).display())), "{}", context());
    // The damaged checkpoint is kept aside for inspection, out of rotation's way.
    let aside = set_aside(&job, 4);
    assert!(aside.join("optimizer-00001-of-00002.safetensors").is_file(), "{}", context());
    assert!(
        log.contains(&format!(
            "set the invalid checkpoint {} aside as {}",
            job.checkpoint(4).display(),
            aside.display()
        )),
        "{}",
        context()
    );
    assert_eq!(latest(&job.checkpoints()), Some(job.checkpoint(6)));

    let reference = job.reference(6, 2, &shard, &[]);
    assert_bit_identical(&job.checkpoints(), &reference, 6, &context);
}

#[test]
fn a_truncated_latest_checkpoint_falls_back_to_the_previous_one_instead_of_failing() {
    let job = TrainJob::new();
    let mut c = launch_threads(&job, &job.out(), 4, 2);
    assert_eq!(c.wait_exit(T), 0, "{}", c.dump());
    let model = job.checkpoint(4).join("model.safetensors");
    let full = size(&model);
    truncate_to(&model, full / 2);

    let mut c2 = launch_threads(&job, &job.out(), 6, 2);
    assert_eq!(c2.wait_exit(T), 0, "a truncated checkpoint must not stop the job\n{}", c2.dump());
    let err = c2.stderr();
    let warning = format!(
        "checkpoint {} is invalid, skipped: checkpoint {}: {} bytes, the manifest says {full}",
        job.checkpoint(4).display(),
        model.display(),
        full / 2
    );
    assert!(err.contains(&warning), "no warning {warning:?}\n{}", c2.dump());
    assert!(err.contains(&format!("resumed from {} at step 2", job.checkpoint(2).display())), "{}", c2.dump());
    assert!(set_aside(&job, 4).is_dir(), "{}", c2.dump());

    let reference = job.dir.path().join("reference");
    let mut r = launch_threads(&job, &reference, 6, 2);
    assert_eq!(r.wait_exit(T), 0, "the uninterrupted reference run failed\n{}", r.dump());
    assert_bit_identical(&job.checkpoints(), &reference.join("checkpoints"), 6, &|| c2.dump());
}

#[test]
fn every_checkpoint_damaged_exits_8_naming_each_file_and_moves_nothing() {
    let job = TrainJob::new();
    let (code, err) = worker_train(&job, &job.out(), 4, 2, &[]);
    assert_eq!(code, 0, "{err}");
    let opt2 = job.checkpoint(2).join("optimizer-00000-of-00001.safetensors");
    truncate_to(&opt2, size(&opt2) - 1);
    let state4 = job.checkpoint(4).join("train_state.json");
    let text = std::fs::read_to_string(&state4).unwrap();
    // a digit of the step counter: still valid JSON of the same size, only the digest can tell
    let at = text.find("\"step\": 4").unwrap() + "\"step\": ".len();
    let mut b = text.into_bytes();
    b[at] = b'3';
    std::fs::write(&state4, b).unwrap();

    let (code, err) = worker_train(&job, &job.out(), 6, 2, &[]);
    assert_eq!(code, Exit::Resume.code(), "{err}");
    assert!(err.contains(&format!("none of the 2 checkpoint(s) in {} is valid", job.checkpoints().display())), "{err}");
    assert!(
        err.contains(&format!("{}: checkpoint {}: SHA-256", job.checkpoint(4).display(), state4.display())),
        "{err}"
    );
    assert!(
        err.contains(&format!(
            "{}: checkpoint {}: {} bytes, the manifest says",
            job.checkpoint(2).display(),
            opt2.display(),
            size(&opt2)
        )),
        "{err}"
    );
    assert!(err.contains("checkpoint.resume = \"none\""), "{err}");
    // Nothing was set aside or rotated away, and nothing was trained.
    assert!(job.checkpoint(2).is_dir() && job.checkpoint(4).is_dir(), "{err}");
    assert!(!set_aside(&job, 2).exists() && !set_aside(&job, 4).exists(), "{err}");
    assert_eq!(std::fs::read_to_string(job.checkpoints().join("latest")).unwrap().trim(), "step-00000004");
    assert_eq!(job.steps_done(), 4, "{err}");

    // An explicit path to a damaged checkpoint: exit 8 naming the file.
    let explicit = format!("checkpoint.resume={{ path = \"{}\" }}", job.checkpoint(4).display());
    let (code, err) = worker_train(&job, &job.out(), 6, 2, &[explicit]);
    assert_eq!(code, Exit::Resume.code(), "{err}");
    assert!(
        err.contains(&format!(
            "checkpoint.resume names {}, which is not a valid checkpoint",
            job.checkpoint(4).display()
        )),
        "{err}"
    );
    assert!(err.contains(&state4.display().to_string()), "{err}");
    assert_eq!(read_train_state(&job.checkpoint(2)).unwrap().step, 2, "the files themselves are untouched");
}
