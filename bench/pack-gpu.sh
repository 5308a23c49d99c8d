#!/usr/bin/env bash
# Strips and gzips the GPU build's binaries into .gpu/ (ignored by git; the
# device tool carries it with `carry: [".gpu"]`). NF_CUDA_TARGET_DIR: the
# CUDA build's target directory (default target-cuda, README "GPU build");
# NF_CPU_TARGET_DIR: the CPU build's (default target), for the dataset tool.
set -euo pipefail
cd "$(dirname "$0")/.."
# the CUDA toolkit's environment (README "GPU build"): without it the PTX
# check's cargo test fails in candle's build script ("NvccNotFound")
# shellcheck source=/dev/null
[ -f /opt/nf-cuda/env.sh ] && source /opt/nf-cuda/env.sh
T=${NF_CUDA_TARGET_DIR:-target-cuda}  # the CUDA build's target directory
mkdir -p .gpu
EXCLUDE=$(git rev-parse --git-path info/exclude)  # also right in a worktree, where .git is a file
mkdir -p "$(dirname "$EXCLUDE")"
grep -qx '/.gpu/' "$EXCLUDE" 2>/dev/null || echo /.gpu/ >> "$EXCLUDE"
# every kernel the host loads by name is in its PTX (a missing entry fails only
# on the GPU, "named symbol not found"): the CUDA build's host-only test, on the
# toolkit's stub libcuda (no driver here); NF_SKIP_PTX_CHECK=1 skips it
if [ "${NF_SKIP_PTX_CHECK:-0}" != 1 ]; then
  STUB=$(mktemp -d); ln -s "${CUDA_HOME:-/opt/nf-cuda/nvidia/cu13}/lib/libcuda.so" "$STUB/libcuda.so.1"
  LD_LIBRARY_PATH=$STUB:${CUDA_HOME:-/opt/nf-cuda/nvidia/cu13}/lib CARGO_TARGET_DIR=$T \
    cargo test --release --features cuda -p nf-model --lib every_kernel_the_host_loads_is_in_its_ptx -q
  rm -rf "$STUB"
fi
# the binaries embed the PTX of this working tree's kernels (model/build.rs's
# digest): a build of other kernel sources into the same target directory can
# leave older PTX behind that cargo takes for up to date
want=$(python3 bench/kernels_digest.py)
for b in worker coordinator; do
  if ! grep -aq "$want" "$T/release/$b"; then
    echo "pack-gpu: $T/release/$b was not built from these kernels ($want):" \
      "touch model/kernels/* and rebuild" >&2
    exit 3
  fi
done
strip -o .gpu/worker "$T/release/worker"
# the CUDA build's coordinator: `coordinator study` trains and evaluates in-process
# (CARGO_TARGET_DIR=target-cuda cargo build --release --features cuda -p nf-coordinator)
strip -o .gpu/coordinator "$T/release/coordinator"
strip -o .gpu/dataset "${NF_CPU_TARGET_DIR:-target}/debug/dataset"
gzip -f .gpu/worker .gpu/coordinator .gpu/dataset
ls -la .gpu
