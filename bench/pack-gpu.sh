#!/usr/bin/env bash
# Strips and gzips the GPU build's binaries into .gpu/ (ignored by git; the
# device tool carries it with `carry: [".gpu"]`).
set -euo pipefail
cd "$(dirname "$0")/.."
mkdir -p .gpu
grep -qx '/.gpu/' .git/info/exclude 2>/dev/null || echo /.gpu/ >> .git/info/exclude
strip -o .gpu/worker target-cuda/release/worker
# the coordinator does no tensor work: the dev-profile build (dependencies optimised) serves
strip -o .gpu/coordinator target/debug/coordinator
strip -o .gpu/dataset target/debug/dataset
gzip -f .gpu/worker .gpu/coordinator .gpu/dataset
ls -la .gpu
