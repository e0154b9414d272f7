#!/usr/bin/env python3
"""Per set and record folder: median, 95th percentile mTRE, GFR@10mm, share under 2 mm, and
PnP's median mTRE, depth error (signed and absolute) and landmark spread (found over true).
Usage: summary.py SET[,SET...] DIR...   (DIR/SET.jsonl: register_eval records)"""
import json, os, statistics as st, sys

for s in sys.argv[1].split(","):
    for d in sys.argv[2:]:
        try:
            rows = [json.loads(l) for l in open(f"{d}/{s}.jsonl") if l.startswith("{")]
        except FileNotFoundError:
            continue
        rows = [r for r in rows if "case" in r]
        m = sorted(r.get("mtre_mm", float("inf")) for r in rows)
        p = [r.get("mtre_pnp_mm", float("inf")) for r in rows]
        dep = [r["pnp_depth_err_mm"] for r in rows if "pnp_depth_err_mm" in r]
        sc = [r["landmark_scale"] for r in rows if r.get("landmark_scale")]
        n = len(m)
        print(f"{s:20s} {os.path.basename(d.rstrip('/')):15s} mTRE {st.median(m):5.2f} / p95 {m[int(0.95 * (n - 1))]:6.2f} mm, "
              f"GFR {100 * sum(x > 10 for x in m) / n:3.0f} %, under 2 mm {100 * sum(x < 2 for x in m) / n:3.0f} % | "
              f"PnP {st.median(p):5.1f} mm, depth {st.median(dep):+5.1f} (|{st.median(abs(x) for x in dep):.1f}|) mm, "
              f"spread {st.median(sc):.3f}")
