#!/usr/bin/env bash
# The GPU convergence study (configs/study-gpu.toml, issue 34) in device
# calls: `coordinator study --prepare` (data sets and the pretrained
# backbone; kept in runs/study-gpu between calls on a warm machine, made
# again on a fresh one: bit for bit on the same kind of card with the
# deterministic flash backward, the default; the atomic
# one, kernels.atomic_dq = true, gave two calls two backbones), then
# NF_STUDY_JOBS processes at once
# on the one GPU (3, then one more while the last one added raised the arms'
# measured throughput by 7%, up to NF_STUDY_MAX_JOBS = 9), taking whole (fps, method, seed) arms from one queue —
# the methods of NF_STUDY_FIRST (default: the baseline and next-forcing-1,
# the paper's main comparison) at every frame rate before the others
# (next-forcing-3, the ablation), frame rates in NF_STUDY_FPS order, so the
# calls finish the comparison across frame rates first, one rate's arms
# before the next. Results already in bench/results/study-gpu/
# results.jsonl are skipped (the study resumes per evaluation); a call cut
# at its deadline keeps every evaluation it finished. $OUT gets results.jsonl,
# the summary and the logs, packed after each arm.
#
# An arm's checkpoints stay on the machine (an arm's state, ~455 MB, cannot
# come back through the device tool's 64 MiB): an arm finishes only within
# one lease, calls chained on the one warm machine (each call within its
# 30 s idle release of the last, 30 minutes held at most). A call on a
# fresh machine retrains every unfinished arm from step 0 (call [25]
# added one evaluation in 545 s). So give the study a session's whole
# device budget as one chain, the first call on a fresh machine, with
# NF_STUDY_MAX_JOBS=4 (five arms at once were too slow to finish one).
# At the deadline `timeout` sends SIGTERM: the arm in progress checkpoints
# at the step it reached and exits 6 (rc 6 below; SIGKILL 30 s later if it
# has not), so the next call of the chain resumes it there. An arm whose
# first evaluations came from a lost machine trains through them in the
# same 500-step segments, checkpointing at each, so a deadline never loses
# more than the steps since the last one (trained in one run to its first
# missing evaluation, such an arm would checkpoint only at that run's end).
#
#   bench/pack-study-gpu.sh (the kernels of the backbone's build); device run (carry .gpu-study):
#   OUT=DIR NF_DEADLINE=555 NF_STUDY_MAX_JOBS=4 bash bench/study-gpu.sh, chained on one warm machine
set -u
R=${OUT:?set OUT}
SP=${NF_TORCH_SITE_PACKAGES:-/opt/torch/.venv/lib/python3.12/site-packages}
export LD_LIBRARY_PATH=$SP/nvidia/cu13/lib:$SP/nvidia/nccl/lib:${NF_CUDA_LIB:-/usr/local/cuda/lib64}
# the evaluation's rollouts batch 64 clips (thousands of tokens a pass, not
# launch-bound) in a process that trained first (several streams): no CUDA graphs
export NF_NO_CUDA_GRAPHS=${NF_NO_CUDA_GRAPHS:-1}
# the study's build (bench/pack-study-gpu.sh: .gpu-study/), else .gpu/'s
if [ -z "${NF_COORDINATOR:-}" ]; then
  for d in .gpu-study .gpu; do
    [ -f "$d/coordinator.gz" ] && { gunzip -kf "$d/coordinator.gz" && chmod +x "$d/coordinator"; NF_COORDINATOR=$d/coordinator; break; }
  done
fi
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
timeout --preserve-status -k 30 $((END - SECONDS)) "$C" study --config "$CFG" --prepare > "$R/logs/prepare.txt" 2>&1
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
# The frame rates this card trains. The backbone's bits depend on the kind
# of card (an H100 pretrained other bits than the H200s' 5e667ef7…, which
# three H200s reproduced), and the arms of one frame rate must start from
# one backbone to be compared. H200s are scarce, so each kind takes its own
# rates: an H200 50 and 12 fps (their arms so far are from 5e667ef7…), an
# H100 25 fps (none begun), each rate's arms from its card's backbone; the
# summary pairs arms per backbone. NF_STUDY_FPS overrides (a CPU dry run
# gets every rate).
card=$(nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null | head -1)
case $card in
  *H200*) FPS_OF_CARD="50 12" ;;
  *H100*) FPS_OF_CARD="25" ;;
  *) FPS_OF_CARD="50 12 25" ;;
