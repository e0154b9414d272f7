"""The package against the command on the example CT: one prepared CT (`rayemb prepare`), the
first eight eval-dev views as npy files, each registered by `rayemb register --prepared` and by
`rayemb.Registration.load_prepared(...).register` in one Python process, in turns (which goes
first alternates). Prints per view whether the poses are identical, the command's registration
time (the sum of its JSON's stage times; reading the file and finding the field of view come
before them) and the package's (the sum of the same stage times, and the whole call, which also
copies the array and finds the field of view), and their medians.

    python results/python-2026-12-24/parity.py target/release/rayemb ../shared > results/python-2026-12-24/parity.txt
"""

import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import rayemb

cli, shared = sys.argv[1], Path(sys.argv[2])
views = sorted((shared / "eval-dev").glob("case*"))[:8]
meta = json.loads((views[0] / "case.json").read_text())
spacing = meta["pixel_spacing_mm"][0]
with tempfile.TemporaryDirectory() as d:
    prepared = Path(d) / "cxr.prepared.safetensors"
    subprocess.run(
        [cli, "prepare", "--ct", str(shared / "data/cxr.nii.gz"), "--mask", str(shared / "data/mask.nii.gz"),
         "--detector-size", f"{meta['height']},{meta['width']}", "--sdd", str(meta["sdd_mm"]),
         "--pixel-spacing", str(spacing), "--out", str(prepared)],
        check=True, capture_output=True,
    )
    det = rayemb.Detector(meta["height"], meta["width"], spacing, meta["sdd_mm"])
    reg = rayemb.Registration.load_prepared(prepared, detector=det)
    cli_ms, py_ms, call_ms, same = [], [], [], 0

    def command(image):
        out = subprocess.run(
            [cli, "register", "--prepared", str(prepared), "--xray", str(image), "--sdd", str(meta["sdd_mm"]),
             "--pixel-spacing", str(spacing), "--intensity", "line-integral"],
            check=True, capture_output=True, text=True,
        )
        return json.loads(out.stdout)

    def package(image):
        xray = np.load(image).astype(np.float32)
        t = time.perf_counter()
        r = reg.register(xray, intensity="line-integral")
        return r, 1e3 * (time.perf_counter() - t)

    for i, v in enumerate(views):
        image = v / "image.npy"
        if i % 2 == 0:
            j = command(image)
            r, call = package(image)
        else:
            r, call = package(image)
            j = command(image)
        c = sum(j["timings_ms"]["register"].values())
        p = sum(v for k, v in r.timings.items() if k != "total")
        identical = np.array_equal(np.array(j["world_to_camera"]), r.world_to_camera)
        same += identical
        cli_ms.append(c)
        py_ms.append(p)
        call_ms.append(call)
        print(f"{v.name}: command {c:.0f} ms, package {p:.0f} ms (the call {call:.0f} ms), poses identical: {identical}")
    mc, mp, ml = statistics.median(cli_ms), statistics.median(py_ms), statistics.median(call_ms)
    print(
        f"median: command {mc:.0f} ms, package {mp:.0f} ms (ratio {mp / mc:.3f}), the call {ml:.0f} ms "
        f"(ratio {ml / mc:.3f}); identical poses {same} of {len(views)}"
    )
