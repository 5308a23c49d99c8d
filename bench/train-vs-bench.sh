#!/usr/bin/env bash
# The trainer's own GPU step beside `worker bench` at the same shapes, in
# one device call: `worker check-kernels` (the device generator's rows
# included), then per geometry `worker bench` at M = 1..4 (JSON) and
# `worker train` on synthetic Parquet data of that geometry (M drawn in
# 1..4 as training draws it; window fixed at the bench's 64), its
# metrics.jsonl kept. bench/train_vs_bench.py makes the table from $OUT.
#
#   bench/pack-gpu.sh; OUT=DIR [NF_DEADLINE=S] [NF_GEOMETRIES="small wan5b4"] bash bench/train-vs-bench.sh
#
# Environment as bench/run-device-benchmarks.sh (NF_TORCH_SITE_PACKAGES,
# NF_CUDA_LIB, NF_BENCH_SCRATCH).
set -u
FINAL=${OUT:?set OUT to the directory that receives the results}
S=${NF_BENCH_SCRATCH:-/tmp/nf-bench}; mkdir -p "$S"
SP=${NF_TORCH_SITE_PACKAGES:-/opt/torch/.venv/lib/python3.12/site-packages}
export LD_LIBRARY_PATH=$SP/nvidia/cu13/lib:$SP/nvidia/nccl/lib:${NF_CUDA_LIB:-/usr/local/cuda/lib64}
gunzip -kf .gpu/worker.gz && chmod +x .gpu/worker
W=.gpu/worker
END=$((SECONDS + ${NF_DEADLINE:-400}))
log() { echo "$*" | tee -a "$FINAL/summary.txt"; }
run() { # name timeout cmd...: skipped when the deadline is near, cut at it
  local n=$1 t=$2; shift 2
  local l=$((END - SECONDS)); [ "$l" -lt 15 ] && { log "skip $n"; return 1; }
  [ "$t" -gt "$l" ] && t=$l
  log "== $n $(date -u +%T)"
  timeout "$t" "$@" > "$FINAL/$n.txt" 2>&1; local rc=$?
  log "   rc=$rc ($SECONDS s)"; return $rc
}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader > "$FINAL/gpu.txt"; date -u >> "$FINAL/gpu.txt"
run kernels 90 "$W" check-kernels
grep -i "philox\|NO |" "$FINAL/kernels.txt" | tee -a "$FINAL/summary.txt"

# geometry: name, bench flags, train overrides (model and data of the same shapes)
COMMON=(--set job.device=\"cuda\" --set metrics.port=0 --set checkpoint.every=0 --set checkpoint.save_final=false
  --set job.log_every=10 --set objective.window_min=64 --set objective.window_max=64 --set data.frames=8
  --set synth.height=24 --set synth.width=20 --set synth.channels=48 --set synth.actions=true
  --set synth.actions_per_frame=16 --set synth.action_dim=30 --set synth.clips=64)
for g in ${NF_GEOMETRIES:-small wan5b4}; do
  case $g in
    small) BF=(--preset small --batch 2); TS=60
      TF=(--set model.preset=\"small\" --set parallel.batch_size=2 --set synth.text_len=64 --set synth.text_dim=1024) ;;
    wan5b4) BF=(--preset wan5b --layers 4 --batch 4); TS=30
      TF=(--set model.preset=\"wan5b\" --set model.layers=4 --set "model.mcp.fusion_layers=[3]" --set parallel.batch_size=4
        --set synth.text_len=512 --set synth.text_dim=4096) ;;
    *) log "unknown geometry $g"; continue ;;
  esac
  for m in 2 1 3 4; do
    run "bench-$g-m$m" 90 "$W" bench "${BF[@]}" --chunk-size $m --json "$FINAL/bench-$g-m$m.json"
    tail -3 "$FINAL/bench-$g-m$m.txt" >> "$FINAL/summary.txt"
  done
  rm -rf "$S/train-$g"
  run "train-$g" 240 "$W" train --config configs/tiny-cpu.toml "${COMMON[@]}" "${TF[@]}" --set job.steps=$TS \
    --set "job.out_dir=\"$S/train-$g/run\"" --set "data.urls=[\"$S/train-$g/data\"]" --set "synth.out=\"$S/train-$g/data\""
  cp "$S/train-$g/run/metrics.jsonl" "$FINAL/metrics-$g.jsonl" 2>/dev/null
  tail -4 "$FINAL/train-$g.txt" >> "$FINAL/summary.txt"
done
python3 bench/train_vs_bench.py "$FINAL" | tee -a "$FINAL/summary.txt"
log "done"
