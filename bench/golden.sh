#!/usr/bin/env bash
# Recomputes model/tests/golden/torch_ref_losses.json: the losses that the
# independent PyTorch implementation (bench/torch_ref.py) gives for the
# reference cases of nf_model::explicit::reference_case. Needs python3 with
# torch and safetensors (PYTHON=... to choose the interpreter).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
tmp=$(mktemp -d)
# the workspace's feature set (as scripts/test.sh builds it), so nothing is rebuilt for other features
cargo build -q --workspace --features nf-dataset/aws --bins --examples
T=${CARGO_TARGET_DIR:-target}/debug
"$T/worker" train --config configs/tiny-cpu.toml --print-config > "$tmp/cfg.toml"
echo "[" > model/tests/golden/torch_ref_losses.json
first=1
for m in 1 2 4; do for h in no yes; do
  flag=""; [ "$h" = yes ] && flag="--history"
  "$T/examples/explicit_batch" "$tmp/case" $flag --chunk-size $m > /dev/null
  out=$("$PY" bench/torch_ref.py eval --config "$tmp/cfg.toml" --weights "$tmp/case/model.safetensors" --batch "$tmp/case/batch.safetensors" | tr -d '\n ')
  [ $first = 1 ] || echo "," >> model/tests/golden/torch_ref_losses.json
  first=0
  echo "{\"chunk_size\":$m,\"history\":$([ $h = yes ] && echo true || echo false),\"losses\":$out}" >> model/tests/golden/torch_ref_losses.json
done; done
echo "]" >> model/tests/golden/torch_ref_losses.json
rm -rf "$tmp"
echo "wrote model/tests/golden/torch_ref_losses.json"
