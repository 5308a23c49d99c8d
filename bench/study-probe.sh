#!/usr/bin/env bash
# How fast the GPU study's runs go (configs/study-gpu.toml's model: dim 512,
# 8 layers, B = 8, 16-frame windows of 16×16 latents at 50 fps), to plan its
# device time: `worker train` for 300 steps of the baseline and of MCP at 1
# and 3 blocks per depth alone, then 4 and 8 MCP-3 runs at once on the one
# GPU (launch-bound small models share a card; NF_PROBE_PAR), and one rollout evaluation of 64
# held-out clips. Median step times from metrics.jsonl, wall times in
# summary.txt; packed into $OUT/r.tgz as it goes.
#
#   bench/pack-gpu.sh; OUT=DIR [NF_DEADLINE=S] bash bench/study-probe.sh
NF_SCRATCH_NAME=probe
# shellcheck source=bench/device-lib.sh
. "$(dirname "$0")/device-lib.sh"
gunzip -kf .gpu/dataset.gz && chmod +x .gpu/dataset
D=$S/data; STEPS=${NF_PROBE_STEPS:-300}
run synth 60 .gpu/dataset synth --out "$D/train" --clips 256 --seed 2026 --fps 12.5 --duration 6.4 \
  --height 16 --width 16 --channels 4 --objects 2
run synth-heldout 60 .gpu/dataset synth --out "$D/heldout" --clips 64 --seed 777 --fps 12.5 --duration 6.4 \
  --height 16 --width 16 --channels 4 --objects 2
# the embedded default without its [synth] section (the sets above are made by the dataset tool)
sed '/^\[synth\]/,/^\[optimizer\]/{/^\[optimizer\]/!d}' configs/tiny-cpu.toml > "$S/base.toml"
COMMON=(--config "$S/base.toml" --set job.device=\"cuda\" --set model.dim=512 --set model.heads=8
  --set model.layers=8 --set model.ffn_dim=2048 --set "model.mcp.fusion_layers=[1, 3, 5, 7]"
  --set parallel.batch_size=8 --set optimizer.lr=3e-4 --set optimizer.warmup_steps=200 --set data.frames=16
  --set data.streams=1 --set data.shuffle_buffer=256 --set metrics.port=0 --set job.log_every=100
  --set checkpoint.every=0 --set "data.urls=[\"$D/train\"]" --set job.steps="$STEPS")
declare -A ARM=([baseline]="--set model.mcp.depths=0 --set objective.mcp_loss_weights=[]"
  [nf1]="--set model.mcp.blocks_per_depth=1" [nf3]="--set model.mcp.blocks_per_depth=3")
med() { python3 -c 'import json,statistics,sys
r=[json.loads(l) for l in open(sys.argv[1]) if l.strip()]; r=[x for x in r if x.get("step",0)>20]
print("median step %.1f ms over %d steps" % (1e3*statistics.median(x["step_seconds"] for x in r), len(r)))' "$1"; }
for a in baseline nf1 nf3; do
  # shellcheck disable=SC2206
  extra=(${ARM[$a]})
  run "train-$a" 150 "$W" train "${COMMON[@]}" "${extra[@]}" --set "job.out_dir=\"$S/run-$a\""
  log "   $a: $(med "$S/run-$a/metrics.jsonl" 2>&1)"
done
# NF_PROBE_PAR: how many runs share the card at once, one round each (the
# study's NF_STUDY_JOBS is chosen from these: launch-bound runs fill each
# other's idle time until the card or the host's cores are busy)
for n in ${NF_PROBE_PAR:-4 8}; do
  [ "$(left)" -lt 30 ] && { log "skip $n at once"; break; }
  t0=$SECONDS
  for i in $(seq 1 "$n"); do
    timeout "$(left)" "$W" train "${COMMON[@]}" --set model.mcp.blocks_per_depth=3 --set job.seed="$i" \
      --set "job.out_dir=\"$S/par$n-$i\"" > "$S/par$n-$i.txt" 2>&1 &
  done
  wait
  log "== $n × nf3 at once: $((SECONDS - t0)) s wall for $n × $STEPS steps"
  for i in $(seq 1 "$n"); do log "   par$n-$i: $(med "$S/par$n-$i/metrics.jsonl" 2>&1)"; done
  save
done
ck=$(ls -d "$S"/run-nf3/checkpoints/step-* 2>/dev/null | tail -1)
if [ -n "$ck" ]; then
  run eval-nf3 240 "$W" rollout-eval "${COMMON[@]}" --set model.mcp.blocks_per_depth=3 --checkpoint "$ck" \
    --data "$D/heldout" --clips 64 --chunks 7 --steps 25 --batch 64 --json "$S/eval-nf3.json"
  tail -2 "$S/eval-nf3.txt" >> "$S/summary.txt"
fi
log "done"; save; cat "$S/summary.txt"
