#!/bin/bash
# Next Forcing training on Slurm: one task per GPU ("srun-native"), a
# `coordinator serve` on the first node of the allocation, preemption turned
# into checkpoint + requeue.
#
#   sbatch deploy/slurm/train.sbatch                       # defaults below
#   NF_CONFIG=configs/run.toml sbatch --nodes=4 deploy/slurm/train.sbatch
#
# How the pieces meet:
# - `scontrol show hostnames $SLURM_JOB_NODELIST` expands the hostlist; its
#   first host runs the coordinator, and every task gets
#   NF_RDZV_ENDPOINT=<first host>:$NF_RDZV_PORT and the job's NF_JOB_TOKEN.
#   (Without NF_RDZV_ENDPOINT a worker derives the same endpoint from
#   SLURM_JOB_NODELIST; its rank, world size and local rank come from
#   SLURM_PROCID, SLURM_NTASKS and SLURM_LOCALID — worker/src/env.rs.)
# - Each task is one `worker train` on GPU $SLURM_LOCALID, serving /metrics
#   on $NF_METRICS_PORT + local rank; the coordinator serves job metrics on
#   $NF_COORD_METRICS_PORT and writes $NF_OUT_DIR/prometheus-targets.json.
#   With NF_PROM_TARGETS_DIR set (the targets/ directory of
#   deploy/prometheus/prometheus.yml), both are published there for file_sd
#   and removed when the job ends.
# - Preemption / time limit: Slurm sends SIGTERM to this batch shell 120 s
#   before the end (--signal=B:SIGTERM@120). The trap forwards it to the
#   worker step (srun passes it to every task): the workers agree at the
#   next step boundary, write a checkpoint and exit 6. The script then
#   requeues the job (`scontrol requeue`); the requeued run has the same job
#   id, hence the same NF_OUT_DIR, and resumes from its `latest` checkpoint
#   (checkpoint.resume = "latest", the default). The workers are signalled
#   directly: a `serve` coordinator does not own their processes and cannot
#   signal them; it is stopped after they have exited.
# - Any other failure ends the job with the workers' exit code (see
#   nf_worker::exit::Exit: 4 and 7 are retryable, so they are requeued too
#   while NF_MAX_REQUEUES allows).
#
#SBATCH --job-name=nf-train
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=8
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=12
#SBATCH --time=24:00:00
#SBATCH --signal=B:SIGTERM@120
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output=nf-train-%j.out

set -uo pipefail

# --- settings (environment overrides) --------------------------------------
NF_CONFIG=${NF_CONFIG:-configs/tiny-cpu.toml}
NF_BIN_DIR=${NF_BIN_DIR:-$PWD/target/release}
# on a filesystem every node sees; stable across requeues (same job id)
NF_OUT_DIR=${NF_OUT_DIR:-$PWD/runs/${SLURM_JOB_NAME:-nf-train}-${SLURM_JOB_ID:-0}}
NF_RDZV_PORT=${NF_RDZV_PORT:-29400}
# the address the coordinator binds (all interfaces: the workers are on other nodes)
NF_RDZV_HOST=${NF_RDZV_HOST:-0.0.0.0}
NF_METRICS_PORT=${NF_METRICS_PORT:-9400}
NF_COORD_METRICS_PORT=${NF_COORD_METRICS_PORT:-9399}
NF_PROM_TARGETS_DIR=${NF_PROM_TARGETS_DIR:-}
NF_MAX_REQUEUES=${NF_MAX_REQUEUES:-10}
# extra `--set k=v` overrides for every worker, space separated
NF_SET=${NF_SET:-}

EXIT_PREEMPTED=6 # nf_worker::exit::Exit::Preempted: checkpoint written

# --- hostlist -> coordinator address -----------------------------------------
mapfile -t nodes < <(scontrol show hostnames "$SLURM_JOB_NODELIST")
head_node=${nodes[0]}
export NF_RDZV_ENDPOINT="$head_node:$NF_RDZV_PORT"
# A fresh token per allocation; requeued runs get a new one (and a new coordinator).
NF_JOB_TOKEN=$(od -An -N24 -tx1 /dev/urandom | tr -d ' \n')
export NF_JOB_TOKEN
export NCCL_DEBUG=${NCCL_DEBUG:-WARN}
export RUST_LOG=${RUST_LOG:-info}

sets=(--set "job.out_dir=$NF_OUT_DIR" --set "metrics.port=$NF_METRICS_PORT" --set "metrics.bind=${NF_METRICS_BIND:-0.0.0.0}")
for kv in $NF_SET; do
  sets+=(--set "$kv")
done

