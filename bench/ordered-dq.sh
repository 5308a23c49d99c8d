#!/usr/bin/env bash
# The ordered dQ (kernels.ordered_dq: the key-tile kernel's dQ adds in a
# fixed order, one pass) on the card, in one device call: its check-kernels
# section (against the composite and the two-pass backward, twice the same
# bits, timed against both backwards), then `worker bench` at wan5b 4
# layers B = 4 alternating the two-pass default and the ordered dQ (A B A
# B: the card's drift shows as the spread of each), the ordered dQ with the
# 32-key tiles, and PyTorch's fastest variant (flex + compile) for the
# ratio in the same call if the deadline leaves room. Prints each median
# step and the ratios.
#
#   bench/pack-gpu.sh; OUT=DIR [NF_DEADLINE=S] [NF_K32=0] [NF_TORCH=0] bash bench/ordered-dq.sh
NF_SCRATCH_NAME=ordered
# shellcheck source=bench/device-lib.sh
. "$(dirname "$0")/device-lib.sh"
NF_SUMMARY_LINES='ordered|^kernels:|NO' run check 120 "$W" check-kernels --only ordered
A=(--preset wan5b --layers 4 --batch 4)
for rep in 1 2; do
  run "two-$rep" 90 "$W" bench "${A[@]}" --json "$S/two-$rep.json"
  run "ord-$rep" 90 env NF_ORDERED_DQ=1 "$W" bench "${A[@]}" --json "$S/ord-$rep.json"
done
[ "${NF_K32:-1}" = 1 ] && run "ordk32-1" 90 env NF_ORDERED_DQ=1 NF_FLASH_K32=1 "$W" bench "${A[@]}" --json "$S/ordk32-1.json"
grep -hE "^\| wan5b |pool peaks" "$S"/two-*.txt "$S"/ord*.txt >> "$S/summary.txt"
if [ "${NF_TORCH:-1}" = 1 ]; then
  run torch-wan5b4 150 "$PY" bench/torch_ref.py bench --preset wan5b --layers 4 --batch 4 --variants flex:default \
    --deadline-s $(($(left) - 20)) && grep "^{" "$S/torch-wan5b4.txt" > "$S/torch-wan5b4.jsonl"
fi
python3 - "$S" >> "$S/summary.txt" 2>&1 <<'PY'
import glob, json, os, statistics, sys
s = sys.argv[1]
def med(kind):
    return [json.load(open(f))[0]["median_step_s"] * 1e3 for f in sorted(glob.glob(f"{s}/{kind}-*.json"))]
two, ord_, k32 = med("two"), med("ord"), med("ordk32")
torch = None
if os.path.exists(f"{s}/torch-wan5b4.jsonl"):
    rows = [json.loads(l) for l in open(f"{s}/torch-wan5b4.jsonl") if "median_step_s" in l]
    torch = min((r["median_step_s"] * 1e3 for r in rows), default=None)
fmt = lambda v: ", ".join(f"{x:.1f}" for x in v)
if two and ord_:
    print(f"wan5b4: two-pass dQ {fmt(two)} ms; ordered dQ {fmt(ord_)} ms; two-pass / ordered "
          f"{statistics.median(two) / statistics.median(ord_):.3f}")
if k32:
    print(f"wan5b4: ordered dQ + 32-key tiles {fmt(k32)} ms")
if torch:
    for name, v in (("two-pass", two), ("ordered", ord_), ("ordered + 32-key", k32)):
        if v:
            print(f"PyTorch flex + compile {torch:.1f} ms: ours ({name}) {torch / min(v):.3f}x")
PY
save; cat "$S/summary.txt"
