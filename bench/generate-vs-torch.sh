#!/usr/bin/env bash
# Generation on one GPU, ours against PyTorch, in one device call under a
# deadline: `worker bench-generate` (the rollout `worker generate` runs:
# standard and parallel mode, CFG off and on) and bench/torch_sample.py (a
# KV-cached standard-mode rollout, SDPA, eager and torch.compile) on the same
# shapes, then `worker check-device --dtype bf16` (cached rollouts on the
# device vs the CPU). Results are packed into $OUT/r.tgz after each step.
#
#   OUT=DIR [NF_DEADLINE=S] [NF_GEN="small wan5b30b1 wan5b30"] [NF_TORCH_GEN="small wan5b30"] [NF_TRAIN="4l 30l"] bash bench/generate-vs-torch.sh
#
# small: the small preset (12 layers); wan5b30: the 30-layer wan5b structure
# (3 MCP blocks per depth); wan5b30b1: the same with 1 block per depth (the
# paper's ablation). NF_TRAIN first runs training memory checks of issue 30:
# 4l = wan5b 4 layers B = 4 with and without recomputation, 30l = 30 layers
# B = 4 with it (an H200). NF_GRAPHS: ours with CUDA-graph replay `on`
# (default), `off`, or `on,off` (both, an A/B of the same rollouts).
NF_SUMMARY_LINES="^\| |×|MFU|GiB|error|Error"; NF_MIN_STEP_S=15; NF_SCRATCH_NAME=gen
# shellcheck source=bench/device-lib.sh
. "$(dirname "$0")/device-lib.sh"
args() { case $1 in
  small) A=(--preset small) ;;
  wan5b30) A=(--preset wan5b) ;;
  wan5b30b1) A=(--preset wan5b --mcp-blocks 1) ;;
  *) return 1 ;;
esac; }
# ours first (minutes), then the training memory checks, then PyTorch with what is left
for g in ${NF_GEN:-small wan5b30b1 wan5b30}; do
  args "$g" || { log "unknown geometry $g"; continue; }
  P=(); [ "$g" = small ] && P=(--profile-ops)
  run "ours-$g" 150 "$W" bench-generate "${A[@]}" "${P[@]}" --cuda-graphs "${NF_GRAPHS:-on}" --json "$S/ours-$g.json"
done
case " ${NF_TRAIN:-} " in *" 4l "*)
  run train-4l-b4 90 "$W" bench --preset wan5b --layers 4 --batch 4 --json "$S/train-4l-b4.json"
  run train-4l-b4-rc 90 "$W" bench --preset wan5b --layers 4 --batch 4 --recompute --json "$S/train-4l-b4-rc.json" ;;
esac
case " ${NF_TRAIN:-} " in *" 30l "*)
  run train-30l-b4-rc 150 "$W" bench --preset wan5b --batch 4 --recompute --warmup 2 --steps 5 --json "$S/train-30l-b4-rc.json" ;;
esac
# the fastest PyTorch sampler at these launch-bound shapes is CUDA-graphed (reduce-overhead); its
# whole-pass graph compiles in ~2 min at 12 layers, so the 30-layer model gets the per-block one
for g in ${NF_TORCH_GEN:-small}; do
  args "$g" || continue
  case $g in small) V=${NF_TORCH_VARIANTS:-none,reduce-overhead:block,reduce-overhead:pass} ;; *) V=${NF_TORCH30_VARIANTS:-reduce-overhead:block} ;; esac
  share=$(( $(left) - 45 ))
  run "torch-$g" $((share + 10)) "$PY" bench/torch_sample.py "${A[@]}" --actions --variants "$V" \
    --json "$S/torch-$g.json" --deadline-s "$share"
done
run check-device 90 "$W" check-device --dtype bf16
log "done"; save; cat "$S/summary.txt"
