#!/usr/bin/env bash
# The trainer's step with and without the host's waits for the device
# inside it (worker/src/trainer/clock.rs: after the forward,
# NF_SYNC_FORWARD=1; after the optimizer, NF_SYNC_STEP_END=1), in one
# device call: `worker bench` per geometry, alternating the two (A B A B:
# the card's drift shows as the spread of each), then PyTorch's fastest
# variant at wan5b 4 layers (flex + compile) for the ratio in the same
# call. Prints each median step and the ratio waits ÷ no waits.
#
#   bench/pack-gpu.sh; OUT=DIR [NF_DEADLINE=S] [NF_GEOMETRIES="small wan5b4"] [NF_TORCH=0] bash bench/step-waits.sh
NF_SCRATCH_NAME=waits
# shellcheck source=bench/device-lib.sh
. "$(dirname "$0")/device-lib.sh"
for g in ${NF_GEOMETRIES:-small wan5b4}; do
  case $g in
    small) A=(--preset small --batch 2); row=small ;;
    wan5b4) A=(--preset wan5b --layers 4 --batch 4); row=wan5b ;;
    *) log "unknown geometry $g"; continue ;;
  esac
  for rep in 1 2; do
    run "$g-nowait-$rep" 90 "$W" bench "${A[@]}" --json "$S/$g-nowait-$rep.json"
    run "$g-wait-$rep" 90 env NF_SYNC_FORWARD=1 NF_SYNC_STEP_END=1 "$W" bench "${A[@]}" --json "$S/$g-wait-$rep.json"
  done
  # and the 32-key flash tiles (kernels.flash_k32) without the waits
  [ "$g" = wan5b4 ] && run "$g-k32-1" 90 env NF_FLASH_K32=1 "$W" bench "${A[@]}" --json "$S/$g-k32-1.json"
  grep -hE "^\| $row |host issue|pool peaks" "$S/$g"-*.txt >> "$S/summary.txt"
done
if [ "${NF_TORCH:-1}" = 1 ]; then
  run torch-wan5b4 150 "$PY" bench/torch_ref.py bench --preset wan5b --layers 4 --batch 4 --variants flex:default \
    --deadline-s $(($(left) - 20)) && grep "^{" "$S/torch-wan5b4.txt" > "$S/torch-wan5b4.jsonl"
fi
python3 - "$S" >> "$S/summary.txt" 2>&1 <<'EOF'
import glob, json, os, statistics, sys
s = sys.argv[1]
def med(g, kind):
    v = [json.load(open(f))[0]["median_step_s"] * 1e3 for f in sorted(glob.glob(f"{s}/{g}-{kind}-*.json"))]
    return v
torch = None
if os.path.exists(f"{s}/torch-wan5b4.jsonl"):
    rows = [json.loads(l) for l in open(f"{s}/torch-wan5b4.jsonl") if "median_step_s" in l]
    torch = min((r["median_step_s"] * 1e3 for r in rows), default=None)
for g in ("small", "wan5b4"):
    a, b = med(g, "nowait"), med(g, "wait")
    if not a or not b:
        continue
    line = f"{g}: no waits {', '.join(f'{x:.1f}' for x in a)} ms; waits {', '.join(f'{x:.1f}' for x in b)} ms; waits / no waits {statistics.median(b) / statistics.median(a):.3f}"
    if g == "wan5b4" and torch:
        line += f"; PyTorch flex + compile {torch:.1f} ms: ours ÷ it {torch / statistics.median(a):.3f}× (no waits), {torch / statistics.median(b):.3f}× (waits)"
    print(line)
    k = med(g, "k32")
    if k:
        print(f"{g}: 32-key flash tiles, no waits {k[0]:.1f} ms ({statistics.median(a) / k[0]:.3f}x the default)" + (f"; ours ÷ PyTorch {torch / k[0]:.3f}×" if torch and g == "wan5b4" else ""))
EOF
save; cat "$S/summary.txt"
