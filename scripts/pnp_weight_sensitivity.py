#!/usr/bin/env python3
"""How much single correspondences decide issue 4's per-case targets.

Re-implements rayemb-pnp's maximum-likelihood final fit in numpy (EM over a 2D Gaussian inlier
model truncated at the threshold and outliers uniform over the observations' bounding box,
alternating with weighted Gauss-Newton on the pose), started from the true pose so that the sampler
plays no part, then changes one correspondence's weight at a time in the converged fit and prints
the mTRE as a fraction of the target (1.1 x OpenCV USAC-MAGSAC's mTRE + 0.1 mm).

Not part of CI (needs numpy):

    python3 scripts/pnp_weight_sensitivity.py tests/fixtures/pnp

Prints one JSON line per (case, point, weight factor).
"""
import argparse
import json
import os

import numpy as np


def hat(w):
    return np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])


def exp_so3(w):
    th = np.linalg.norm(w)
    if th < 1e-12:
        return np.eye(3) + hat(w)
    k = hat(w / th)
    return np.eye(3) + np.sin(th) * k + (1 - np.cos(th)) * k @ k


def project(K, R, T, X):
    P = X @ R.T + T
    q = P @ K.T
    return q[:, :2] / q[:, 2:], P


def weighted_fit(K, R, T, X, x, w, iters):
    """Weighted Gauss-Newton on the reprojection error, left se(3) perturbations."""
    fx, fy = K[0, 0], K[1, 1]
    for _ in range(iters):
        p, P = project(K, R, T, X)
        e = p - x
        Z = P[:, 2]
        dP = np.zeros((len(X), 2, 3))
        dP[:, 0, 0] = fx / Z
        dP[:, 0, 2] = -fx * P[:, 0] / Z**2
        dP[:, 1, 1] = fy / Z
        dP[:, 1, 2] = -fy * P[:, 1] / Z**2
        J = np.concatenate([np.einsum("nij,njk->nik", dP, -np.stack([hat(q) for q in P])), dP], axis=2)
        A = np.einsum("n,nij,nik->jk", w, J, J)
        b = np.einsum("n,nij,ni->j", w, J, e)
        d = -np.linalg.solve(A, b)
        dR = exp_so3(d[:3])
        R, T = dR @ R, dR @ T + d[3:]
    return R, T


def mtre(R, T, Rt, Tt, X):
    return float(np.mean(np.linalg.norm((X @ R.T + T) - (X @ Rt.T + Tt), axis=1)))


def em_fit(K, Rt, Tt, X, x, threshold):
    sigma, pi, R, T = 3.0, 0.5, Rt, Tt
    area = np.ptp(x[:, 0]) * np.ptp(x[:, 1])
    for _ in range(25):
        r = np.linalg.norm(project(K, R, T, X)[0] - x, axis=1)
        g = pi * np.exp(-(r**2) / (2 * sigma**2)) / (2 * np.pi * sigma**2)
        w = np.where(r < threshold, g / (g + (1 - pi) / area), 0.0)
        pi = w.sum() / len(x)
        sigma = np.sqrt((w * r**2).sum() / (2 * w.sum()))
        R, T = weighted_fit(K, R, T, X, x, w, 5)
    r = np.linalg.norm(project(K, R, T, X)[0] - x, axis=1)
    return R, T, r, sigma, w


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dir")
    ap.add_argument("--threshold-px", type=float, default=10.0)
    ap.add_argument("--per-case", type=int, default=3, help="correspondences per case, largest residual within the threshold first")
    args = ap.parse_args()
    for name in sorted(d for d in os.listdir(args.dir) if d.startswith("case")):
        d = os.path.join(args.dir, name)
        c = json.load(open(os.path.join(d, "case.json")))
        X, x = np.load(os.path.join(d, "points3d.npy")), np.load(os.path.join(d, "points2d.npy"))
        truth = np.load(os.path.join(d, "inlier_truth.npy"))
        K, Rt, Tt = np.array(c["K"]), np.array(c["R_true"]), np.array(c["t_true"]).reshape(3)
        target = 1.1 * c["results"]["opencv_usac_magsac"]["mtre_mm"] + 0.1
        R, T, r, sigma, w = em_fit(K, Rt, Tt, X, x, args.threshold_px)
        inside = np.where(w > 0)[0]
        for i in inside[np.argsort(-r[inside])][: args.per_case]:
            for factor in (1.0, 0.5, 0.0):
                w2 = w.copy()
                w2[i] *= factor
                R2, T2 = weighted_fit(K, R, T, X, x, w2, 10)
                print(json.dumps({
                    "case": name, "point": int(i), "true_inlier": bool(truth[i]),
                    "residual_sigmas": round(float(r[i] / sigma), 3), "weight": round(float(w[i]), 3),
                    "factor": factor, "mtre_over_target": round(mtre(R2, T2, Rt, Tt, X) / target, 3),
                }))


if __name__ == "__main__":
    main()
