"""Type hints of the rayemb package (the ``rayemb._rayemb`` extension)."""

from os import PathLike
from typing import Any, Optional, Tuple, Union

import numpy as np
import numpy.typing as npt

__version__: str

_Path = Union[str, PathLike]
_Vec3 = Tuple[float, float, float]

class RayembError(Exception):
    """An error of rayemb, with its message."""

class Volume:
    """A CT volume in Hounsfield units with its voxel-to-world affine (CT world, mm)."""

    @staticmethod
    def from_nifti(path: _Path) -> "Volume": ...
    @staticmethod
    def from_dicom(path: _Path) -> "Volume": ...
    @staticmethod
    def from_array(hu: npt.NDArray[np.float32], affine: npt.NDArray[np.float64]) -> "Volume": ...
    @property
    def shape(self) -> Tuple[int, int, int]: ...
    @property
    def affine(self) -> npt.NDArray[np.float64]: ...
    @property
    def center(self) -> _Vec3: ...
    def to_array(self) -> npt.NDArray[np.float32]: ...
    def with_affine(self, affine: npt.NDArray[np.float64]) -> "Volume": ...

class Mask:
    """A bone mask on a CT's grid."""

    @staticmethod
    def from_nifti(path: _Path, ct: Volume) -> "Mask": ...
    @staticmethod
    def from_hu(ct: Volume, threshold_hu: float) -> "Mask": ...
    def count(self) -> int: ...

class Detector:
    """A C-arm's detector: pixels, spacing (mm), source-to-detector distance (mm), principal point (px)."""

    def __init__(
        self,
        height: int,
        width: int,
        pixel_spacing: Union[float, Tuple[float, float]],
        sdd: float,
        principal_point: Optional[Tuple[float, float]] = None,
    ) -> None: ...
    @property
    def shape(self) -> Tuple[int, int]: ...
    @property
    def intrinsics(self) -> npt.NDArray[np.float64]: ...

class Result:
    """What a registration found."""

    @property
    def world_to_camera(self) -> npt.NDArray[np.float64]: ...
    @property
    def pnp_world_to_camera(self) -> npt.NDArray[np.float64]: ...
    @property
    def landmarks_2d(self) -> npt.NDArray[np.float64]: ...
    @property
    def landmarks_3d(self) -> npt.NDArray[np.float64]: ...
    @property
    def similarity(self) -> npt.NDArray[np.float32]: ...
    @property
    def inliers(self) -> npt.NDArray[np.bool_]: ...
    @property
    def agreement(self) -> float: ...
    @property
    def check_similarity(self) -> Optional[float]: ...
    @property
    def check_drop(self) -> Optional[float]: ...
    @property
    def warnings(self) -> list[str]: ...
    @property
    def timings(self) -> dict[str, float]: ...

class Registration:
    """Registration against one CT: prepared once, then one pose per X-ray."""

    def __init__(
        self,
        ct: Volume,
        bone: Mask,
        detector: Detector,
        weights: Optional[_Path] = None,
        config: Optional[Union[str, dict[str, Any]]] = None,
    ) -> None: ...
    @staticmethod
    def load_prepared(
        path: _Path, detector: Optional[Detector] = None, weights: Optional[_Path] = None
    ) -> "Registration": ...
    def save_prepared(self, path: _Path) -> None: ...
    def register(
        self,
        xray: npt.NDArray[np.float32],
        intensity: str = "raw",
        fov: Union[None, str, Tuple[float, float, float], npt.NDArray[Any]] = None,
    ) -> Result: ...
    def points(self) -> npt.NDArray[np.float64]: ...
    @property
    def detector(self) -> Detector: ...

def render(
    ct: Volume, world_to_camera: npt.NDArray[np.float64], detector: Detector, bone_multiplier: float = 1.0
) -> npt.NDArray[np.float32]: ...
def to_diffdrr(world_to_camera: npt.NDArray[np.float64], volume_center: _Vec3) -> Tuple[_Vec3, _Vec3]: ...
def from_diffdrr(rotation: _Vec3, translation: _Vec3, volume_center: _Vec3) -> npt.NDArray[np.float64]: ...
def phantom(seed: int = 0) -> Tuple[Volume, Mask]: ...
