# shellcheck shell=bash disable=SC2034 # W, PY: for the scripts that source this
# Sourced by the device-call scripts (bench/torch-vs-ours.sh,
# bench/generate-vs-torch.sh): the CUDA libraries of the machine's PyTorch,
# the unpacked worker, a deadline, and `run NAME TIMEOUT CMD...`, which runs
# one step under the smaller of its timeout and what the deadline leaves,
# logs it to summary.txt (with the lines matching $NF_SUMMARY_LINES, if set)
# and packs the scratch directory into $OUT/r.tgz after each step.
#
#   NF_SCRATCH_NAME=gen . bench/device-lib.sh
set -u
R=${OUT:?set OUT}; mkdir -p "$R"  # save() packs into it: a missing one lost a call's results
S=${NF_BENCH_SCRATCH:-/tmp/nf-bench}/${NF_SCRATCH_NAME:?set NF_SCRATCH_NAME}; rm -rf "$S"; mkdir -p "$S"
SP=${NF_TORCH_SITE_PACKAGES:-/opt/torch/.venv/lib/python3.12/site-packages}
export LD_LIBRARY_PATH=$SP/nvidia/cu13/lib:$SP/nvidia/nccl/lib:${NF_CUDA_LIB:-/usr/local/cuda/lib64}
gunzip -kf .gpu/worker.gz && chmod +x .gpu/worker
W=.gpu/worker; PY=${PYTHON:-python3}
END=$((SECONDS + ${NF_DEADLINE:-540}))
save() { tar czf "$R/r.tgz" -C "$S" . ; }
log() { echo "$*" >> "$S/summary.txt"; }
left() { echo $((END - SECONDS)); }
run() { # name timeout cmd...
  local n=$1 t=$2; shift 2
  local l; l=$(left); [ "$l" -lt "${NF_MIN_STEP_S:-15}" ] && { log "skip $n"; return 1; }
  [ "$t" -gt "$l" ] && t=$l
  log "== $n $(date -u +%T) (timeout $t s)"
  timeout -k 10 "$t" "$@" > "$S/$n.txt" 2>&1; local rc=$?
  log "   rc=$rc ($SECONDS s)"
  [ -n "${NF_SUMMARY_LINES:-}" ] && grep -E "$NF_SUMMARY_LINES" "$S/$n.txt" | head -30 >> "$S/summary.txt"
  save; return $rc
}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader > "$S/gpu.txt"; date -u >> "$S/gpu.txt"
