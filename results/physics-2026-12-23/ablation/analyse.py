#!/usr/bin/env python3
"""Groups register_eval's lines on the ablation set (VARIANT-caseNNN) by variant: median mTRE,
GFR@10mm, share under 2 mm, median PnP mTRE and median landmark error (px at 1024 px).
Usage: analyse.py REGISTER_EVAL.jsonl [--markdown]"""
import json, re, statistics, sys
from collections import OrderedDict

rows = OrderedDict()
for line in open(sys.argv[1]):
    r = json.loads(line)
    if not r.get("case"):
        continue
    variant = re.sub(r"-case\d+$", "", r["case"])
    rows.setdefault(variant, []).append(r)
md = "--markdown" in sys.argv
if md:
    print("| variant | views | median mTRE (mm) | GFR@10mm | under 2 mm | PnP median (mm) | landmarks median (px) |")
    print("|---|---|---|---|---|---|---|")
for v, rs in rows.items():
    m = [r["mtre_mm"] for r in rs]
    out = dict(variant=v, views=len(rs), median_mtre_mm=round(statistics.median(m), 2),
               gfr_10mm=round(sum(x > 10 for x in m) / len(m), 3), under_2mm=round(sum(x < 2 for x in m) / len(m), 3),
               median_pnp_mm=round(statistics.median(r["mtre_pnp_mm"] for r in rs), 1),
               median_landmark_px=round(statistics.median(r["landmark_median_px"] for r in rs), 1))
    if md:
        print("| {variant} | {views} | {median_mtre_mm} | {gfr:.0f} % | {u2:.0f} % | {median_pnp_mm} | {median_landmark_px} |".format(
            gfr=100 * out["gfr_10mm"], u2=100 * out["under_2mm"], **out))
    else:
        print(json.dumps(out))