esac
export NF_STUDY_FPS=${NF_STUDY_FPS:-$FPS_OF_CARD}
echo "card: ${card:-none}; frame rates: $NF_STUDY_FPS" | tee -a "$R/summary.txt"
# every (fps, method, seed), in the order the calls should finish them
mapfile -t ARMS < <(python3 - "$CFG" <<'EOF'
import sys, tomllib
c = tomllib.load(open(sys.argv[1], "rb"))
env = __import__("os").environ
fps = [float(f) for f in env.get("NF_STUDY_FPS", "50 12 25").split()]
first = env.get("NF_STUDY_FIRST", "baseline next-forcing-1").split()
names = [m["name"] for m in c["method"]]
for group in ([n for n in names if n in first], [n for n in names if n not in first]):
    for f in [f for f in fps if f in c["fps"]]:
        for s in c["seeds"]:
            for m in group:
                print(f, m, s)
EOF
)
# one queue of arms for JOBS workers: a free worker takes the next arm, so
# the arms finish in ARMS order (whole arms first: a call cut at its deadline
# loses the unfinished arms' segments since their last evaluation)
echo 0 > "$DIR/queue.next"; rm -f "$DIR"/retire.* "$DIR"/rate.*
take() { ( flock 9; i=$(cat "$DIR/queue.next"); echo $((i + 1)) > "$DIR/queue.next"; echo "$i" ) 9> "$DIR/queue.lock"; }
worker() { # [id]: a worker with an id stops taking arms once $DIR/retire.ID exists
  local i
  while [ ! -f "$DIR/retire.${1:-x}" ] && i=$(take) && [ "$i" -lt "${#ARMS[@]}" ] && [ $((END - SECONDS)) -gt 20 ]; do
    read -r f m s <<< "${ARMS[$i]}"
    local t=$SECONDS
    timeout --preserve-status -k 30 $((END - SECONDS)) "$C" study --config "$CFG" --fps "$f" --method "$m" --seed "$s" \
      > "$R/logs/arm-$f-$m-$s.txt" 2>&1
    echo "arm fps $f $m seed $s: rc $? after $((SECONDS - t)) s" >> "$R/summary.txt"
    save
  done
}
# the card's free MiB (0 where nvidia-smi answers nothing: no worker is added,
# unless NF_STUDY_MIN_FREE_MIB=0, as in a CPU dry run)
free_mib() {
  nvidia-smi --query-gpu=memory.used,memory.total --format=csv,noheader,nounits 2>/dev/null |
    awk -F', *' 'NF == 2 {print $2 - $1; n = 1} END {if (!n) print 0}'
}
# each running arm's median step time over the next NF_STUDY_WINDOW s, into $1
window() {
  local since; since=$(date +%s)
  sleep "${NF_STUDY_WINDOW:-40}"
  python3 bench/study_rate.py medians "$DIR" "$since" > "$1"
}
PIDS=()
for _ in $(seq 1 "$JOBS"); do worker & PIDS+=($!); done
# ramp up: the study's runs are launch-bound (a few ms of kernels in a step
# of tens of ms), so more of them fill the card's idle time — up to a point
# that utilisation cannot show (nvidia-smi reads 99% busy with three arms of
# tiny kernels under MPS). So each added worker is judged by what it gave:
# the arms that ran before and after it each stepped B/A times slower, so N
# arms ran N/(N-1)/(B/A) times the work of N-1 (bench/study_rate.py). While
# that gain is at least NF_STUDY_MIN_GAIN (1.07), with room in memory and
# arms left, one more worker, up to MAX_JOBS; a worker that gave less
# retires after its arm (the rest keep the queue).
queued() { [ "$(cat "$DIR/queue.next")" -lt "${#ARMS[@]}" ]; }
settle() { # $1 s, or until the queue is empty
  local i; for ((i = 0; i < $1; i += 5)); do sleep 5; queued || return 1; done
}
if settle "${NF_STUDY_SETTLE:-45}"; then window "$DIR/rate.a"; fi
while [ "${#PIDS[@]}" -lt "$MAX_JOBS" ] && [ $((END - SECONDS)) -gt 150 ] && queued; do
  free=$(free_mib)
  if [ "$free" -le "${NF_STUDY_MIN_FREE_MIB:-16000}" ] && [ "${NF_STUDY_MIN_FREE_MIB:-16000}" -gt 0 ]; then
    echo "at $((SECONDS - t0)) s $free MiB free with ${#PIDS[@]} workers: no more" >> "$R/summary.txt"
    break
  fi
  worker "${#PIDS[@]}" & PIDS+=($!)
  n=${#PIDS[@]}
  settle "${NF_STUDY_SETTLE:-45}" || break
  # no arm ran in both windows (one finished, one started): one more window
  for _ in 1 2; do
    window "$DIR/rate.b"
    read -r g shared <<< "$(python3 bench/study_rate.py gain "$DIR/rate.a" "$DIR/rate.b" "$n")"
    [ "$shared" -eq 0 ] || break
  done
  echo "worker $n added at $((SECONDS - t0)) s: throughput x$g of $((n - 1)) workers (over $shared arms)" >> "$R/summary.txt"
  if [ "$shared" -eq 0 ] || awk -v g="$g" -v m="${NF_STUDY_MIN_GAIN:-1.07}" 'BEGIN {exit !(g < m)}'; then
    touch "$DIR/retire.$((n - 1))"
    echo "worker $n retires after its arm; $((n - 1)) workers from here" >> "$R/summary.txt"
    break
  fi
  mv "$DIR/rate.b" "$DIR/rate.a"
done
# the workers only (the nvidia-smi logger runs until killed)
wait "${PIDS[@]}"
kill "$SMI" 2>/dev/null
"$C" study --config "$CFG" --summarize > "$R/logs/summarize.txt" 2>&1
cp "$DIR/summary.md" "$R/" 2>/dev/null
save
cat "$R/summary.txt"
