#!/usr/bin/env python3
"""Each set's registration in a directory (by default this one: one finest level per basin)
against the default registration of ../confidence-2026-12-24/when-misaligned/: median / 95th
mTRE, GFR@10mm, share under 2 mm, median refine_ms (of runs taken at different times, so only
roughly comparable), and the views whose mTRE moved.
Usage: summarise.py [directory [its column's name [the directory to compare with]]]"""
import json
import statistics
import sys
from pathlib import Path

here = Path(sys.argv[1] if len(sys.argv) > 1 else Path(__file__).parent)
label = sys.argv[2] if len(sys.argv) > 2 else "one finest level per basin"
base = Path(sys.argv[3]) if len(sys.argv) > 3 else Path(__file__).parent / ".." / "confidence-2026-12-24" / "when-misaligned"
sets = ["diffdrr-dev", "diffdrr-vhf", "diffdrr-abd", "phys-dev", "phys-abd", "phys-vhf", "zero-shot-phys-vhf"]


def views(path):
    out = {}
    for line in open(path):
        v = json.loads(line)
        if "case" in v and "mtre_mm" in v:
            out[v["case"]] = v
    return out


def pct(xs, q):
    xs = sorted(xs)
    k = (len(xs) - 1) * q
    lo, hi = int(k), min(int(k) + 1, len(xs) - 1)
    return xs[lo] + (xs[hi] - xs[lo]) * (k - lo)


def row(vs):
    m = [v["mtre_mm"] if v["mtre_mm"] is not None else float("inf") for v in vs.values()]
    ms = [v["refine_ms"] for v in vs.values() if v.get("refine_ms") is not None]
    return (f"{statistics.median(m):.2f} / {pct(m, 0.95):.2f} mm, {100 * sum(x > 10 for x in m) / len(m):.0f} %, "
            f"{100 * sum(x < 2 for x in m) / len(m):.0f} %, refine {statistics.median(ms):.0f} ms")


print(f"| set | default | {label} |")
print("|---|---|---|")
moved = []
for s in sets:
    if not (here / f"{s}.jsonl").exists():
        continue
    a, b = views(base / f"{s}.jsonl"), views(here / f"{s}.jsonl")
    print(f"| {s} | {row(a)} | {row(b)} |")
    for c in sorted(a):
        if c in b and a[c]["mtre_mm"] != b[c]["mtre_mm"]:
            moved.append((s, c, a[c]["mtre_mm"], b[c]["mtre_mm"], a[c]["finest_level_starts"], b[c]["finest_level_starts"]))
print()
print(f"{len(moved)} views moved (set, case, default mm, {label} mm, finest-level starts default/{label}):")
for s, c, x, y, fa, fb in moved:
    flag = " across 2 mm" if (x < 2) != (y < 2) else ""
    flag += " across 10 mm" if (x > 10) != (y > 10) else ""
    print(f"  {s} {c}: {x:.2f} -> {y:.2f} ({fa}/{fb}){flag}")
