"""The Python package end to end: the phantom registered from a DRR, the result's arrays, the
prepared CT round trip, DiffDRR's conventions against DiffDRR 0.6.1's own DRRs
(tests/fixtures/drr-small), the GIL released in registration, parity with the command, and
bad input as RayembError."""

import json
import os
import subprocess
import tempfile
import threading
from pathlib import Path

import numpy as np
import pytest

import rayemb

REPO = Path(__file__).resolve().parents[2]
WEIGHTS = REPO / "weights" / "phantoms.safetensors"
# A coarse template grid and fewer points than the paper's keep the tests quick.
CONFIG = {
    "templates": {
        "lao_rao": [-0.7853981633974483, 0.7853981633974483],
        "cra_cau": [-0.39269908169872414, 0.39269908169872414],
        "lao_rao_steps": 6,
        "cra_cau_steps": 6,
        "source_to_isocenter": 850.0,
    },
    "points": 600,
}


def mtre(points, a, b):
    """Mean distance (mm) between the points mapped by poses a and b."""
    h = np.c_[points, np.ones(len(points))]
    return float(np.linalg.norm((h @ a.T - h @ b.T)[:, :3], axis=1).mean())


@pytest.fixture(scope="module")
def scene():
    ct, bone = rayemb.phantom()
    det = rayemb.Detector(height=128, width=128, pixel_spacing=300 / 128, sdd=1020.0)
    reg = rayemb.Registration(ct, bone, det, weights=WEIGHTS, config=CONFIG)
    truth = rayemb.from_diffdrr((0.3, -0.1, 0.05), (4.0, 880.0, -3.0), ct.center)
    xray = rayemb.render(ct, truth, det, bone_multiplier=2.0)
    return ct, bone, det, reg, truth, xray


def test_a_phantom_xray_registers(scene):
    ct, _, det, reg, truth, xray = scene
    assert xray.shape == (128, 128) and xray.dtype == np.float32
    r = reg.register(xray, intensity="line-integral")
    err = mtre(reg.points(), truth, r.world_to_camera)
    err_pnp = mtre(reg.points(), truth, r.pnp_world_to_camera)
    assert err < 2.0, f"mTRE {err:.2f} mm (PnP {err_pnp:.2f} mm)"
    n = len(r.landmarks_2d)
    assert 300 < n <= 600
    assert r.landmarks_3d.shape == (n, 3) and r.similarity.shape == (n,)
    assert r.inliers.dtype == np.bool_ and r.inliers.sum() > 100
    assert r.world_to_camera.shape == (4, 4) and np.allclose(r.world_to_camera[3], [0, 0, 0, 1])
    assert r.warnings == [] and r.agreement > 0.5 and r.check_drop > 0.0
    aligned, tiles = r.alignment
    assert tiles >= 4 and aligned >= tiles / 2
    assert set(r.timings) == {"input", "landmarks", "pnp", "refine", "check", "total"}
    # A landmark's 3D point projects near its 2D landmark at the true pose (inliers mostly).
    k = det.intrinsics
    cam = np.c_[r.landmarks_3d, np.ones(n)] @ truth.T
    uv = (cam[:, :3] @ k.T)[:, :2] / cam[:, 2:3]
    assert np.median(np.linalg.norm(uv - r.landmarks_2d, axis=1)) < 3.0


def test_a_prepared_ct_gives_the_same_pose(scene):
    _, _, det, reg, _, xray = scene
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "phantom.prepared.safetensors"
        reg.save_prepared(path)
        assert path.stat().st_size > 0 and os.listdir(d) == [path.name]
        again = rayemb.Registration.load_prepared(path, detector=det, weights=WEIGHTS)
    a = reg.register(xray, intensity="line-integral", fov="full")
    b = again.register(xray, intensity="line-integral", fov="full")
    assert np.array_equal(a.world_to_camera, b.world_to_camera)


