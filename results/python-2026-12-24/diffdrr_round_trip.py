"""DiffDRR 0.6.1's stored DRRs of the downsampled chest CT (tests/fixtures/drr-small) against
rayemb.render at the pose rayemb.from_diffdrr gives for each case's C-arm parameters, and
rayemb.to_diffdrr of that pose against the parameters: per case the NCC and the largest
parameter gaps.

    python results/python-2026-12-24/diffdrr_round_trip.py > results/python-2026-12-24/diffdrr_round_trip.txt
"""

import json
from pathlib import Path

import numpy as np

import rayemb

fixtures = Path(__file__).resolve().parents[2] / "tests" / "fixtures" / "drr-small"
volume = json.loads((fixtures / "volume.json").read_text())
ct = rayemb.Volume.from_nifti(fixtures / "ct_small.nii.gz").with_affine(np.array(volume["voxel_to_world"]))
for case in sorted(p for p in fixtures.iterdir() if (p / "case.json").is_file()):
    meta = json.loads((case / "case.json").read_text())
    pose = rayemb.from_diffdrr(tuple(meta["euler_zxy_rad"]), tuple(meta["translation_mm"]), ct.center)
    det = rayemb.Detector(meta["height"], meta["width"], (meta["delx"], meta["dely"]), meta["sdd"])
    ours = rayemb.render(ct, pose, det)
    theirs = np.load(case / "drr.npy").astype(np.float32).reshape(ours.shape)
    if not meta["reverse_x_axis"]:
        theirs = theirs[:, ::-1]
    a, b = ours - ours.mean(), theirs - theirs.mean()
    ncc = float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))
    rotation, translation = rayemb.to_diffdrr(pose, ct.center)
    dr = np.abs(np.subtract(rotation, meta["euler_zxy_rad"])).max()
    dt = np.abs(np.subtract(translation, meta["translation_mm"])).max()
    print(f"{case.name}: reverse_x_axis {meta['reverse_x_axis']}, NCC {ncc:.6f}, to_diffdrr gap {dr:.1e} rad, {dt:.1e} mm")
