//! `coordinator study`, the real binary, killed in the middle of an arm
//! whose first evaluations were recorded by another machine (whose
//! checkpoints are gone, as a device call's are): the arm trains through the
//! recorded steps in the same segments as a fresh arm, checkpointing at each,
//! so the next call resumes from the last one instead of step 0.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const STEPS: u64 = 48;
const EVERY: u64 = 4;

fn study_toml(dir: &Path) -> String {
    let base = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/tiny-cpu.toml");
    format!(
        r#"base = "{base}"
set = ["job.log_every=1000", "parallel.batch_size=2", "data.frames=8", "data.streams=1", "data.shuffle_buffer=8"]
fps = [50.0]
seeds = [0]
steps = {STEPS}
eval_every = {EVERY}
out_dir = "{out}"
heldout_seed = 6

[synth]
clips = 8
duration_s = 1.6
channels = 4
height = 8
width = 8
objects = 2
seed = 5

[rollout]
clips = 2
context_chunks = 1
chunks = 2
chunk_size = 2
steps = 2
batch = 2

[[method]]
name = "baseline"
set = ["model.mcp.depths=0", "objective.mcp_loss_weights=[]"]
"#,
        base = base.display(),
        out = dir.join("study").display(),
    )
}

/// An evaluation line as another machine recorded it (no backbone: this
/// study has no `[pretrain]`).
fn recorded(step: u64) -> String {
    serde_json::json!({
        "fps": 50.0, "method": "baseline", "seed": 0, "step": step, "val_loss": 0.5,
        "rollout_mse": 0.25, "mse_per_chunk": [0.25, 0.25], "abnormal_ratio": null,
        "gt_abnormal_ratio": null, "train_seconds": 1.0
    })
    .to_string()
}

fn steps_of(metrics: &Path) -> Vec<u64> {
    std::fs::read_to_string(metrics)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok()?["step"].as_u64())
        .collect()
}

/// A study directory with its config and data sets made (as study-gpu.sh's
/// `--prepare`, so a signal lands in training), its one arm, and the command
/// that runs that arm.
struct Study {
    _tmp: tempfile::TempDir,
    cfg: std::path::PathBuf,
    out: std::path::PathBuf,
    arm: std::path::PathBuf,
}

impl Study {
    /// `recorded`: the evaluation steps another machine already recorded.
    fn prepared(recorded_steps: &[u64]) -> Self {
        let tmp = tempfile::tempdir().unwrap();
        let cfg = tmp.path().join("study.toml");
        std::fs::write(&cfg, study_toml(tmp.path())).unwrap();
        let out = tmp.path().join("study");
        std::fs::create_dir_all(&out).unwrap();
        let lines: String = recorded_steps.iter().map(|&s| recorded(s) + "\n").collect();
        std::fs::write(out.join("results.jsonl"), lines).unwrap();
        let arm = out.join("fps50").join("baseline").join("seed0");
        let s = Study { _tmp: tmp, cfg, out, arm };
        let prep = s.arm_cmd().arg("--prepare").output().unwrap();
        assert!(prep.status.success(), "--prepare: {}", String::from_utf8_lossy(&prep.stderr));
        s
    }

    fn arm_cmd(&self) -> Command {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_coordinator"));
        cmd.args(["study", "--config"]).arg(&self.cfg).args(["--fps", "50", "--method", "baseline", "--seed", "0"]);
        cmd
    }

    /// The evaluation steps in results.jsonl, sorted.
    fn evaluated(&self) -> Vec<u64> {
        let text = std::fs::read_to_string(self.out.join("results.jsonl")).unwrap();
        let mut steps: Vec<u64> = text
            .lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["step"].as_u64().unwrap())
            .collect();
        steps.sort();
        steps
    }
}

