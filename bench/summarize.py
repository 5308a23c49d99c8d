#!/usr/bin/env python3
"""The table BENCHMARKS.md records from one `bench/run-device-benchmarks.sh` call.

    python3 bench/summarize.py bench/results/<dir>

Reads the call's `bench-<g>.json` (ours, `worker bench --json`), the
`torch-<g>.txt` / `torch-<g>-compile.txt` outputs (the last JSON line of
`torch_ref.py bench`) and `bench-<g>-each.json` (the per-part optimizer
launches), for g in small, wan5b (4 layers, B = 1) and wan5b-b4, and
prints one Markdown row per geometry: step times, ratios (throughput:
baseline time / ours), MFU, and memory (our pool's peaks in use / held
against PyTorch's max allocated / reserved). A missing or failed run is
a dash, never a number.
"""
import json
import sys
from pathlib import Path

GEOMETRIES = [("small", "small, B = 2"), ("wan5b-b4", "wan5b, 4 layers, B = 4"), ("wan5b", "wan5b, 4 layers, B = 1")]


def ours(path: Path):
    """The MCP-on result of `worker bench --json`, or None."""
    try:
        runs = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    on = [r for r in runs if r.get("mcp")]
    return on[0] if on else None


def torch(path: Path):
    """The last JSON object line of a `torch_ref.py bench` output, or None."""
    try:
        lines = path.read_text().splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        if line.startswith("{"):
            try:
                return json.loads(line)
            except ValueError:
                return None
    return None


def ms(s):
    return "—" if s is None else f"{1e3 * s:.1f}"


def ratio(base, mine):
    return "—" if base is None or mine is None else f"{base / mine:.2f}×"


def row(d: Path, g: str, label: str) -> str:
    o, e, c, each = ours(d / f"bench-{g}.json"), torch(d / f"torch-{g}.txt"), torch(d / f"torch-{g}-compile.txt"), ours(d / f"bench-{g}-each.json")
    step = o["median_step_s"] if o else None
    phases = f" ({ms(o['median_forward_s'])} / {ms(o['median_backward_s'])} / {ms(o['median_optimizer_s'])})" if o else ""
    opt_parts = ", ".join(f"{1e3 * s:.1f}" for s in o.get("median_optimizer_parts_s", [])) if o else "—"
    pool = "—"
    if o and o.get("pool_peak_gib"):
        u, h = o["pool_peak_gib"]
        pool = f"{u:.1f} / {h:.1f}"
    mfu = f"{100 * o['mfu']:.1f}%" if o else "—"
    mem = lambda t: "—" if t is None else f"{t['peak_allocated_gib']:.1f} / {t['peak_reserved_gib']:.1f}"
    return (
        f"| {label} | {ms(step)}{phases} | {opt_parts} | {ms(each['median_step_s']) if each else '—'} | "
        f"{ms(e['median_step_s']) if e else '—'} | {ms(c['median_step_s']) if c else '—'} | "
        f"{ratio(e and e['median_step_s'], step)} | {ratio(c and c['median_step_s'], step)} | "
        f"{mfu} | {pool} | {mem(e)} | {mem(c)} |"
    )


def main():
    if len(sys.argv) != 2:
        sys.exit("usage: bench/summarize.py <results dir>")
    d = Path(sys.argv[1])
    if not d.is_dir():
        sys.exit(f"bench/summarize.py: {d} is not a directory")
    gpu = (d / "gpu.txt").read_text().strip().replace("\n", ", ") if (d / "gpu.txt").exists() else "card unknown"
    print(f"{d}: {gpu}")
    print("| geometry | ours ms (fwd / bwd / opt) | opt parts ms (norm, step, assign) | ours, per-part optimizer | eager | compile | ÷ eager | ÷ compile | MFU | pool in use / held GiB | eager alloc / reserved | compile alloc / reserved |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for g, label in GEOMETRIES:
        print(row(d, g, label))
    for g, label in GEOMETRIES:
        o = ours(d / f"bench-{g}.json")
        if o and o.get("pool_stages_gib"):
            print(f"{label}: pool before the timed steps, in use / held GiB: " + ", ".join(f"{n} {u:.1f} / {h:.1f}" for n, u, h in o["pool_stages_gib"]))


if __name__ == "__main__":
    main()
