#!/usr/bin/env bash
# Per-rank CPU memory of parallel.shard = none | optimizer | full, as
# docs/scaling.md ("Measured on the CPU") reports it: W worker processes over
# TCP train a widened tiny model (N = 119.8 M parameters, f32) for 3 steps;
# prints rank 0's RSS and peak RSS after each step (metrics.jsonl).
#
#   cargo build --bins && bash scripts/shard_rss.sh 2 full [OUT_ROOT]
set -euo pipefail
W=${1:?world size}
SHARD=${2:?none|optimizer|full}
ROOT=${3:-${TMPDIR:-/tmp}/nf-shard-rss}
cd "$(dirname "$0")/.."
BIN=${NF_BIN_DIR:-target/debug}
OUT="$ROOT/out-$SHARD-$W"
rm -rf "$OUT"
mkdir -p "$ROOT"
"$BIN/coordinator" launch --cpu --workers "$W" --worker-bin "$BIN/worker" --rdzv-port 0 --metrics-port 0 \
  --config configs/tiny-cpu.toml \
  --set job.out_dir="$OUT" --set data.urls="[\"$ROOT/data\"]" --set synth.out="\"$ROOT/data\"" \
  --set synth.clips=16 --set synth.writer.row_group_bytes=16384 \
  --set model.dim=768 --set model.ffn_dim=3072 --set model.heads=4 --set model.layers=8 \
  --set 'model.mcp.fusion_layers=[1,3,5,7]' \
  --set data.frames=4 --set data.streams="$W" --set parallel.batch_size=1 \
  --set objective.recompute='"blocks"' --set parallel.shard="\"$SHARD\"" \
  --set job.steps=3 --set job.log_every=1 --set checkpoint.every=0 --set checkpoint.save_final=false \
  --set metrics.port=0 --set metrics.peak_flops=1e9 --set parallel.collective_timeout_ms=600000 \
  >"$OUT.log" 2>&1 || { cat "$OUT.log"; exit 1; }
python3 - "$OUT/metrics.jsonl" "$W" "$SHARD" <<'PY'
import json, sys
for line in open(sys.argv[1]):
    r = json.loads(line)
    print(f"world {sys.argv[2]} shard {sys.argv[3]} step {r['step']}: rss {r['rss_bytes'] / 2**20:.0f} MiB, "
          f"peak {r['peak_rss_bytes'] / 2**20:.0f} MiB, {r['step_seconds']:.1f} s")
PY
