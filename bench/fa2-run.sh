#!/usr/bin/env bash
# One device call of the 2026-12-14 session (bench/gpu.sh's sections, with a
# deadline and partial results saved after each step): .gpu/worker is the
# build under test, .gpu/worker-old the previous build (the fallback when a
# kernel check fails). Carry .gpu (bench/pack-gpu.sh, then gzip the old
# worker as .gpu/worker-old.gz). The first call (05:44Z, raw results in
# bench/results/h100-fa2/) ran: check-kernels (new), bench small
# --compare-mcp --profile-ops, torch small, bench small with
# NF_POOL_RETAIN=0, bench wan5b 4L B=1, torch wan5b, check-kernels (old),
# attn_torch.py, bench small (old). The second call (2026-12-14 08:1xZ,
# raw in bench/results/h100-bias/) measures the fused bias add and the
# in-place world-1 optimizer, and the cuBLASLt Linear (bias in the GEMM's
# epilogue) against the same build with NF_LINEAR_LT=0: this version is
# its list.
set -u
R=$OUT; export OUT=/tmp/o; mkdir -p $OUT
SP=/opt/torch/.venv/lib/python3.12/site-packages
export LD_LIBRARY_PATH=$SP/nvidia/cu13/lib:$SP/nvidia/nccl/lib:/usr/local/cuda/lib64
export NCCL_NVLS_ENABLE=0
for b in worker worker-old coordinator; do gunzip -kf .gpu/$b.gz; chmod +x .gpu/$b; done
END=$((SECONDS + ${NF_DEADLINE:-200}))
save() { tar czf $R/r.tgz -C $OUT . ; }
run() { # name timeout cmd...
  local n=$1 t=$2; shift 2
  local l=$((END - SECONDS)); [ $l -lt 20 ] && { echo "skip $n" >> $OUT/summary.txt; return 1; }
  [ $t -gt $l ] && t=$l
  echo "== $n $(date -u +%T)" >> $OUT/summary.txt
  timeout $t "$@" > $OUT/$n.txt 2>&1; local rc=$?
  echo "rc=$rc" >> $OUT/$n.txt; echo "   rc=$rc ($SECONDS s)" >> $OUT/summary.txt; save; return $rc
}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader > $OUT/gpu.txt; date -u >> $OUT/gpu.txt
# NF_PART=3: the list for the call after 14:51Z (below). NF_PART=1: the checks and the core comparison only (a short call, less
# exposed to a machine taken back mid-call); NF_PART=2: the rest only, with
# NF_LINEAR_LT as the caller sets it (default 1, as in the code since the
# 14:5xZ call); unset: everything.
PART=${NF_PART:-all}
# check-kernels (timeout $1), then the multi-tensor optimizer kernels for the
# benches when their rows passed (bit-equal to the per-part launches; the
# last of them, the step writing bf16 parameters, printed)
check_multi() {
  run kernels-new "$1" .gpu/worker check-kernels; NEWOK=$?
  W=.gpu/worker
  grep -q 'AdamW multi-tensor writing BF16 parameters = AdamW, then the cast (BF16' $OUT/kernels-new.txt && ! grep -q 'multi-tensor.*| NO |' $OUT/kernels-new.txt && export NF_MULTI_TENSOR=1
  echo "check-kernels rc=$NEWOK, NF_MULTI_TENSOR=${NF_MULTI_TENSOR:-0}" >> $OUT/summary.txt
}
if [ $PART = 5 ]; then # part 4 for a short call (~250 s): ours and eager first, torch.compile last
  check_multi 60
  run bench-small 60 $W bench --preset small --profile-ops --json $OUT/bench-small.json
  run torch-small 60 python3 bench/torch_ref.py bench --preset small
  run bench-wan5b-b4 60 $W bench --preset wan5b --layers 4 --batch 4 --json $OUT/bench-wan5b-b4.json
  run torch-wan5b-b4 60 python3 bench/torch_ref.py bench --preset wan5b --layers 4 --batch 4
  NF_MULTI_TENSOR=0 run bench-small-each 60 $W bench --preset small --json $OUT/bench-small-each.json
  run bench-wan5b 60 $W bench --preset wan5b --layers 4 --batch 1 --profile-ops --json $OUT/bench-wan5b.json
  run torch-wan5b-b4-compile 150 python3 bench/torch_ref.py bench --preset wan5b --layers 4 --batch 4 --compile
  run torch-small-compile 150 python3 bench/torch_ref.py bench --preset small --compile
  echo "done" >> $OUT/summary.txt; save; cat $OUT/summary.txt; exit 0
