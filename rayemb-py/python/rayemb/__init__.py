"""rayemb: 2D/3D registration of X-rays to a CT with ray-embedding landmarks.

The Rust library behind it (https://github.com/rayemb/rayemb) does the work; this package is its
Python face. Arrays are numpy: volumes ``[i, j, k]`` as nibabel gives them, images
``[row, column]``, poses 4 x 4 float64 matrices (CT world -> camera, mm).

>>> import rayemb
>>> ct, bone = rayemb.phantom()
>>> det = rayemb.Detector(height=128, width=128, pixel_spacing=300 / 128, sdd=1020.0)
"""

from ._rayemb import (
    Detector,
    Mask,
    RayembError,
    Registration,
    Result,
    Volume,
    __version__,
    from_diffdrr,
    from_diffdrr_matrix,
    phantom,
    render,
    to_diffdrr,
    to_diffdrr_matrix,
)

__all__ = [
    "Detector",
    "Mask",
    "RayembError",
    "Registration",
    "Result",
    "Volume",
    "__version__",
    "from_diffdrr",
    "from_diffdrr_matrix",
    "phantom",
    "render",
    "to_diffdrr",
    "to_diffdrr_matrix",
]
