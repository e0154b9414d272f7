#!/usr/bin/env python3
"""PnP's depth error (the landmarks' centroid, found pose minus true, along the beam; positive:
farther from the source) and the found landmarks' spread over the true ones', for the views of
a physical benchmark with and without a collimated field of view (the share of the detector
inside the recorded circle and blades), from a register_eval record.
Usage: depth_by_collimation.py RECORD.jsonl BENCHMARK_DIR"""
import json, statistics as st, sys

rows = [json.loads(l) for l in open(sys.argv[1]) if l.startswith("{")]
groups = {"collimated (under 90 % of the detector in view)": [], "uncollimated": []}
for r in rows:
    if "case" not in r:
        continue
    c = json.load(open(f"{sys.argv[2]}/{r['case']}/case.json"))
    h, w, rect, circle = c["height"], c["width"], c.get("fov_rect"), c.get("fov_circle")
    def inside(x, y):
        ok = True
        if rect:
            ok &= rect[0] <= y < rect[1] and rect[2] <= x < rect[3]
        if circle:
            ok &= (x - circle[0]) ** 2 + (y - circle[1]) ** 2 <= circle[2] ** 2
        return ok
    grid = [(x, y) for y in range(0, h, 16) for x in range(0, w, 16)]
    share = sum(inside(x, y) for x, y in grid) / len(grid)
    key = "uncollimated" if share >= 0.9 else "collimated (under 90 % of the detector in view)"
    groups[key].append((r["pnp_depth_err_mm"], r["landmark_scale"], r["mtre_pnp_mm"]))
for k, v in groups.items():
    if v:
        print(f"{k}: {len(v)} views, PnP depth error median {st.median(x[0] for x in v):+.0f} mm, "
              f"{sum(x[0] > 0 for x in v)} of {len(v)} too far; landmark spread {st.median(x[1] for x in v):.3f} "
              f"of the truth's; PnP mTRE median {st.median(x[2] for x in v):.0f} mm")
