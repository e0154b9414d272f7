#!/usr/bin/env python3
"""Pools register_eval records over seeds: per set, the median and 95th percentile mTRE, GFR@10mm,
the share under 2 mm and PnP's median mTRE over every view of every record given.
Usage: pooled.py SET LABEL=FILE[,FILE...] ...   (FILE: a register_eval .jsonl)"""
import json, statistics as st, sys

s = sys.argv[1]
for arg in sys.argv[2:]:
    label, files = arg.split("=", 1)
    rows = [json.loads(l) for f in files.split(",") for l in open(f) if l.startswith("{")]
    rows = [r for r in rows if "case" in r]
    m = sorted(r.get("mtre_mm", float("inf")) for r in rows)
    p = [r.get("mtre_pnp_mm", float("inf")) for r in rows]
    n = len(m)
    print(f"{s:12s} {label:28s} {n:3d} views: mTRE {st.median(m):5.2f} / p95 {m[int(0.95 * (n - 1))]:6.2f} mm, "
          f"GFR {100 * sum(x > 10 for x in m) / n:4.1f} %, under 2 mm {100 * sum(x < 2 for x in m) / n:4.1f} % | PnP {st.median(p):5.1f} mm")
