"""The trainer's step beside the bench's, per geometry and chunk size M,
from a bench/train-vs-bench.sh results directory: median step time of
`worker train` (metrics.jsonl, the first 5 steps dropped as warm-up) for
each M it drew, the bench's median at that M, their ratio, and the
trainer's data wait as a share of its step.

    python3 bench/train_vs_bench.py DIR
"""
import json
import statistics
import sys
from pathlib import Path


def main():
    if len(sys.argv) != 2:
        sys.exit("usage: bench/train_vs_bench.py <results dir>")
    d = Path(sys.argv[1])
    print("| geometry | M | train steps | train ms (fwd / bwd / opt) | data wait ms (% of step) | bench ms | train ÷ bench | bench MFU (datasheet / measured peak) |")
    print("|---|---|---|---|---|---|---|---|")
    for g in ("small", "wan5b4"):
        f = d / f"metrics-{g}.jsonl"
        rows = [json.loads(l) for l in f.read_text().splitlines() if l.strip()] if f.exists() else []
        rows = [r for r in rows if r.get("step", 0) > 5]
        for m in (1, 2, 3, 4):
            rs = [r for r in rows if r.get("chunk_size") == m]
            b = d / f"bench-{g}-m{m}.json"
            bench = json.loads(b.read_text())[0] if b.exists() else None
            if not rs and not bench:
                continue
            med = lambda k: statistics.median(r[k] for r in rs) if rs else None
            step, wait = med("step_seconds"), med("data_wait_seconds")
            fmt = lambda s: "—" if s is None else f"{1e3 * s:.1f}"
            phases = f" ({fmt(med('forward_seconds'))} / {fmt(med('backward_seconds'))} / {fmt(med('optimizer_seconds'))})" if rs else ""
            bstep = bench["median_step_s"] if bench else None
            ratio = f"{step / bstep:.3f}" if step and bstep else "—"
            share = f" ({100 * wait / step:.2f}%)" if rs else ""
            mfu = "—"
            if bench:
                ds = bench.get("mfu_datasheet")
                mfu = f"{100 * ds:.1f}% / {100 * bench['mfu']:.1f}%" if ds is not None else f"— / {100 * bench['mfu']:.1f}%"
            print(f"| {g} | {m} | {len(rs)} | {fmt(step)}{phases} | {fmt(wait)}{share} | {fmt(bstep)} | {ratio} | {mfu} |")


if __name__ == "__main__":
    main()