def test_registration_releases_the_gil_and_gives_the_same_pose_on_threads(scene):
    _, _, _, reg, _, xray = scene
    alone = reg.register(xray, intensity="line-integral").world_to_camera
    found = [None, None]

    def run(i):
        found[i] = reg.register(xray, intensity="line-integral").world_to_camera

    threads = [threading.Thread(target=run, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    # The main thread runs Python while both register: it could not if they held the GIL.
    ticks = 0
    while any(t.is_alive() for t in threads):
        ticks += 1
        threads[0].join(0.01)
    for t in threads:
        t.join()
    assert ticks > 3
    assert all(np.array_equal(f, alone) for f in found)


def test_volumes_round_trip_through_numpy(scene):
    ct = scene[0]
    a = ct.to_array()
    assert a.shape == ct.shape and a.dtype == np.float32
    again = rayemb.Volume.from_array(a, ct.affine)
    assert np.array_equal(again.to_array(), a) and np.array_equal(again.affine, ct.affine)
    assert again.center == ct.center
    # nibabel's axis order: a[i, j, k] is voxel (i, j, k).
    i, j, k = 3, 5, 7
    shifted = ct.with_affine(np.diag([2.0, 2.0, 2.0, 1.0]))
    assert shifted.center == ((ct.shape[0] - 1), (ct.shape[1] - 1), (ct.shape[2] - 1))
    assert a[i, j, k] == again.to_array()[i, j, k]
    bone = rayemb.Mask.from_hu(ct, 250.0)
    assert bone.count() == int((a >= 250.0).sum())


def test_diffdrr_parameters_render_diffdrrs_own_drrs():
    """DiffDRR 0.6.1's DRRs of the small chest CT at its recorded C-arm parameters against
    rayemb.render at the pose from_diffdrr gives, and to_diffdrr as its inverse."""
    fixtures = REPO / "tests" / "fixtures" / "drr-small"
    volume = json.loads((fixtures / "volume.json").read_text())
    ct = rayemb.Volume.from_nifti(fixtures / "ct_small.nii.gz").with_affine(np.array(volume["voxel_to_world"]))
    cases = sorted(p for p in fixtures.iterdir() if (p / "case.json").is_file())
    assert len(cases) >= 5
    for case in cases:
        meta = json.loads((case / "case.json").read_text())
        if not meta["reverse_x_axis"]:
            continue
        pose = rayemb.from_diffdrr(tuple(meta["euler_zxy_rad"]), tuple(meta["translation_mm"]), ct.center)
        det = rayemb.Detector(meta["height"], meta["width"], (meta["delx"], meta["dely"]), meta["sdd"])
        ours = rayemb.render(ct, pose, det)
        theirs = np.load(case / "drr.npy").astype(np.float32).reshape(ours.shape)
        a, b = ours - ours.mean(), theirs - theirs.mean()
        ncc = float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))
        assert ncc >= 0.999, f"{case.name}: NCC {ncc:.5f}"
        rotation, translation = rayemb.to_diffdrr(pose, ct.center)
        assert np.allclose(rotation, meta["euler_zxy_rad"], atol=1e-9), case.name
        assert np.allclose(translation, meta["translation_mm"], atol=1e-6), case.name
        # DiffDRR's pose matrix (its RigidTransform, camera -> world) of the same view, both ways.
        c2w = np.array(meta["camera_to_world"])
        assert np.allclose(rayemb.to_diffdrr_matrix(pose), c2w, atol=1e-4), case.name
        from_matrix = rayemb.from_diffdrr_matrix(c2w)
        assert np.allclose(from_matrix, pose, atol=1e-4), case.name
        again = rayemb.render(ct, from_matrix, det)
        c = again - again.mean()
        assert float((c * b).sum() / np.sqrt((c * c).sum() * (b * b).sum())) >= 0.999, case.name