fi
if [ $PART = 4 ]; then # the call after 18:07Z: the multi-tensor phase (its check fixed), the faster squared norm, the norm taken apart (~370 s)
  check_multi 60
  run bench-small 60 $W bench --preset small --profile-ops --json $OUT/bench-small.json
  NF_MULTI_TENSOR=0 run bench-small-each 60 $W bench --preset small --json $OUT/bench-small-each.json
  run torch-small 60 python3 bench/torch_ref.py bench --preset small
  run torch-small-compile 150 python3 bench/torch_ref.py bench --preset small --compile
  run bench-wan5b-b4 60 $W bench --preset wan5b --layers 4 --batch 4 --json $OUT/bench-wan5b-b4.json
  run torch-wan5b-b4 60 python3 bench/torch_ref.py bench --preset wan5b --layers 4 --batch 4
  run torch-wan5b-b4-compile 150 python3 bench/torch_ref.py bench --preset wan5b --layers 4 --batch 4 --compile
  run bench-wan5b 60 $W bench --preset wan5b --layers 4 --batch 1 --profile-ops --json $OUT/bench-wan5b.json
  NF_MULTI_TENSOR=0 run bench-wan5b-each 60 $W bench --preset wan5b --layers 4 --batch 1 --json $OUT/bench-wan5b-each.json
  run torch-wan5b 60 python3 bench/torch_ref.py bench --preset wan5b --layers 4 --batch 1
  run torch-wan5b-compile 150 python3 bench/torch_ref.py bench --preset wan5b --layers 4 --batch 1 --compile
  echo "done" >> $OUT/summary.txt; save; cat $OUT/summary.txt; exit 0
fi
if [ $PART = 3 ]; then # the call after 14:51Z: the multi-tensor optimizer phase, torch.compile at wan5b
  check_multi 150
  run bench-small 120 $W bench --preset small --compare-mcp --profile-ops --json $OUT/bench-small.json
  # A/B of the optimizer phase right after each: the per-part launches
  NF_MULTI_TENSOR=0 run bench-small-each 120 $W bench --preset small --json $OUT/bench-small-each.json
  run torch-small 100 python3 bench/torch_ref.py bench --preset small
  run torch-small-compile 150 python3 bench/torch_ref.py bench --preset small --compile
  run bench-wan5b 150 $W bench --preset wan5b --layers 4 --batch 1 --profile-ops --json $OUT/bench-wan5b.json
  NF_MULTI_TENSOR=0 run bench-wan5b-each 150 $W bench --preset wan5b --layers 4 --batch 1 --json $OUT/bench-wan5b-each.json
  run torch-wan5b 120 python3 bench/torch_ref.py bench --preset wan5b --layers 4 --batch 1
  run bench-wan5b-b4 150 $W bench --preset wan5b --layers 4 --batch 4 --json $OUT/bench-wan5b-b4.json
  run torch-wan5b-b4 150 python3 bench/torch_ref.py bench --preset wan5b --layers 4 --batch 4
  run torch-wan5b-compile 150 python3 bench/torch_ref.py bench --preset wan5b --layers 4 --batch 1 --compile
  run torch-wan5b-b4-compile 200 python3 bench/torch_ref.py bench --preset wan5b --layers 4 --batch 4 --compile
  run bench-small-bucket 120 $W bench --preset small --bucket-update --json $OUT/bench-small-bucket.json
  run bench-wan5b-b8-rc 150 $W bench --preset wan5b --layers 4 --batch 8 --recompute --json $OUT/bench-wan5b-b8-rc.json
  echo "done" >> $OUT/summary.txt; save; cat $OUT/summary.txt; exit 0
