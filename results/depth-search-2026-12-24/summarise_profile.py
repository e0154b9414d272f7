#!/usr/bin/env python3
"""profile.sh's lines: medians of the whole call (wall), the refinement and the landmarks per
setting, and the per-view ratios of the depth search's call to the one before it.
Usage: summarise_profile.py profile.txt"""
import json, statistics as st, sys
rows = [json.loads(l) for l in open(sys.argv[1]) if l.startswith("{")]
b = [v for v in rows if v["run"] == "before"]
d = [v for v in rows if v["run"] == "depth"]
for name, x in [("before (no depth search)", b), ("depth search (the default)", d)]:
    w = [v["wall_ms"] for v in x]
    print(f"{name}: wall median {st.median(w):.0f} ms ({min(w)}-{max(w)}), refine {st.median(v['refine'] for v in x):.0f} ms, "
          f"landmarks {st.median(v['landmarks'] for v in x):.0f} ms, load {st.median(v['load'] for v in x):.0f} ms")
rr = sorted(y["refine"] / x["refine"] for x, y in zip(b, d))
wr = sorted(y["wall_ms"] / x["wall_ms"] for x, y in zip(b, d))
print(f"refine ratio median {st.median(rr):.2f} ({rr[0]:.2f}-{rr[-1]:.2f}); whole-call ratio median {st.median(wr):.2f} ({wr[0]:.2f}-{wr[-1]:.2f})")
print(f"refine added, median {st.median(y['refine'] - x['refine'] for x, y in zip(b, d)):.0f} ms")
