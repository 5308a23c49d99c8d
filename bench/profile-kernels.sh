#!/usr/bin/env bash
# Where the GPU time of one denoising pass and of one training step goes,
# kernel by kernel (issues 30 and 31: the standard-mode rollout and the
# trainer's step are bound by their kernels now, not by the host): Nsight
# Compute's duration of every kernel (`gpu__time_duration.sum`, clocks and
# caches as the run leaves them), summed per kernel name.
#
# - gen: a standard-mode rollout of the small preset (1 chunk, N = 5,
#   CFG off), host-launched so that ncu sees each kernel (a replayed graph
#   runs the same kernels);
# - train: `worker bench --preset small` (1 warm-up step, 1 timed step);
#   train5b: the same at wan5b's width, 4 layers, B = 4 (issue 30's GPU-bound step);
# - device: `worker check-device --dtype bf16` (the cached rollouts against
#   the CPU's, replayed CUDA graphs against host launches);
# - check: `worker check-kernels` (its cached-attention rows and any failure
#   into the summary); splits: the small rollout with graphs, split-KV off
#   (NF_FLASH_SPLITS=1) and by shape (NF_FLASH_SPLITS=auto, the default).
#
# Each profile's raw page (one CSV row per kernel, in launch order: name,
# grid, block, duration) goes to $OUT/r.tgz as it is made, with its table
# (`bench/summarize_ncu.py FILE --per N`: per kernel name, milliseconds per
# pass or step, calls, mean, share).
#
# - grid: the wan5b 4-layer bench with candle's element-wise launches capped
#   (the default) and stock (NF_ELEMENTWISE_GRID=stock), no profiler;
#   atomic: the same bench with the atomic flash dQ (NF_ATOMIC_DQ=1); mt2:
#   with the flash kernels' 128-query tiles (NF_FLASH_MT2=1, both forwards
#   at Dh 128) beside the default; layouts: the tiny (study-sized batch),
#   small and wan5b 4-layer benches with candle's strided-launch layouts
#   cached (the default) and uploaded per launch (NF_LAYOUT_PARAMS=upload);
#   mt2 runs check-kernels with its switch first; wgmma: check-kernels with
#   the wgmma flash kernels (NF_FLASH_WGMMA=1; its own section: the forward
#   and deterministic backward against the composite and the mma.sync
#   kernels, and timed), then the wan5b 4-layer bench with it beside the
#   default, only if every row passed; k32: the same for the forward and
#   dQ kernels at Dh 128 with 32-key tiles (NF_FLASH_K32=1).
#
#   bench/pack-gpu.sh; OUT=DIR [NF_DEADLINE=S] [NF_NCU="device check splits gen train train5b grid atomic mt2 wgmma k32 flash stalls layouts"] bash bench/profile-kernels.sh
NF_SCRATCH_NAME=ncu; NF_MIN_STEP_S=30
# shellcheck source=bench/device-lib.sh
. "$(dirname "$0")/device-lib.sh"
NCU=${NF_NCU_BIN:-$(command -v ncu || ls /opt/nvidia/nsight-compute/*/ncu 2>/dev/null | tail -1)}
[ -x "$NCU" ] || { log "no ncu"; save; cat "$S/summary.txt"; exit 1; }
REP=/tmp/nf-ncu-rep; mkdir -p "$REP"  # the reports themselves stay on the machine
PROF=("$NCU" --cache-control none --clock-control none --metrics gpu__time_duration.sum -f)
export_raw() { # name per [summarize_ncu.py args...]
  local n=$1 per=$2; shift 2
  "$NCU" --import "$REP/$n.ncu-rep" --csv --page raw > "$S/$n-raw.csv" 2> "$S/$n-import.txt"
  python3 bench/summarize_ncu.py "$S/$n-raw.csv" --per "$per" "$@" > "$S/$n-table.txt" 2>&1
  head -40 "$S/$n-table.txt" >> "$S/summary.txt"; save
}
# A kernel switch ($2=1) checked first (every row of check-kernels, its own
# section's among them: their labels contain $3), then the wan5b 4-layer
# bench with it beside the default, only where every row passed. $1: the
# step's name.
switch_step() {
  local v
  run "check-kernels-$1" 150 env "$2=1" "$W" check-kernels
  { grep -E "$1|${3%: }|\| NO \||stopped" "$S/check-kernels-$1.txt"
    echo "$(grep -cE "\| yes \|" "$S/check-kernels-$1.txt") rows pass"; } | sed "s/^/$1 check: /" >> "$S/summary.txt"
  if grep -qE "\| NO \||stopped" "$S/check-kernels-$1.txt" || ! grep -q "$3" "$S/check-kernels-$1.txt"; then
    log "$1: a check failed or did not run; no bench"
    return
  fi
  for v in off on; do
    if [ "$v" = on ]; then export "$2=1"; else unset "$2"; fi
    run "$1-$v" 120 "$W" bench --preset wan5b --layers 4 --batch 4 --warmup 3 --steps 10 \
      --json "$S/$1-$v.json" && grep -E "^\| wan5b" "$S/$1-$v.txt" | sed "s/^/$1 $v: /" >> "$S/summary.txt"
  done
  unset "$2"
}
for what in ${NF_NCU:-gen train}; do
  case $what in
    # cached rollouts on the device against the CPU's, replayed graphs against host launches
    device) run check-device 90 "$W" check-device --dtype bf16; tail -4 "$S/check-device.txt" >> "$S/summary.txt" ;;
    # the fused kernels against the composite ops (the cached-attention rows: split-KV)
    check) run check-kernels 120 "$W" check-kernels; grep -E "cached|\| NO \||stopped" "$S/check-kernels.txt" >> "$S/summary.txt" ;;
    # the rollout with the forward's keys unsplit (NF_FLASH_SPLITS=1) and split by shape, graphs on
    # (NF_SPLITS_ORDER: call [15] ran "1 auto"; the default now runs the other order)
    splits) for n in ${NF_SPLITS_ORDER:-auto 1}; do
      export NF_FLASH_SPLITS=$n
      run "gen-splits-$n" 90 "$W" bench-generate --preset small --modes standard,parallel --cfg off \
        --json "$S/gen-splits-$n.json" && grep -E "^\| small" "$S/gen-splits-$n.txt" >> "$S/summary.txt"
    done; unset NF_FLASH_SPLITS ;;
    # 1 chunk of 5 Euler steps, twice (warm-up and timed): 2 prefills, 10 denoising
    # passes, 2 commits, ~5 800 kernels (at 25 steps the 22 305 kernels took ncu 282 s
    # on an H200 and the deadline cut the export)
    gen) run ncu-gen 150 "${PROF[@]}" -o "$REP/gen" "$W" bench-generate --preset small --modes standard \
      --cfg off --cuda-graphs off --chunks 1 --steps 5 --repeats 1 && export_raw gen 10 ;;
    # the timed step alone (the set-up's self-checks and the warm-up step's one-off casts left out)
    train) run ncu-train 240 "${PROF[@]}" -o "$REP/train" "$W" bench --preset small --warmup 1 --steps 1 &&
      export_raw train 1 --last-step nf_adamw_multi_w ;;
    # the GPU-bound training step of issue 30's targets (wan5b width, 4 layers, B = 4)
    train5b) run ncu-train5b 240 "${PROF[@]}" -o "$REP/train5b" "$W" bench --preset wan5b --layers 4 --batch 4 \
      --warmup 1 --steps 1 && export_raw train5b 1 --last-step nf_adamw_multi_w ;;
    # candle's element-wise launches capped at 4 blocks an SM (vendored candle, the
    # default) against the stock grid (NF_ELEMENTWISE_GRID=stock), the timed bench of
    # issue 30's GPU-bound step, capped first
    grid) for g in capped stock; do
      if [ "$g" = stock ]; then export NF_ELEMENTWISE_GRID=stock; else unset NF_ELEMENTWISE_GRID; fi
      run "grid-$g" 120 "$W" bench --preset wan5b --layers 4 --batch 4 --warmup 3 --steps 10 \
        --json "$S/grid-$g.json" && grep -E "^\| wan5b" "$S/grid-$g.txt" | sed "s/^/$g: /" >> "$S/summary.txt"
    done; unset NF_ELEMENTWISE_GRID ;;
    # the same bench with the atomic flash dQ (NF_ATOMIC_DQ=1; the deterministic
    # query-tile dQ is the default): what the default's equal bits cost a step
    atomic) NF_ATOMIC_DQ=1 run grid-atomic 120 "$W" bench --preset wan5b --layers 4 --batch 4 --warmup 3 \
      --steps 10 --json "$S/grid-atomic.json" && grep -E "^\| wan5b" "$S/grid-atomic.txt" | sed "s/^/atomic dQ: /" >> "$S/summary.txt" ;;
    # the same bench with the flash kernels' 128-query tiles (two 16-row tiles a
    # warp, NF_FLASH_MT2=1), the 32-key forward at Dh 128 (the default) and the
    # 64-key one (NF_FLASH_MT2_FWD_KEYS=64), beside the 64-query default
    mt2) NF_FLASH_MT2=1 run check-kernels-mt2 120 "$W" check-kernels
      { grep -E "\| NO \||stopped" "$S/check-kernels-mt2.txt"
        echo "$(grep -cE "\| yes \|" "$S/check-kernels-mt2.txt") rows pass"; } | sed "s/^/mt2 check: /" >> "$S/summary.txt"
      for v in off k32 k64; do
      case $v in
        off) unset NF_FLASH_MT2 NF_FLASH_MT2_FWD_KEYS ;;
        k32) export NF_FLASH_MT2=1; unset NF_FLASH_MT2_FWD_KEYS ;;
        k64) export NF_FLASH_MT2=1 NF_FLASH_MT2_FWD_KEYS=64 ;;
      esac
      run "mt2-$v" 120 "$W" bench --preset wan5b --layers 4 --batch 4 --warmup 3 --steps 10 \
        --json "$S/mt2-$v.json" && grep -E "^\| wan5b" "$S/mt2-$v.txt" | sed "s/^/mt2 $v: /" >> "$S/summary.txt"
    done; unset NF_FLASH_MT2 NF_FLASH_MT2_FWD_KEYS ;;
    # the flash forward and backward on Hopper's warpgroup MMA (NF_FLASH_WGMMA=1, flash_wgmma.cu)
    wgmma) switch_step wgmma NF_FLASH_WGMMA ", wgmma: " ;;
    # the forward and dQ kernels at Dh 128 with 32-key tiles, 3 blocks an SM (NF_FLASH_K32=1)
    k32) switch_step k32 NF_FLASH_K32 ", 32-key tiles: " ;;
    # every flash kernel of one wan5b 4-layer step (B = 4), by name: what the
    # attention costs in the step, without the rest of the step's kernels
    flash) run ncu-flash 150 "${PROF[@]}" -k regex:nf_flash -o "$REP/flash" "$W" bench --preset wan5b --layers 4 \
      --batch 4 --warmup 0 --steps 1 && export_raw flash 1 ;;
    # why the flash kernels run at half flex attention's speed in the wan5b 4-layer
    # step (call [23]: the wgmma ones no faster than mma.sync): Nsight Compute's
    # full set (throughputs, occupancy, warp stall reasons, source counters) on
    # the step's first 2 forward and first 8 backward flash launches, mma.sync
    # and wgmma; the details page (text) per variant
    stalls) for v in ${NF_STALLS_VARIANTS:-mma wgmma}; do
      if [ "$v" = wgmma ]; then export NF_FLASH_WGMMA=1; else unset NF_FLASH_WGMMA; fi
      for k in fwd:2 bwd:8; do
        run "stalls-$v-${k%:*}" 150 "$NCU" --set full --import-source no -k "regex:nf_flash_${k%:*}" \
          --launch-count "${k#*:}" -f -o "$REP/stalls-$v-${k%:*}" "$W" bench --preset wan5b --layers 4 --batch 4 \
          --warmup 0 --steps 1 &&
          "$NCU" --import "$REP/stalls-$v-${k%:*}.ncu-rep" --page details > "$S/stalls-$v-${k%:*}-details.txt" 2>&1
        grep -E "^  nf_flash|Duration|Compute \(SM\) Throughput|Memory Throughput|Achieved Occupancy|Registers Per|Issue Slots Busy|No Eligible" \
          "$S/stalls-$v-${k%:*}-details.txt" | head -60 >> "$S/summary.txt"; save
      done
    done; unset NF_FLASH_WGMMA ;;
    # candle's strided-launch layouts (dims and strides) from its content-keyed
    # cache (vendored candle, the default) against an upload per launch
    # (NF_LAYOUT_PARAMS=upload, stock candle): the host-bound steps first (the
    # tiny preset at the study's B = 8 and 16 frames of 16 x 16; small), then
    # the GPU-bound wan5b 4 layers
    layouts) for g in tiny small wan5b4; do
      case $g in
        tiny) args=(--preset tiny --batch 8 --frames 16 --height 16 --width 16) ;;
        small) args=(--preset small) ;;
        wan5b4) args=(--preset wan5b --layers 4 --batch 4) ;;
      esac
      for v in cached upload; do
        if [ "$v" = upload ]; then export NF_LAYOUT_PARAMS=upload; else unset NF_LAYOUT_PARAMS; fi
        run "layouts-$g-$v" 120 "$W" bench "${args[@]}" --warmup 3 --steps 10 --json "$S/layouts-$g-$v.json" &&
          grep -E "^\| (tiny|small|wan5b)" "$S/layouts-$g-$v.txt" | sed "s/^/layouts $v: /" >> "$S/summary.txt"
      done
    done; unset NF_LAYOUT_PARAMS ;;
    *) log "unknown profile $what" ;;
  esac
done
log "done"; save; cat "$S/summary.txt"
