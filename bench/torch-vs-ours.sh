#!/usr/bin/env bash
# Ours against the fastest PyTorch in one device call, at one or more
# geometries: `worker bench` (the trainer's own step) and
# bench/torch_ref.py bench with every variant (SDPA / flex attention ×
# eager / torch.compile default / max-autotune-no-cudagraphs, one process,
# one JSON line each), under a deadline. Everything written to $OUT is
# packed into $OUT/r.tgz after each step (the device tool returns few files).
#
#   bench/pack-gpu.sh; OUT=DIR [NF_DEADLINE=S] NF_GEOMETRIES="small wan5b4 | wan5b30" bash bench/torch-vs-ours.sh
#
# NF_TORCH_VARIANTS (default all) picks PyTorch's variants at small and
# wan5b4, as torch_ref.py's --variants spells them (flex:default,sdpa:default).
# wan5b30 is the 30-layer model with activation recomputation (ours) and
# checkpointing (PyTorch) at NF_B30 samples (default 2), on an H200;
# NF_RC30=N recomputes / checkpoints only every N-th block of each stack
# (ours `--recompute-every N`, PyTorch `--checkpoint-every N`).
# NF_CHECKS=1 runs `worker check-kernels` and `worker check-device --dtype
# bf16` first (the kernels against their references on this card).
NF_MIN_STEP_S=20; NF_SCRATCH_NAME=tvo
# shellcheck source=bench/device-lib.sh
. "$(dirname "$0")/device-lib.sh"
if [ "${NF_CHECKS:-0}" = 1 ]; then
  run kernels 120 "$W" check-kernels; grep -E "NO \||passed|failed" "$S/kernels.txt" | head -20 >> "$S/summary.txt"
  run check-device 90 "$W" check-device --dtype bf16; tail -4 "$S/check-device.txt" >> "$S/summary.txt"
fi
# shellcheck disable=SC2206 # the geometries are words on purpose
G=(${NF_GEOMETRIES:-small wan5b4}); n=${#G[@]}; i=0
for g in "${G[@]}"; do
  case $g in
    small) OURS=(--preset small --batch 2); TORCH=(--preset small --batch 2 --variants "${NF_TORCH_VARIANTS:-all}") ;;
    wan5b4) OURS=(--preset wan5b --layers 4 --batch 4); TORCH=(--preset wan5b --layers 4 --batch 4 --variants "${NF_TORCH_VARIANTS:-all}") ;;
    wan5b30) B=${NF_B30:-2}; N=${NF_RC30:-1}
      OURS=(--preset wan5b --batch "$B" --recompute-every "$N" --warmup 2 --steps 5)
      TORCH=(--preset wan5b --layers 30 --batch "$B" --checkpoint-every "$N" --steps 5 --warmup 2 --phase-steps 2
        --variants "${NF_TORCH30_VARIANTS:-sdpa:default,flex:default}") ;;
    *) log "unknown geometry $g"; continue ;;
  esac
  run "ours-$g" 120 "$W" bench "${OURS[@]}" --json "$S/ours-$g.json"
  grep -E "^\| |MFU|pool" "$S/ours-$g.txt" >> "$S/summary.txt"
  i=$((i + 1)); share=$(( $(left) / (n - i + 1) - 10 ))
  run "torch-$g" $((share + 10)) "$PY" bench/torch_ref.py bench "${TORCH[@]}" --deadline-s "$share"
  grep -v "^\s*$" "$S/torch-$g.txt" | grep "^{" | python3 -c 'import json,sys
for l in sys.stdin:
    r=json.loads(l)
    if "median_step_s" in r: print("torch {attn} {compile} ckpt={checkpoint} {precision}: {ms:.1f} ms, peak alloc {pa:.1f} GiB".format(ms=1e3*r["median_step_s"], pa=r.get("peak_allocated_gib",0), **{k:r.get(k) for k in ("attn","compile","checkpoint","precision")}))
    else: print("torch:", l.strip()[:300])
    k = r.get("kernel_ms_by_class"); n = r.get("kernels_per_step")
    if k: print("  its profiled step, kernel ms by class:", ", ".join(f"{c} {ms:.1f}" for c, ms in k.items()), f"({n} kernels)")' >> "$S/summary.txt" 2>&1
done
log "done"; save; cat "$S/summary.txt"