#[test]
fn an_arm_killed_after_its_recorded_evaluations_resumes_from_a_checkpoint() {
    // every evaluation but the last came from a machine that is gone
    let recorded_steps: Vec<u64> = (1..STEPS / EVERY).map(|i| i * EVERY).collect();
    let s = Study::prepared(&recorded_steps);
    let (arm, study) = (&s.arm, || s.arm_cmd());
    let checkpoints = arm.join("checkpoints");
    // the cut: killed once the checkpoint of the second recorded step is written
    let mut child = study().stdout(Stdio::null()).stderr(Stdio::piped()).spawn().unwrap();
    let t0 = Instant::now();
    let cut = loop {
        let at = nf_worker::checkpoint::latest_step(&checkpoints);
        assert!(at != Some(STEPS), "the arm's first checkpoint was its last (step {STEPS}): none at a recorded step");
        if at.is_some_and(|s| s >= 2 * EVERY) {
            child.kill().unwrap();
            break at.unwrap();
        }
        if let Some(status) = child.try_wait().unwrap() {
            let err = std::io::read_to_string(child.stderr.take().unwrap()).unwrap();
            panic!("the arm ended ({status}) with no checkpoint at a recorded step (latest: {at:?}): {err}");
        }
        assert!(t0.elapsed() < Duration::from_secs(300), "no checkpoint after 300 s");
        std::thread::sleep(Duration::from_millis(2));
    };
    child.wait().unwrap();
    let before = steps_of(&arm.join("metrics.jsonl"));
    assert!(before.last().is_some_and(|&s| s < STEPS), "killed before the arm's end: {before:?}");
    // the next call resumes from the cut's last checkpoint, not from step 0
    let again = study().output().unwrap();
    assert!(again.status.success(), "resume: {}", String::from_utf8_lossy(&again.stderr));
    let after = steps_of(&arm.join("metrics.jsonl"));
    let resumed = &after[before.len()..];
    assert!(
        resumed.first().is_some_and(|&s| s > cut),
        "the resumed run started at {:?}; the cut's checkpoint was at step {cut}: {after:?}",
        resumed.first()
    );
    assert_eq!(resumed.last(), Some(&STEPS), "{after:?}");
    // and only the missing evaluation was made
    let want: Vec<u64> = (1..=STEPS / EVERY).map(|i| i * EVERY).collect();
    assert_eq!(s.evaluated(), want);
}

/// SIGTERM (what `timeout` sends at a device call's deadline): the arm in
/// progress checkpoints at the step it reached, the study exits 6, and the
/// next call resumes at that step — nothing trained since the last
/// evaluation is lost.
#[test]
fn a_study_told_to_stop_checkpoints_where_it_is_and_resumes_there() {
    let s = Study::prepared(&[]);
    let (arm, study) = (&s.arm, || s.arm_cmd());
    let mut child = study().stdout(Stdio::null()).stderr(Stdio::piped()).spawn().unwrap();
    let t0 = Instant::now();
    // once it has trained past its first evaluation
    while steps_of(&arm.join("metrics.jsonl")).last().is_none_or(|&s| s <= EVERY + 1) {
        assert!(child.try_wait().unwrap().is_none(), "the arm ended before the signal");
        assert!(t0.elapsed() < Duration::from_secs(300), "no step after 300 s");
        std::thread::sleep(Duration::from_millis(2));
    }
    // SAFETY: kill(2) on the child's pid, which has not been waited for
    assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGTERM) }, 0);
    let status = child.wait().unwrap();
    let err = std::io::read_to_string(child.stderr.take().unwrap()).unwrap();
    assert_eq!(status.code(), Some(6), "preempted: {err}");
    assert!(err.contains("preempted at step"), "{err}");
    let before = steps_of(&arm.join("metrics.jsonl"));
    let stopped = *before.last().unwrap();
    assert!(stopped < STEPS, "stopped before the arm's end: {before:?}");
    let at = nf_worker::checkpoint::latest_step(&arm.join("checkpoints"));
    assert_eq!(at, Some(stopped), "the checkpoint is where it stopped: {before:?}");
    // the next call resumes at the step after it, and makes every evaluation once
    let again = study().output().unwrap();
    assert!(again.status.success(), "resume: {}", String::from_utf8_lossy(&again.stderr));
    let after = steps_of(&arm.join("metrics.jsonl"));
    assert_eq!(after.get(before.len()), Some(&(stopped + 1)), "{after:?}");
    let want: Vec<u64> = (1..=STEPS / EVERY).map(|i| i * EVERY).collect();
    assert_eq!(s.evaluated(), want);
    // each record times the steps its own run trained: the segment the stop
    // cut, only the steps after it (none where it stopped on the evaluation's step)
    let cut = want.iter().copied().find(|&e| e >= stopped).unwrap();
    let text = std::fs::read_to_string(s.out.join("results.jsonl")).unwrap();
    for line in text.lines() {
        let r: serde_json::Value = serde_json::from_str(line).unwrap();
        let step = r["step"].as_u64().unwrap();
        let trained = r["trained_steps"].as_u64();
        let want = if step == cut { cut - stopped } else { EVERY };
        assert_eq!(trained, Some(want), "step {step} (stopped at {stopped}): {line}");
    }
}