fi
if [ $PART != 2 ]; then
run kernels-new 150 .gpu/worker check-kernels; NEWOK=$?
# The benches run the new build even when a check row fails (the failure is
# reported with the figures); the old build's small bench is added then. A
# cuBLASLt Linear (opt-in, NF_LINEAR_LT=1) is on for them when its rows pass.
W=.gpu/worker
export NF_LINEAR_LT=0
grep -q 'Linear cuBLASLt bf16: db' $OUT/kernels-new.txt && ! grep -q 'Linear cuBLASLt.*| NO |' $OUT/kernels-new.txt && export NF_LINEAR_LT=1
echo "bench worker: $W (check-kernels rc=$NEWOK, NF_LINEAR_LT=$NF_LINEAR_LT)" >> $OUT/summary.txt
run bench-small 120 $W bench --preset small --compare-mcp --profile-ops --json $OUT/bench-small.json
run torch-small 100 python3 bench/torch_ref.py bench --preset small
run bench-wan5b 150 $W bench --preset wan5b --layers 4 --batch 1 --profile-ops --json $OUT/bench-wan5b.json
run torch-wan5b 120 python3 bench/torch_ref.py bench --preset wan5b --layers 4 --batch 1
if [ $NF_LINEAR_LT = 1 ]; then # the same build with candle's matmul + the fused bias add (A/B)
  NF_LINEAR_LT=0 run bench-small-nolt 120 $W bench --preset small --json $OUT/bench-small-nolt.json
  NF_LINEAR_LT=0 run bench-wan5b-nolt 150 $W bench --preset wan5b --layers 4 --batch 1 --json $OUT/bench-wan5b-nolt.json
fi
else
  W=.gpu/worker NEWOK=0; export NF_LINEAR_LT=${NF_LINEAR_LT:-1}
fi
if [ $PART != 1 ]; then
run bench-wan5b-b4 150 $W bench --preset wan5b --layers 4 --batch 4 --json $OUT/bench-wan5b-b4.json
run torch-wan5b-b4 150 python3 bench/torch_ref.py bench --preset wan5b --layers 4 --batch 4
rm -rf /tmp/nf-nccl
run nccl-tiny 120 .gpu/coordinator launch --workers 1 --config configs/tiny-cpu.toml --worker-bin $PWD/$W --rdzv-port 0 --metrics-port 0 \
    --set job.device=\"cuda\" --set parallel.backend=\"nccl\" --set job.steps=20 --set job.log_every=5 \
    --set job.out_dir=\"/tmp/nf-nccl/run\" --set 'data.urls=["/tmp/nf-nccl/data"]' --set metrics.port=0
run torch-small-compile 150 python3 bench/torch_ref.py bench --preset small --compile
run torch-wan5b-compile 150 python3 bench/torch_ref.py bench --preset wan5b --layers 4 --batch 1 --compile
run bench-wan5b-b8-rc 150 $W bench --preset wan5b --layers 4 --batch 8 --recompute --json $OUT/bench-wan5b-b8-rc.json
run bench-wan5b-b16-rc 150 $W bench --preset wan5b --layers 4 --batch 16 --recompute --json $OUT/bench-wan5b-b16-rc.json
fi
[ $NEWOK -ne 0 ] && run bench-small-old 120 .gpu/worker-old bench --preset small --json $OUT/bench-small-old.json
echo "done" >> $OUT/summary.txt; save
cat $OUT/summary.txt
