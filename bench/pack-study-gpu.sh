#!/usr/bin/env bash
# The GPU study's build: this checkout's code with the flash kernels of the
# commit the study's backbone was pretrained with (NF_STUDY_KERNELS, default
# 2c3450c: backbone 5e667ef7… on an H200, three times). The kernel commits
# since then sum the forward's row statistics in another order, so they
# pretrain other bits, and a fresh machine would start the study's
# unfinished arms from a fourth backbone: the arms of one frame rate would
# then compare across backbones. Builds into target-cuda (README "GPU
# build") and packs .gpu/ (bench/pack-gpu.sh); the working tree's kernels
# are restored on exit, so rebuild before timing the current kernels.
#
#   bash bench/pack-study-gpu.sh; then device runs of bench/study-gpu.sh (carry .gpu)
set -euo pipefail
cd "$(dirname "$0")/.."
PIN=${NF_STUDY_KERNELS:-2c3450c}
if ! git diff --quiet HEAD -- model/kernels; then
  echo "pack-study-gpu: model/kernels has uncommitted changes; commit or stash them first" >&2
  exit 2
fi
git rev-parse --verify --quiet "$PIN^{commit}" > /dev/null || { echo "pack-study-gpu: no commit $PIN" >&2; exit 2; }
trap 'git checkout HEAD -- model/kernels' EXIT
git checkout "$PIN" -- model/kernels
# shellcheck source=/dev/null
[ -f /opt/nf-cuda/env.sh ] && source /opt/nf-cuda/env.sh
CARGO_TARGET_DIR=${NF_CUDA_TARGET_DIR:-target-cuda} cargo build --release --features cuda -p nf-worker -p nf-coordinator
# the PTX check compares this checkout's host code with its own kernels: the
# pinned ones lack the entries the host loads only under opt-in switches
# (kernels.flash_k32), which the study never turns on
NF_SKIP_PTX_CHECK=1 bash bench/pack-gpu.sh
echo "pack-study-gpu: .gpu/ holds $(git rev-parse --short HEAD) with the kernels of $PIN"
