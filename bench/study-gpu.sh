#!/usr/bin/env bash
# The GPU convergence study (configs/study-gpu.toml, issue 34) in device
# calls: `coordinator study --prepare` (data sets and the pretrained
# backbone; kept in runs/study-gpu between calls on a warm machine, made
# again on a fresh one: bit for bit on the same kind of card with the
# deterministic flash backward, the default since 2026-12-24; the atomic
# one, kernels.atomic_dq = true, gave two calls two backbones), then
# NF_STUDY_JOBS processes at once
# on the one GPU (3, then one more every 45 s while the card has idle time,
# up to NF_STUDY_MAX_JOBS = 9), taking whole (fps, method, seed) arms from one queue —
# frame rates in NF_STUDY_FPS order, so the first calls finish one rate's
# arms before the next. Results already in bench/results/study-gpu/
# results.jsonl are skipped (the study resumes per evaluation); a call cut
# at its deadline keeps every evaluation it finished. $OUT gets results.jsonl,
# the summary and the logs, packed after each arm.
#
#   bench/pack-gpu.sh; device run (carry .gpu): OUT=DIR NF_DEADLINE=540 bash bench/study-gpu.sh
set -u
R=${OUT:?set OUT}
SP=${NF_TORCH_SITE_PACKAGES:-/opt/torch/.venv/lib/python3.12/site-packages}
export LD_LIBRARY_PATH=$SP/nvidia/cu13/lib:$SP/nvidia/nccl/lib:${NF_CUDA_LIB:-/usr/local/cuda/lib64}
# the evaluation's rollouts batch 64 clips (thousands of tokens a pass, not
# launch-bound) in a process that trained first (several streams): no CUDA graphs
export NF_NO_CUDA_GRAPHS=${NF_NO_CUDA_GRAPHS:-1}
[ -n "${NF_COORDINATOR:-}" ] || { gunzip -kf .gpu/coordinator.gz && chmod +x .gpu/coordinator; }
C=${NF_COORDINATOR:-.gpu/coordinator}; CFG=${NF_STUDY_CONFIG:-configs/study-gpu.toml}
DIR=$(python3 -c 'import sys,tomllib; print(tomllib.load(open(sys.argv[1],"rb"))["out_dir"])' "$CFG")
END=$((SECONDS + ${NF_DEADLINE:-540}))
JOBS=${NF_STUDY_JOBS:-3}; MAX_JOBS=${NF_STUDY_MAX_JOBS:-9}
mkdir -p "$DIR" "$R/logs"
# MPS (NF_STUDY_MPS=1, the default): the arms' processes run their kernels
# on the card at once instead of taking turns by time slice; each arm alone
# (37.9 M parameters, B = 8) leaves most SMs idle. A control daemon of this
# call's own, checked with one client context before any arm; without it
# (no binary, no start, no context) the arms time-slice as before. Quit
# before the call ends (the daemon outlives its parent otherwise).
MPS=off
mps_quit() { echo quit | nvidia-cuda-mps-control > /dev/null 2>&1; }
if [ "${NF_STUDY_MPS:-1}" = 1 ] && command -v nvidia-cuda-mps-control > /dev/null; then
  export CUDA_MPS_PIPE_DIRECTORY=/tmp/nf-mps/pipe CUDA_MPS_LOG_DIRECTORY=/tmp/nf-mps/log
  mkdir -p "$CUDA_MPS_PIPE_DIRECTORY" "$CUDA_MPS_LOG_DIRECTORY"
  mps_quit; sleep 1
  if nvidia-cuda-mps-control -d && timeout 60 python3 -c '
import ctypes, sys
c = ctypes.CDLL("libcuda.so.1"); d = ctypes.c_int(); x = ctypes.c_void_p()
sys.exit(c.cuInit(0) or c.cuDeviceGet(ctypes.byref(d), 0) or c.cuDevicePrimaryCtxRetain(ctypes.byref(x), d))'; then
    MPS=on; trap mps_quit EXIT
  else
    mps_quit; unset CUDA_MPS_PIPE_DIRECTORY CUDA_MPS_LOG_DIRECTORY
  fi
