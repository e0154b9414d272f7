#!/usr/bin/env python3
"""Medians of bench-rounds.sh's output per bench and variant, and each against `old`."""
import collections, statistics, sys

runs = collections.defaultdict(list)
for line in open(sys.argv[1]):
    p = line.split()
    if len(p) != 4:
        continue
    variant, bench, value, unit = p
    runs[(bench.split("/")[-1], variant)].append(float(value) * {"µs": 1e-3, "ms": 1.0, "s": 1e3}[unit])
for bench in sorted({b for b, _ in runs}):
    old = statistics.median(runs[(bench, "old")])
    cells = []
    for v in ("old", "new", "new-avx2"):
        m = statistics.median(runs[(bench, v)])
        cells.append(f"{v} {m:.3f} ms ({m / old:.2f}x, {len(runs[(bench, v)])} runs)")
    print(f"{bench:32s} " + "; ".join(cells))
