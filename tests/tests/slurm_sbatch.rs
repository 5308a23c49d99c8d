//! `deploy/slurm/train.sbatch` run for real on this host, with stand-ins for
//! the two Slurm commands it calls: `srun` runs a step's tasks here (one
//! process per task with `SLURM_PROCID`/`SLURM_LOCALID`, `%t` in `--output`,
//! SIGTERM forwarded to every task, the highest exit code), `scontrol show
//! hostnames` expands to 127.0.0.1 and `scontrol requeue` is recorded.
//! Everything else is real: the script starts `coordinator serve`, two
//! `worker train` ranks join it through `NF_RDZV_ENDPOINT` + `NF_JOB_TOKEN`
//! and the Slurm variables, the file_sd targets are published; then a
//! SIGTERM to the batch shell (what `--signal=B:SIGTERM@120` sends) must
//! end in a checkpoint, exit 6 from the workers, `scontrol requeue <job id>`
//! and the targets unpublished. About 20 s on 2 cores.

mod common;

use std::os::unix::fs::PermissionsExt;
use std::path::Path;
use std::process::Command;
use std::time::Duration;

use common::*;

const T: Duration = Duration::from_secs(240);

const SRUN: &str = r#"#!/bin/bash
# test stand-in for srun: runs the step's tasks on this host
tasks=${SLURM_NTASKS:-1}; out=""
while [ $# -gt 0 ]; do
  case "$1" in
    --ntasks=*) tasks=${1#--ntasks=} ;;
    --output=*) out=${1#--output=} ;;
    --*) ;;
    *) break ;;
  esac
  shift
done
pids=()
for ((t = 0; t < tasks; t++)); do
  if [ -n "$out" ]; then
    SLURM_PROCID=$t SLURM_LOCALID=$t SLURM_NODEID=0 "$@" >>"${out//%t/$t}" 2>&1 &
  else
    SLURM_PROCID=$t SLURM_LOCALID=$t SLURM_NODEID=0 "$@" &
  fi
  pids+=($!)
done
trap 'echo "srun: forwarding SIGTERM" >&2; kill -TERM "${pids[@]}" 2>/dev/null' TERM
rc=0
for p in "${pids[@]}"; do
  while :; do
    wait "$p"; s=$?
    kill -0 "$p" 2>/dev/null || break
  done
  [ "$s" -gt "$rc" ] && rc=$s
done
exit "$rc"
"#;

const SCONTROL: &str = r#"#!/bin/bash
# test stand-in for scontrol
case "$1 $2" in
  "show hostnames") echo 127.0.0.1 ;;
  "requeue "*) echo "requeue $2" >>"$NF_SHIM_LOG" ;;
  *) echo "scontrol stand-in: unexpected $*" >&2; exit 1 ;;
esac
"#;

/// The script's output and the logs of the coordinator and both ranks.
fn dump_all(job: &Proc, logs: &Path) -> String {
    let read = |f: &str| std::fs::read_to_string(logs.join(f)).unwrap_or_default();
    format!(
        "{}\n--- coordinator.log ---\n{}\n--- rank-0.log ---\n{}\n--- rank-1.log ---\n{}",
        job.dump(),
        read("coordinator.log"),
        read("rank-0.log"),
        read("rank-1.log")
    )
}

fn write_exe(p: &Path, text: &str) {
    std::fs::write(p, text).unwrap();
    std::fs::set_permissions(p, std::fs::Permissions::from_mode(0o755)).unwrap();
}

/// Waits for the listening lines of the coordinator and both ranks in
/// their logs under `logs`; `Err` if one found its port taken, once the
/// script has been stopped.
fn wait_listening(job: &mut Proc, logs: &Path) -> Result<(), InUse> {
    let all = || {
        ["coordinator.log", "rank-0.log", "rank-1.log"]
            .map(|f| std::fs::read_to_string(logs.join(f)).unwrap_or_default())
            .join("\n")
    };
    for prefix in ["coordinator: rendezvous", "coordinator: metrics", "rank 0: metrics", "rank 1: metrics"] {
        if let Err(e) = job.listening_in(prefix, T, all) {
            job.signal(libc::SIGTERM);
            job.wait_exit(T);
            return Err(e);
        }
    }
    Ok(())
}

