#!/usr/bin/env bash
# The GPU study's build: this checkout's code with the flash kernels of the
# commit the study's backbone was pretrained with (NF_STUDY_KERNELS, default
# 2c3450c: backbone 5e667ef7… on an H200, three times). The kernel commits
# since then sum the forward's row statistics in another order, so they
# pretrain other bits, and a fresh machine would start the study's
# unfinished arms from a fourth backbone: the arms of one frame rate would
# then compare across backbones. Builds into target-cuda (README "GPU
# build"), packs with bench/pack-gpu.sh and keeps the coordinator alone in
# .gpu-study/ (the study's one binary, ~20 MB), so one device call can carry
# it beside the current build in .gpu/, which is left as it was; the
# working tree's kernels are restored on exit (target-cuda then holds the
# pinned build: rebuild before packing the current one again).
#
#   bash bench/pack-study-gpu.sh; then device runs of bench/study-gpu.sh (carry .gpu-study)
set -euo pipefail
cd "$(dirname "$0")/.."
PIN=${NF_STUDY_KERNELS:-2c3450c}
if ! git diff --quiet HEAD -- model/kernels; then
  echo "pack-study-gpu: model/kernels has uncommitted changes; commit or stash them first" >&2
  exit 2
fi
git rev-parse --verify --quiet "$PIN^{commit}" > /dev/null || { echo "pack-study-gpu: no commit $PIN" >&2; exit 2; }
KEEP=$(mktemp -d)
[ -d .gpu ] && mv .gpu "$KEEP/"
trap 'git checkout HEAD -- model/kernels; rm -rf .gpu; [ -d "$KEEP/.gpu" ] && mv "$KEEP/.gpu" .gpu; rmdir "$KEEP" 2>/dev/null' EXIT
git checkout "$PIN" -- model/kernels
# shellcheck source=/dev/null
[ -f /opt/nf-cuda/env.sh ] && source /opt/nf-cuda/env.sh
CARGO_TARGET_DIR=${NF_CUDA_TARGET_DIR:-target-cuda} cargo build --release --features cuda -p nf-worker -p nf-coordinator
# the PTX check compares this checkout's host code with its own kernels: the
# pinned ones lack the entries the host loads only under opt-in switches
# (kernels.flash_k32), which the study never turns on
NF_SKIP_PTX_CHECK=1 bash bench/pack-gpu.sh
rm -rf .gpu-study && mkdir .gpu-study && mv .gpu/coordinator.gz .gpu-study/
echo "pack-study-gpu: .gpu-study/coordinator.gz is $(git rev-parse --short HEAD) with the kernels of $PIN"