mkdir -p "$NF_OUT_DIR/logs"
echo "nf-train: job ${SLURM_JOB_ID:-?} (restart ${SLURM_RESTART_COUNT:-0}), ${SLURM_NTASKS} tasks on ${#nodes[@]} nodes;" \
  "coordinator on $NF_RDZV_ENDPOINT; outputs in $NF_OUT_DIR"

# --- Prometheus file_sd -------------------------------------------------------
publish_targets() {
  [ -n "$NF_PROM_TARGETS_DIR" ] || return 0
  mkdir -p "$NF_PROM_TARGETS_DIR"
  # the metrics' `job` label: job.name of the config (NF_JOB_NAME if NF_SET overrides it)
  local name=${NF_JOB_NAME:-}
  [ -n "$name" ] || name=$(sed -n 's/^name *= *"\(.*\)".*/\1/p' "$NF_CONFIG" | head -n1)
  printf '[{"targets": ["%s:%s"], "labels": {"job": "%s", "role": "coordinator"}}]\n' \
    "$head_node" "$NF_COORD_METRICS_PORT" "${name:-nf-train}" >"$NF_PROM_TARGETS_DIR/nf-$SLURM_JOB_ID-coordinator.json"
  ln -sfn "$NF_OUT_DIR/prometheus-targets.json" "$NF_PROM_TARGETS_DIR/nf-$SLURM_JOB_ID-workers.json"
}
unpublish_targets() {
  [ -n "$NF_PROM_TARGETS_DIR" ] || return 0
  rm -f "$NF_PROM_TARGETS_DIR/nf-$SLURM_JOB_ID-coordinator.json" "$NF_PROM_TARGETS_DIR/nf-$SLURM_JOB_ID-workers.json"
}

# --- coordinator (first node, no GPU) -----------------------------------------
srun --overlap --nodes=1 --ntasks=1 --nodelist="$head_node" --gpus=0 --kill-on-bad-exit=0 \
  "$NF_BIN_DIR/coordinator" serve --world-size "$SLURM_NTASKS" \
  --rdzv-host "$NF_RDZV_HOST" --rdzv-port "$NF_RDZV_PORT" --metrics-port "$NF_COORD_METRICS_PORT" \
  --config "$NF_CONFIG" "${sets[@]}" >>"$NF_OUT_DIR/logs/coordinator.log" 2>&1 &
coord_pid=$!
publish_targets
trap 'unpublish_targets' EXIT

# --- workers: one task per GPU --------------------------------------------------
preempted=0
# shellcheck disable=SC2317,SC2329  # invoked by the trap (SC2329: shellcheck 0.11)
on_sigterm() {
  preempted=1
  echo "nf-train: SIGTERM (preemption or time limit): workers checkpoint and exit $EXIT_PREEMPTED"
  # srun forwards SIGTERM to every task of the step
  [ -n "${workers_pid:-}" ] && kill -TERM "$workers_pid" 2>/dev/null
}
trap on_sigterm TERM

srun --kill-on-bad-exit=1 --gpus-per-task=1 --gpu-bind=single:1 \
  --output="$NF_OUT_DIR/logs/rank-%t.log" \
  "$NF_BIN_DIR/worker" train --config "$NF_CONFIG" "${sets[@]}" &
workers_pid=$!

# `wait` returns early when a trapped signal arrives: wait again until the step ends
status=0
while :; do
  wait "$workers_pid"
  status=$?
  kill -0 "$workers_pid" 2>/dev/null || break
done

# the workers are done: stop the coordinator (it has nothing left to supervise)
kill -TERM "$coord_pid" 2>/dev/null
wait "$coord_pid" 2>/dev/null

requeue() {
  if [ "${SLURM_RESTART_COUNT:-0}" -ge "$NF_MAX_REQUEUES" ]; then
    echo "nf-train: $1, but NF_MAX_REQUEUES=$NF_MAX_REQUEUES requeues are used up" >&2
    exit "$status"
  fi
  echo "nf-train: $1: requeueing job $SLURM_JOB_ID"
  unpublish_targets
  scontrol requeue "$SLURM_JOB_ID"
  exit 0
}

case "$status" in
  0) echo "nf-train: finished" ;;
  "$EXIT_PREEMPTED") requeue "workers checkpointed after SIGTERM (exit $status)" ;;
  4 | 7) requeue "a peer failed or the coordinator was lost (exit $status)" ;;
  *)
    if [ "$preempted" = 1 ]; then
      requeue "preempted, workers exited $status"
    fi
    echo "nf-train: workers failed with exit code $status (see $NF_OUT_DIR/logs)" >&2
    ;;
esac
exit "$status"