#[test]
fn sigterm_checkpoints_and_requeues() {
    // The script derives the rendezvous endpoint and the coordinator's
    // file_sd target from its ports, and the workers' targets are
    // `NF_METRICS_PORT + local rank`: all are known before anything starts,
    // so they are reserved here (the rendezvous, the coordinator's metrics,
    // then the workers'), and the job started again on others if one is taken.
    let ((dir, mut job), ports) = retry_in_use(4, |ports| {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let shims = d.join("bin");
        std::fs::create_dir_all(&shims).unwrap();
        write_exe(&shims.join("srun"), SRUN);
        write_exe(&shims.join("scontrol"), SCONTROL);
        let bin_dir = bin("worker").parent().unwrap().to_path_buf();
        assert!(bin("coordinator").is_file());
        let nf_set = [
            format!("data.urls=[\"{}\"]", d.join("data").display()),
            format!("synth.out={:?}", d.join("data").display().to_string()),
            "job.steps=200".into(),
            "checkpoint.every=100".into(),
            "synth.height=8".into(),
            "synth.width=8".into(),
            "metrics.bind=127.0.0.1".into(),
        ]
        .join(" ");
        let path = format!("{}:{}", shims.display(), std::env::var("PATH").unwrap_or_default());
        let mut cmd = Command::new("bash");
        cmd.arg(repo("deploy/slurm/train.sbatch"))
            .current_dir(d)
            .env("PATH", path)
            .env("SLURM_JOB_ID", "4242")
            .env("SLURM_JOB_NAME", "nf-sbatch-test")
            .env("SLURM_JOB_NODELIST", "node[01]")
            .env("SLURM_NTASKS", "2")
            .env("SLURM_NTASKS_PER_NODE", "2")
            .env("SLURM_RESTART_COUNT", "0")
            .env("NF_CONFIG", tiny_config())
            .env("NF_BIN_DIR", &bin_dir)
            .env("NF_OUT_DIR", d.join("out"))
            .env("NF_RDZV_HOST", "127.0.0.1")
            .env("NF_RDZV_PORT", ports.port(0).to_string())
            .env("NF_METRICS_PORT", ports.port(2).to_string())
            .env("NF_METRICS_BIND", "127.0.0.1")
            .env("NF_COORD_METRICS_PORT", ports.port(1).to_string())
            .env("NF_PROM_TARGETS_DIR", d.join("targets"))
            .env("NF_JOB_NAME", "tiny-cpu")
            .env("NF_SET", nf_set)
            .env("NF_SHIM_LOG", d.join("scontrol.log"));
        let shown = format!("{cmd:?}");
        let mut job = Proc::spawn(&mut cmd, &shown);
        wait_listening(&mut job, &d.join("out/logs"))?;
        Ok((dir, job))
    });
    let d = dir.path();
    let (wport, cport) = (ports.port(2), ports.port(1));
    let (out_dir, targets, log) = (d.join("out"), d.join("targets"), d.join("scontrol.log"));
    let logs = out_dir.join("logs");
    let dump = |job: &Proc| dump_all(job, &logs);

    // both ranks train, and Prometheus' file_sd sees the job
    for rank in 0..2u16 {
        let addr = format!("127.0.0.1:{}", wport + rank);
        wait_for(
            &format!("rank {rank} to train 2 steps"),
            T,
            || dump(&job),
            || {
                http_get(&addr, "/metrics").is_ok_and(|(_, t)| {
                    t.lines().any(|l| {
                        l.strip_prefix("nf_train_steps_total ")
                            .and_then(|v| v.trim().parse::<f64>().ok())
                            .is_some_and(|s| s >= 2.0)
                    })
                })
            },
        );
    }
    let coord_target = std::fs::read_to_string(targets.join("nf-4242-coordinator.json")).unwrap();
    assert!(
        coord_target.contains(&format!("127.0.0.1:{cport}")) && coord_target.contains("\"job\": \"tiny-cpu\""),
        "{coord_target}"
    );
    let workers: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(targets.join("nf-4242-workers.json")).unwrap()).unwrap();
    assert_eq!(workers.as_array().map(Vec::len), Some(2), "{workers}");

    // preemption: SIGTERM to the batch shell
    job.signal(libc::SIGTERM);
    let code = job.wait_exit(T);
    assert_eq!(code, 0, "the script should requeue and exit 0\n{}", dump(&job));
    let stdout = job.stdout();
    assert!(stdout.contains("requeueing job 4242"), "{}", dump(&job));
    assert_eq!(std::fs::read_to_string(&log).unwrap_or_default().trim(), "requeue 4242", "{}", dump(&job));
    let ckpts: Vec<_> = std::fs::read_dir(out_dir.join("checkpoints"))
        .map(|r| r.flatten().map(|e| e.file_name()).collect())
        .unwrap_or_default();
    assert!(
        ckpts.iter().any(|n| n.to_string_lossy().starts_with("step-")),
        "no checkpoint written on SIGTERM: {ckpts:?}\n{}",
        dump(&job)
    );
    for rank in 0..2 {
        let l = std::fs::read_to_string(logs.join(format!("rank-{rank}.log"))).unwrap_or_default();
        assert!(l.contains("preempted"), "rank {rank} did not stop as preempted\n{}", dump(&job));
    }
    assert!(
        !targets.join("nf-4242-coordinator.json").exists() && !targets.join("nf-4242-workers.json").exists(),
        "targets not unpublished"
    );
}
