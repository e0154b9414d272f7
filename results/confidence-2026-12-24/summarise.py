#!/usr/bin/env python3
"""The tile check's numbers in docs/physics.md, from this directory's runs.

1. The rule of rule.md (fewer than half of the tiles aligned within 1 px, or fewer than 4 tiles)
   on every probe file: views over 10 mm flagged, views under 2 mm flagged (false alarms).
2. when-misaligned/: each set before (../run.sh's runs) and after, median / p25 / p95 mTRE,
   GFR@10mm, the share under 2 mm, and the views that changed.
3. The default registration after the change (when-misaligned/, every set): the warnings'
   rates, each check alone and together, and the tile check's time.

Usage: results/confidence-2026-12-24/summarise.py
"""
import json
import os
import statistics

HERE = os.path.dirname(os.path.abspath(__file__))
SETS = ["zero-shot-phys-vhf", "phys-vhf", "phys-dev", "phys-abd", "ablation", "diffdrr-dev", "diffdrr-vhf", "diffdrr-abd"]
RERUN = SETS


def lines(path):
    with open(path) as f:
        return [json.loads(l) for l in f if l.strip()]


def views(path):
    return {r["case"]: r for r in lines(path) if "mtre_mm" in r}


def flagged(probe_row):
    t = probe_row["found"]["32"]
    return t["tiles"] < 4 or t["aligned1"] < 0.5


def rates(rows, flag):
    bad = [r for r in rows if r["mtre_mm"] > 10]
    good = [r for r in rows if r["mtre_mm"] < 2]
    return sum(map(flag, bad)), len(bad), sum(map(flag, good)), len(good)


def summary(rows):
    m = sorted(r["mtre_mm"] for r in rows)
    q = lambda p: m[min(len(m) - 1, int(round(p * (len(m) - 1))))]
    return "%.2f / %.2f / %.1f mm, GFR %.0f %%, %.0f %% under 2 mm" % (
        statistics.median(m), q(0.25), q(0.95), 100 * sum(x > 10 for x in m) / len(m), 100 * sum(x < 2 for x in m) / len(m))


print("## 1. The rule on each set (chosen on zero-shot-phys-vhf)")
tot = [0, 0, 0, 0]
for s in SETS:
    fb, nb, fg, ng = rates(lines(os.path.join(HERE, s + ".probe.jsonl")), flagged)
    print(f"{s}: over 10 mm {fb} of {nb}, under 2 mm {fg} of {ng}")
    if s != "zero-shot-phys-vhf":
        tot = [a + b for a, b in zip(tot, (fb, nb, fg, ng))]
print("held out: over 10 mm %d of %d, under 2 mm %d of %d" % tuple(tot))

print("\n## 2. The search when misaligned")
for s in RERUN:
    before, after = views(os.path.join(HERE, s + ".jsonl")), views(os.path.join(HERE, "when-misaligned", s + ".jsonl"))
    print(f"{s}: {summary(before.values())} -> {summary(after.values())}")
    for k, a in after.items():
        b = before[k]
        if abs(a["mtre_mm"] - b["mtre_mm"]) > 1e-9:
            print(f"  {k}: {b['mtre_mm']:.2f} -> {a['mtre_mm']:.2f} mm ({b['ms'] / 1e3:.1f} -> {a['ms'] / 1e3:.1f} s)")
    searched = [k for k, a in after.items() if a["finest_level_starts"] > before[k]["finest_level_starts"]]
    print(f"  searched where it was not before: {len(searched)}")

print("\n## 3. The default's warnings after the change")
checks = {
    "Misaligned": lambda r: "Misaligned" in r["warnings"],
    "FlatSimilarity": lambda r: "FlatSimilarity" in r["warnings"],
    "LowSimilarity": lambda r: "LowSimilarity" in r["warnings"],
    "Misaligned or FlatSimilarity": lambda r: "Misaligned" in r["warnings"] or "FlatSimilarity" in r["warnings"],
}
final = []
for s in SETS:
    final += list(views(os.path.join(HERE, "when-misaligned", s + ".jsonl")).values())
for name, f in checks.items():
    fb, nb, fg, ng = rates(final, f)
    print(f"{name}: over 10 mm {fb} of {nb} ({100 * fb / nb:.0f} %), under 2 mm {fg} of {ng} ({100 * fg / ng:.1f} %)")
ms = sorted(r["check_ms"] for r in final)
print("check_ms (the agreement and the tile check): median %.0f, %.0f-%.0f ms" % (statistics.median(ms), ms[0], ms[-1]))
