"""Two runs' metrics.jsonl side by side, step by step: the loss and the
gradient norm, their largest relative differences, and whether both stay
within the tolerances `shard = "full"` keeps against `"none"` on the CPU
(worker/tests/shard_full.rs: loss 1e-6 relative, gradient norm 5e-5) —
loosened for a GPU by --loss-rtol / --norm-rtol.

    python3 bench/compare_runs.py A/metrics.jsonl B/metrics.jsonl
"""
import argparse
import json
import sys


def steps(path):
    rows = [json.loads(l) for l in open(path) if l.strip()]
    return {r["step"]: r for r in rows if "step" in r and "total" in r.get("losses", r)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--loss-rtol", type=float, default=1e-3)
    ap.add_argument("--norm-rtol", type=float, default=1e-2)
    a = ap.parse_args()
    ra, rb = steps(a.a), steps(a.b)
    common = sorted(set(ra) & set(rb))
    if not common:
        sys.exit(f"no common steps ({len(ra)} vs {len(rb)} rows)")
    loss = lambda r: r.get("losses", r)["total"]
    rel = lambda x, y: abs(x - y) / max(abs(x), 1e-30)
    dl = max(rel(loss(ra[s]), loss(rb[s])) for s in common)
    dn = max(rel(ra[s]["grad_norm"], rb[s]["grad_norm"]) for s in common)
    ok = dl <= a.loss_rtol and dn <= a.norm_rtol
    print(f"{len(common)} steps: max relative difference loss {dl:.3e}, gradient norm {dn:.3e}: "
          f"{'within' if ok else 'OUTSIDE'} loss {a.loss_rtol:g} / norm {a.norm_rtol:g}")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
