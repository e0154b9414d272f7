#!/usr/bin/env python3
"""Medians per binary of profile.sh's lines, the new/old ratio of each stage, and how many views
got the same pose from both."""
import json, statistics as st, sys

rows = [json.loads(l) for l in open(sys.argv[1]) if l.startswith("{")]
keys = ["wall_ms", "total", "load", "read", "landmarks", "refine", "check", "peak_mb"]
med = {r: {k: st.median(x[k] for x in rows if x["run"] == r) for k in keys} for r in ("old", "new")}
print(f"{'stage':10s} {'old':>8s} {'new':>8s} {'new/old':>8s}")
for k in keys:
    print(f"{k:10s} {med['old'][k]:8.0f} {med['new'][k]:8.0f} {med['new'][k] / med['old'][k]:8.2f}")
poses = {}
for x in rows:
    poses.setdefault((x["case"], x["run"]), []).append(x["pose"])
cases = sorted({c for c, _ in poses})
same = sum(poses[(c, "old")][0] == poses[(c, "new")][0] for c in cases)
print(f"same pose: {same} of {len(cases)} views")
