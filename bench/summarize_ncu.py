#!/usr/bin/env python3
"""Nsight Compute's raw page (`ncu --import R --csv --page raw`: one row per
kernel) as a table: per kernel name, total milliseconds (divided by --per:
passes or steps in the profile), calls, mean microseconds and share of the
profiled GPU time; the longest first.

    python3 bench/summarize_ncu.py gen-raw.csv --per 25 [--top 40]
    python3 bench/summarize_ncu.py train5b-raw.csv --last-step nf_adamw_multi_w   # the timed step alone
"""
import argparse
import csv
import re
import sys
from collections import defaultdict


def short(name):
    """The kernel's name without its parameter list and template arguments."""
    name = re.sub(r"\(.*$", "", name)
    depth, out = 0, []
    for ch in name:
        depth += ch == "<"
        if depth == 0:
            out.append(ch)
        depth -= ch == ">"
    return "".join(out).strip() or name


# Kernel classes, first match wins: what the time of a pass or step is spent
# on (cuBLAS / cuBLASLt GEMMs, our flash kernels, our other fused kernels,
# candle's copies and casts, the rest of candle's element-wise kernels).
CLASSES = [
    ("GEMM (cuBLAS/cuBLASLt)", r"gemm|nvjet|cutlass|xmma|splitKreduce|cublas"),
    ("flash attention forward", r"^nf_flash_fwd"),
    ("flash attention backward", r"^nf_flash_bwd"),
    ("other fused (nf_*)", r"^nf_"),
    ("copies and casts", r"copy|cast|transpose|index_select|where|cat"),
    ("other", r""),
]


def klass(name):
    return next(c for c, pat in CLASSES if re.search(pat, name))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("raw")
    ap.add_argument("--per", type=float, default=1.0, help="passes or steps the profile holds")
    ap.add_argument("--top", type=int, default=40)
    ap.add_argument(
        "--after",
        metavar="REGEX",
        help="only the kernels after the first one whose name matches (the warm-up step's optimizer"
        " kernel: a timed step without the warm-up's one-off casts)",
    )
    ap.add_argument(
        "--last-step",
        metavar="REGEX",
        help="only the kernels after the second-to-last one whose name matches, through the last (the"
        " step's optimizer kernel: the profile's last step alone, without the set-up's self-checks"
        " and the warm-up step)",
    )
    a = ap.parse_args()
    rows = list(csv.reader(open(a.raw, newline="")))
    head = next((i for i, r in enumerate(rows) if "Kernel Name" in r and "gpu__time_duration.sum" in r), None)
    if head is None:
        sys.exit(f"{a.raw}: no header row with 'Kernel Name' and 'gpu__time_duration.sum'")
    cols = rows[head]
    name_i, dur_i = cols.index("Kernel Name"), cols.index("gpu__time_duration.sum")
    unit = rows[head + 1][dur_i] if head + 1 < len(rows) else ""
    # the units row: older ncu writes "nsecond"/"usecond"/"msecond", 2025's "ns"/"us"/"ms"
    scale = {"nsecond": 1e-6, "ns": 1e-6, "usecond": 1e-3, "us": 1e-3, "msecond": 1.0, "ms": 1.0,
             "second": 1e3, "s": 1e3}.get(unit.strip())
    body = rows[head + 1 :] if scale is None else rows[head + 2 :]
    scale = scale or 1e-6  # ncu's default unit for durations: ns
    if a.after:
        cut = next((i for i, r in enumerate(body) if len(r) > name_i and re.search(a.after, r[name_i])), None)
        if cut is None:
            sys.exit(f"{a.raw}: no kernel matches --after {a.after!r}")
        body = body[cut + 1 :]
    if a.last_step:
        hits = [i for i, r in enumerate(body) if len(r) > name_i and re.search(a.last_step, r[name_i])]
        if len(hits) < 2:
            sys.exit(f"{a.raw}: {len(hits)} kernel(s) match --last-step {a.last_step!r}; two steps are needed")
        body = body[hits[-2] + 1 : hits[-1] + 1]
    total, calls = defaultdict(float), defaultdict(int)
    for r in body:
        if len(r) <= max(name_i, dur_i):
            continue
        try:
            ms = float(r[dur_i].replace(",", "")) * scale
        except ValueError:
            continue
        k = short(r[name_i])
        total[k] += ms
        calls[k] += 1
    all_ms = sum(total.values())
    n = sum(calls.values())
    print(f"{n} kernels, {all_ms:.2f} ms of GPU time; per {a.per:g}: {all_ms / a.per:.3f} ms, {n / a.per:.0f} kernels")
    by_class, class_calls = defaultdict(float), defaultdict(int)
    for k in total:
        by_class[klass(k)] += total[k]
        class_calls[klass(k)] += calls[k]
    print(f"| class | ms per {a.per:g} | calls per | share |")
    print("|---|---|---|---|")
    for c, _ in CLASSES:
        if c in by_class:
            print(f"| {c} | {by_class[c] / a.per:.3f} | {class_calls[c] / a.per:.1f} | {100 * by_class[c] / all_ms:.1f}% |")
    print()
    print(f"| kernel | ms per {a.per:g} | calls per | mean µs | share |")
    print("|---|---|---|---|---|")
    for k in sorted(total, key=total.get, reverse=True)[: a.top]:
        print(
            f"| {k} | {total[k] / a.per:.3f} | {calls[k] / a.per:.1f} | {1e3 * total[k] / calls[k]:.1f} |"
            f" {100 * total[k] / all_ms:.1f}% |"
        )


if __name__ == "__main__":
    main()
