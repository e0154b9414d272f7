"""Median / 95th percentile mTRE, GFR@10mm and share under 2 mm of each set, per run folder;
a view that errs counts as a gross failure. Usage: python3 summary.py DIR..."""
import json, statistics as st, sys

sets = ["diffdrr-dev", "diffdrr-vhf", "diffdrr-abd", "phys-dev", "phys-abd", "phys-vhf", "zero-shot-phys-vhf"]
for s in sets:
    cells = []
    for d in sys.argv[1:]:
        m = sorted(r.get("mtre_mm", float("inf")) for r in map(json.loads, open(f"{d}/{s}.jsonl")) if "case" in r)
        p95 = m[min(len(m) - 1, round(0.95 * (len(m) - 1)))]
        cells.append(f"{st.median(m):.2f}/{p95:.2f} mm {100 * sum(x > 10 for x in m) / len(m):.0f}% {100 * sum(x < 2 for x in m) / len(m):.0f}%")
    print(f"{s:20s} " + " | ".join(cells))