def test_bad_input_is_a_rayemb_error_with_the_message(scene):
    _, _, _, reg, _, xray = scene
    with pytest.raises(rayemb.RayembError, match="64 x 64"):
        reg.register(np.ones((64, 64), np.float32), intensity="line-integral", fov="full")
    with pytest.raises(rayemb.RayembError, match="air level"):
        reg.register(np.zeros((128, 128), np.float32))
    nan = xray.copy()
    nan[3, 4] = np.nan
    with pytest.raises(rayemb.RayembError, match="finite"):
        reg.register(nan, intensity="line-integral", fov="full")
    with pytest.raises(rayemb.RayembError, match="intensity"):
        reg.register(xray, intensity="log")
    with pytest.raises(rayemb.RayembError, match="missing.nii"):
        rayemb.Volume.from_nifti("missing.nii")
    with pytest.raises(rayemb.RayembError):
        rayemb.Detector(0, 128, 1.0, 1020.0)
    with pytest.raises(rayemb.RayembError, match="4 x 4"):
        rayemb.render(scene[0], np.eye(3), scene[2])
    with pytest.raises(rayemb.RayembError, match="config"):
        rayemb.Registration(scene[0], scene[1], scene[2], weights=WEIGHTS, config={"points": "many"})
    with pytest.raises(rayemb.RayembError, match="weights"):
        rayemb.Registration(scene[0], scene[1], scene[2], weights="missing.safetensors")


def test_the_same_pose_as_the_command():
    """The command on a prepared CT and an npy X-ray, and the package on the same files: the same
    pose, bit for bit. The command is `RAYEMB_CLI` (CI builds it); without it the test is skipped."""
    cli = os.environ.get("RAYEMB_CLI")
    if not cli:
        pytest.skip("set RAYEMB_CLI to the rayemb command (CI does) to compare with it")
    ct, bone = rayemb.phantom()
    det = rayemb.Detector(height=128, width=128, pixel_spacing=300 / 128, sdd=1020.0)
    reg = rayemb.Registration(ct, bone, det, weights=WEIGHTS, config=CONFIG)
    truth = rayemb.from_diffdrr((-0.2, 0.15, 0.0), (0.0, 860.0, 5.0), ct.center)
    xray = rayemb.render(ct, truth, det, bone_multiplier=2.0)
    with tempfile.TemporaryDirectory() as d:
        prepared, image = Path(d) / "p.safetensors", Path(d) / "x.npy"
        reg.save_prepared(prepared)
        np.save(image, xray)
        out = subprocess.run(
            [cli, "register", "--prepared", str(prepared), "--weights", str(WEIGHTS), "--xray", str(image),
             "--sdd", "1020", "--pixel-spacing", str(300 / 128), "--intensity", "line-integral"],
            check=True, capture_output=True, text=True,
        )
        from_cli = np.array(json.loads(out.stdout)["world_to_camera"])
        again = rayemb.Registration.load_prepared(prepared, detector=det, weights=WEIGHTS)
        ours = again.register(np.load(image), intensity="line-integral").world_to_camera
    assert np.array_equal(ours, from_cli), f"{ours} != {from_cli}"


def test_a_dicom_series_reads_as_its_nifti_conversion():
    """The Visible Human slices of ../shared/data/dicom-vhf (CI has them) against vhf.nii.gz,
    whose slices 60-79 they are."""
    shared = Path(os.environ.get("SHARED", REPO.parent / "shared")) / "data"
    if not (shared / "dicom-vhf").is_dir():
        pytest.skip(f"needs {shared / 'dicom-vhf'} (CI has it)")
    series = rayemb.Volume.from_dicom(shared / "dicom-vhf")
    full = rayemb.Volume.from_nifti(shared / "vhf.nii.gz")
    a, b = series.to_array(), full.to_array()
    assert a.shape[:2] == b.shape[:2] and a.shape[2] == 20
    assert np.array_equal(a, b[:, :, 60:80])
