"""Register a DiffDRR view of the example chest CT with rayemb, notebook style.

    pip install ./rayemb-py nibabel matplotlib      # and, for the DiffDRR view: pip install diffdrr==0.6.1
    python rayemb-py/examples/register.py [data/cxr.nii.gz data/mask.nii.gz]

Loads the CT and its TotalSegmentator labels with nibabel, renders a view at known C-arm
parameters with DiffDRR (rayemb's own renderer when DiffDRR is not installed), registers it with
rayemb from the image alone, prints the error and the time of each, and writes the X-ray with the
registered landmarks over it (overlay.png) when matplotlib is there.
"""

import sys
import time

import numpy as np

import rayemb

ct_path, mask_path = (sys.argv[1:3] + ["data/cxr.nii.gz", "data/mask.nii.gz"][len(sys.argv[1:3]) :])[:2]

# The CT as nibabel reads it: voxels [i, j, k] in HU and the voxel-to-world affine.
try:
    import nibabel

    img = nibabel.load(ct_path)
    ct = rayemb.Volume.from_array(np.asarray(img.get_fdata(), dtype=np.float32), img.affine)
except ImportError:
    ct = rayemb.Volume.from_nifti(ct_path)
bone = rayemb.Mask.from_nifti(mask_path, ct)
print(f"{ct}, {bone}")

# DiffDRR's C-arm parameters of the view: ZXY Euler angles (rad) and translation (mm).
rotation, translation = (0.25, -0.1, 0.05), (10.0, 850.0, -5.0)
det = rayemb.Detector(height=256, width=256, pixel_spacing=300 / 256, sdd=1020.0)
truth = rayemb.from_diffdrr(rotation, translation, ct.center)
t = time.perf_counter()
try:
    import torch
    from diffdrr.data import read
    from diffdrr.drr import DRR

    subject = read(ct_path, labelmap=mask_path, orientation="AP")
    drr = DRR(subject, sdd=1020.0, height=256, delx=300 / 256, reverse_x_axis=True)
    image = drr(torch.tensor([rotation]), torch.tensor([translation]), parameterization="euler_angles", convention="ZXY")
    xray = image[0, 0].numpy().astype(np.float32)
    renderer = "DiffDRR"
except ImportError:
    xray = rayemb.render(ct, truth, det)
    renderer = "rayemb.render (DiffDRR not installed)"
print(f"X-ray by {renderer}: {1e3 * (time.perf_counter() - t):.0f} ms")

# Once per CT: templates, bone points, refinement volumes. Then one call per X-ray.
t = time.perf_counter()
reg = rayemb.Registration(ct, bone, det)  # the embedded patient-wide encoder
print(f"prepared the CT in {time.perf_counter() - t:.1f} s")
result = reg.register(xray, intensity="line-integral")
points = reg.points()
h = np.c_[points, np.ones(len(points))]
err = np.linalg.norm((h @ result.world_to_camera.T - h @ truth.T)[:, :3], axis=1).mean()
print(f"mTRE {err:.2f} mm; stage times (ms): " + ", ".join(f"{k} {v:.0f}" for k, v in result.timings.items()))
for w in result.warnings:
    print("warning:", w)

try:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 5))
    ax.imshow(xray, cmap="gray")
    uv = result.landmarks_2d
    ax.scatter(uv[result.inliers, 0], uv[result.inliers, 1], s=3, c="red", label="PnP inliers")
    ax.set_axis_off()
    ax.legend(loc="lower right")
    fig.savefig("overlay.png", dpi=150, bbox_inches="tight")
    print("wrote overlay.png")
except ImportError:
    pass
