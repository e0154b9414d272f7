#!/usr/bin/env python3
"""Times OpenCV's PnP on the reference problems exactly as shared/tools/make_pnp_refs.py solves them
(USAC with MAGSAC scoring and sigma local optimisation, and classic RANSAC + EPnP; threshold 4 px,
1000 iterations, confidence 0.999, one thread), and optionally rayemb-pnp's example on the same
machine in the same run, alternating rounds so that both see the same load.

Not part of CI (it needs opencv-python-headless and numpy):

    python3 -m venv /tmp/cvenv && /tmp/cvenv/bin/pip install opencv-python-headless numpy
    cargo build --release --example pnp_reference
    /tmp/cvenv/bin/python scripts/opencv_pnp_timing.py tests/fixtures/pnp \
        --ours target/release/examples/pnp_reference --rounds 3

Prints one JSON line per case (OpenCV's median ms over the rounds' medians, its mTRE, and ours when
--ours is given) and a summary line last.
"""
import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

cv2.setNumThreads(1)


def rodrigues(v):
    return cv2.Rodrigues(np.asarray(v, float).reshape(3, 1))[0]


def mtre(rv, tv, rg, tg, x):
    r = rodrigues(rv)
    return float(np.linalg.norm((x @ r.T + tv.ravel()) - (x @ rg.T + tg), axis=1).mean())


def usac(x3, x2, k):
    p = cv2.UsacParams()
    p.confidence = 0.999
    p.maxIterations = 1000
    p.threshold = 4.0
    p.sampler = cv2.SAMPLING_UNIFORM
    p.score = cv2.SCORE_METHOD_MAGSAC
    p.loMethod = cv2.LOCAL_OPTIM_SIGMA
    p.loIterations = 10
    p.loSampleSize = 50
    r = cv2.solvePnPRansac(x3, x2, k, np.zeros(4), params=p)
    return r[0], r[2], r[3]


def ransac(x3, x2, k):
    ok, rv, tv, _ = cv2.solvePnPRansac(x3, x2, k, None, iterationsCount=1000, reprojectionError=4.0,
                                       confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
    return ok, rv, tv


def time_case(d, repeats):
    x3 = np.load(d / "points3d.npy")
    x2 = np.load(d / "points2d.npy")
    meta = json.loads((d / "case.json").read_text())
    k = np.array(meta["K"])
    rg, tg = np.array(meta["R_true"]), np.array(meta["t_true"])
    out = {}
    for name, fn in (("usac_magsac", usac), ("ransac_epnp", ransac)):
        times, err = [], None
        for _ in range(repeats):
            t0 = time.perf_counter()
            ok, rv, tv = fn(x3, x2, k)
            times.append((time.perf_counter() - t0) * 1e3)
            err = mtre(rv, tv, rg, tg, x3) if ok else None
        out[name] = (float(np.median(times)), err)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dir", type=Path)
    ap.add_argument("--repeats", type=int, default=5, help="solves per case and round; the median counts")
    ap.add_argument("--rounds", type=int, default=1, help="alternating rounds of OpenCV and ours")
    ap.add_argument("--ours", type=Path, help="the pnp_reference example binary, to time in the same run")
    args = ap.parse_args()
    cases = sorted(p for p in args.dir.iterdir() if (p / "case.json").is_file())
    cv_ms = {c.name: {"usac_magsac": [], "ransac_epnp": []} for c in cases}
    cv_err = {}
    ours = {c.name: [] for c in cases}
    ours_line = {}
    for _ in range(args.rounds):
        for c in cases:
            res = time_case(c, args.repeats)
            for name, (ms, err) in res.items():
                cv_ms[c.name][name].append(ms)
                cv_err[(c.name, name)] = err
        if args.ours:
            run = subprocess.run([str(args.ours), str(args.dir), "--repeats", str(args.repeats)],
                                 check=True, capture_output=True, text=True)
            for line in run.stdout.splitlines():
                rec = json.loads(line)
                if "case" in rec:
                    ours[rec["case"]].append(rec["ms"])
                    ours_line[rec["case"]] = rec
    med = lambda v: float(np.median(v)) if v else None
    usac_all, ransac_all, ours_all = [], [], []
    for c in cases:
        rec = {"case": c.name,
               "opencv_usac_ms": med(cv_ms[c.name]["usac_magsac"]),
               "opencv_usac_mtre_mm": cv_err[(c.name, "usac_magsac")],
               "opencv_ransac_ms": med(cv_ms[c.name]["ransac_epnp"]),
               "opencv_ransac_mtre_mm": cv_err[(c.name, "ransac_epnp")]}
        usac_all.append(rec["opencv_usac_ms"])
        ransac_all.append(rec["opencv_ransac_ms"])
        if args.ours:
            rec["ours_ms"] = med(ours[c.name])
            rec["ours_mtre_mm"] = ours_line[c.name]["mtre_mm"]
            ours_all.append(rec["ours_ms"])
        print(json.dumps(rec))
    summary = {"summary": True, "cases": len(cases), "rounds": args.rounds, "repeats": args.repeats,
               "opencv_version": cv2.__version__,
               "opencv_usac_median_ms": med(usac_all), "opencv_ransac_median_ms": med(ransac_all)}
    if args.ours:
        summary["ours_median_ms"] = med(ours_all)
        summary["cases_ours_faster_than_usac"] = int(sum(o <= u for o, u in zip(ours_all, usac_all)))
    print(json.dumps(summary))


if __name__ == "__main__":
    sys.exit(main())