fi
KEEP=bench/results/study-gpu/results.jsonl
# results recorded by earlier calls (the study skips those evaluations)
touch "$DIR/results.jsonl"
if [ -f "$KEEP" ]; then sort -u "$KEEP" "$DIR/results.jsonl" > "$DIR/r.tmp" && mv "$DIR/r.tmp" "$DIR/results.jsonl"; fi
save() { cp "$DIR/results.jsonl" "$R/" 2>/dev/null; tar czf "$R/logs.tgz" -C "$R" logs 2>/dev/null; }
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$R/summary.txt"
echo "MPS: $MPS" | tee -a "$R/summary.txt"
# the card's load while the arms share it (to choose NF_STUDY_JOBS): every 10 s
nvidia-smi --query-gpu=timestamp,utilization.gpu,memory.used --format=csv,noheader -l 10 > "$R/logs/gpu.csv" 2>&1 &
SMI=$!
t0=$SECONDS
timeout $((END - SECONDS)) "$C" study --config "$CFG" --prepare > "$R/logs/prepare.txt" 2>&1
rc=$?
echo "prepare: rc $rc after $((SECONDS - t0)) s" | tee -a "$R/summary.txt"
tail -3 "$R/logs/prepare.txt" >> "$R/summary.txt"
if [ "$rc" -ne 0 ]; then
  # no arm without the sets and the backbone (each would try to pretrain it again);
  # a pretraining cut at the deadline resumes from its last checkpoint in the next call
  kill "$SMI" 2>/dev/null; save; cat "$R/summary.txt"; exit "$rc"
fi
# the backbone every arm of this call starts from (a fresh machine makes it
# again; its hash shows whether calls on other cards started from the same bits)
sha256sum "$DIR"/pretrain/backbone.safetensors >> "$R/summary.txt" 2>&1
# every (fps, method, seed), in the order the calls should finish them
mapfile -t ARMS < <(python3 - "$CFG" <<'EOF'
import sys, tomllib
c = tomllib.load(open(sys.argv[1], "rb"))
fps = [float(f) for f in __import__("os").environ.get("NF_STUDY_FPS", "50 12 25").split()]
for f in fps:
    for s in c["seeds"]:
        for m in c["method"]:
            print(f, m["name"], s)
EOF
)
# one queue of arms for JOBS workers: a free worker takes the next arm, so
# the arms finish in ARMS order (whole arms first: a call cut at its deadline
# loses the unfinished arms' segments since their last evaluation)
echo 0 > "$DIR/queue.next"
take() { ( flock 9; i=$(cat "$DIR/queue.next"); echo $((i + 1)) > "$DIR/queue.next"; echo "$i" ) 9> "$DIR/queue.lock"; }
worker() {
  local i
  while i=$(take) && [ "$i" -lt "${#ARMS[@]}" ] && [ $((END - SECONDS)) -gt 20 ]; do
    read -r f m s <<< "${ARMS[$i]}"
    local t=$SECONDS
    timeout $((END - SECONDS)) "$C" study --config "$CFG" --fps "$f" --method "$m" --seed "$s" \
      > "$R/logs/arm-$f-$m-$s.txt" 2>&1
    echo "arm fps $f $m seed $s: rc $? after $((SECONDS - t)) s" >> "$R/summary.txt"
    save
  done
}
# the card's mean utilisation (%) over 5 one-second samples and its free MiB
# ("100 0" where nvidia-smi answers nothing: no worker is added)
load() {
  for _ in 1 2 3 4 5; do
    nvidia-smi --query-gpu=utilization.gpu,memory.used,memory.total --format=csv,noheader,nounits 2>/dev/null; sleep 1
  done | awk -F', *' 'NF == 3 {u += $1; f = $3 - $2; n++} END {if (n) printf "%d %d\n", u / n, f; else print "100 0"}'
}
PIDS=()
for _ in $(seq 1 "$JOBS"); do worker & PIDS+=($!); done
# ramp up: the study's runs are launch-bound (a few ms of kernels in a step
# of tens of ms), so more of them fill the card's idle time; while it is
# under NF_STUDY_BUSY % busy with room in memory and arms left in the
# queue, one more worker every 45 s, up to MAX_JOBS
queued() { [ "$(cat "$DIR/queue.next")" -lt "${#ARMS[@]}" ]; }
while [ "${#PIDS[@]}" -lt "$MAX_JOBS" ] && [ $((END - SECONDS)) -gt 120 ] && queued; do
  for _ in 1 2 3 4 5 6 7 8 9; do sleep 5; queued || break 2; done
  read -r util free <<< "$(load)"
  if [ "$util" -lt "${NF_STUDY_BUSY:-85}" ] && [ "$free" -gt 16000 ]; then
    worker & PIDS+=($!)
    echo "worker ${#PIDS[@]} added at $((SECONDS - t0)) s: the card was ${util}% busy, $free MiB free" >> "$R/summary.txt"
  else
    echo "at $((SECONDS - t0)) s the card is ${util}% busy, $free MiB free, with ${#PIDS[@]} workers: no more" >> "$R/summary.txt"
    break
  fi
done
# the workers only (the nvidia-smi logger runs until killed)
wait "${PIDS[@]}"
kill "$SMI" 2>/dev/null
"$C" study --config "$CFG" --summarize > "$R/logs/summarize.txt" 2>&1
cp "$DIR/summary.md" "$R/" 2>/dev/null
save
cat "$R/summary.txt"
