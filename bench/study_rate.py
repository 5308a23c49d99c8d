#!/usr/bin/env python3
"""How fast the study's arms step while they share one GPU (bench/study-gpu.sh).

    study_rate.py medians DIR SINCE    each arm's median step time (s) over the
                                       steps logged at unix time >= SINCE, as
                                       JSON {metrics.jsonl path: seconds}
    study_rate.py gain A.json B.json N the throughput of N arms (window B)
                                       against N - 1 (window A): prints
                                       "GAIN SHARED", where GAIN = N / (N - 1) /
                                       (median over the arms in both windows of
                                       their B / A step time) and SHARED is how
                                       many arms that median is over (0: no
                                       arm ran in both; GAIN is then 0)

An arm is one run directory's metrics.jsonl under DIR (the pretraining's
excluded); one with fewer than MIN_STEPS steps in the window (starting,
evaluating) is left out. Comparing each arm with itself keeps the measure
independent of which methods are running: a baseline step and an MCP step
differ by 2x, a single arm's steps by a few percent.
"""
import json
import os
import statistics
import sys

MIN_STEPS = 10


def medians(root, since):
    out = {}
    for d, _, files in os.walk(root):
        if "metrics.jsonl" not in files or "pretrain" in d.split(os.sep):
            continue
        path = os.path.join(d, "metrics.jsonl")
        times = []
        with open(path, encoding="utf-8") as f:
            for line in f:
                try:
                    r = json.loads(line)
                except ValueError:
                    continue  # a line being written
                if r.get("unix", 0) >= since and r.get("step_seconds") is not None:
                    times.append(r["step_seconds"])
        if len(times) >= MIN_STEPS:
            out[path] = statistics.median(times)
    return out


def gain(a, b, n):
    shared = [b[k] / a[k] for k in a if k in b and a[k] > 0]
    if not shared or n < 2:
        return 0.0, len(shared)
    return n / (n - 1) / statistics.median(shared), len(shared)


def main(argv):
    if len(argv) == 4 and argv[1] == "medians":
        json.dump(medians(argv[2], float(argv[3])), sys.stdout)
        print()
    elif len(argv) == 5 and argv[1] == "gain":
        with open(argv[2], encoding="utf-8") as fa, open(argv[3], encoding="utf-8") as fb:
            g, s = gain(json.load(fa), json.load(fb), int(argv[4]))
        print(f"{g:.3f} {s}")
    else:
        sys.exit(__doc__)


if __name__ == "__main__":
    main(sys.argv)
