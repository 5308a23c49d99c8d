#!/usr/bin/env bash
# One device call that adapts to the card it gets: the kernel and device
# checks (NF_CHECKS=1 of bench/torch-vs-ours.sh), then ours against the
# fastest PyTorch at the largest geometry that fits: the 30-layer wan5b
# (B = 4, recompute / checkpointing, flex attention) on a card with more
# than 100 GiB, else wan5b at 4 layers (B = 4, every PyTorch variant).
#
#   bench/pack-gpu.sh; OUT=DIR [NF_DEADLINE=S] bash bench/checks-and-bench.sh
set -u
mib=$(nvidia-smi --query-gpu=memory.total --format=csv,noheader,nounits | head -1)
if [ "${mib:-0}" -gt 102400 ]; then
  export NF_GEOMETRIES=wan5b30 NF_B30=4 NF_TORCH30_VARIANTS=${NF_TORCH30_VARIANTS:-flex:default}
else
  export NF_GEOMETRIES=wan5b4
fi
NF_CHECKS=1 exec bash "$(dirname "$0")/torch-vs-ours.sh"
