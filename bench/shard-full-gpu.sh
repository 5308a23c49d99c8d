#!/usr/bin/env bash
# shard = "full" on the GPU (issue 33): the tiny preset trained 20 steps on
# CUDA through `coordinator launch` (one worker, the NCCL backend at world 1,
# so the inline gatherer's all-gathers and reduce-scatters run through NCCL)
# with shard = "none" and "full"; bench/compare_runs.py then checks the two
# metrics.jsonl agree step by step (loss, gradient norm). Multi-GPU kinds are
# withheld, so world > 1 on NCCL has not run.
#
#   bench/pack-gpu.sh; device run (carry .gpu): OUT=DIR bash bench/shard-full-gpu.sh
set -u
R=${OUT:?set OUT}; mkdir -p "$R"; S=/tmp/nf-shard; rm -rf "$S"; mkdir -p "$S"
SP=${NF_TORCH_SITE_PACKAGES:-/opt/torch/.venv/lib/python3.12/site-packages}
export LD_LIBRARY_PATH=$SP/nvidia/cu13/lib:$SP/nvidia/nccl/lib:${NF_CUDA_LIB:-/usr/local/cuda/lib64}
for b in worker coordinator; do gunzip -kf .gpu/$b.gz && chmod +x .gpu/$b; done
for shard in none full; do
  timeout 120 .gpu/coordinator launch --world-size 1 --config configs/tiny-cpu.toml \
    --set job.device=\"cuda\" --set parallel.backend=\"nccl\" --set parallel.shard=\"$shard\" \
    --set objective.recompute=\"blocks\" --set job.steps=20 --set job.log_every=5 --set metrics.port=0 \
    --set checkpoint.every=0 --set "job.out_dir=\"$S/$shard\"" --set "data.urls=[\"$S/data\"]" \
    --set "synth.out=\"$S/data\"" > "$R/shard-$shard.txt" 2>&1
  echo "shard $shard: rc $?" | tee -a "$R/shard-summary.txt"
  tail -3 "$R/shard-$shard.txt" >> "$R/shard-summary.txt"
done
python3 bench/compare_runs.py "$S/none/metrics.jsonl" "$S/full/metrics.jsonl" | tee -a "$R/shard-summary.txt"
