"""Importers of existing camera poses: one module per input format, each returning an `ImportedScene`.

- `colmap_model`: a COLMAP model (binary or text) in `DATA/sparse/0` or `DATA/sparse`.
- `transforms_json`: nerfstudio / instant-ngp `DATA/transforms.json` (camera-to-world, OpenGL axes), or a
  Blender scene's `DATA/transforms_train.json`.
- `strecha`: Strecha `.camera` files (camera-to-world rotation, centre, K), as in the EPFL multi-view benchmark.

Every importer returns world-to-camera poses in the OpenCV/COLMAP convention and undistorted (pinhole)
cameras: where the source has lens distortion, the importer writes undistorted images under
`work_dir/undistorted/images` and points `image_dir` there; the colmap stage moves that folder into DATA.
Each module also has `input_files(data_dir)`: the files an import reads (pose files and images), whose
digests decide whether an existing scene.h5 is up to date.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from langsurf.formats.common import file_digest
from langsurf.formats.scene import Camera, PosedImage

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp")


@dataclass
class ImportedScene:
    """What every importer returns (the shape of nerfstudio's dataparser outputs)."""

    source: str  # "colmap", "transforms" or "strecha"
    cameras: list[Camera]  # pinhole (PINHOLE or SIMPLE_PINHOLE)
    images: list[PosedImage]  # world-to-camera, OpenCV axes; names relative to image_dir
    image_dir: Path  # absolute: inside DATA, or inside the importer's work_dir when it undistorted
    points_xyz: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # [P, 3]
    points_rgb: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.uint8))  # [P, 3]
    points_error: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))  # [P] px
    skipped: int = 0  # posed frames whose image file is missing
    found: int = 0  # posed frames in the source, skipped ones included
    mean_reprojection_error: float = float("nan")  # px, over all observations of the points
    notes: list[str] = field(default_factory=list)  # what the import did not use or changed, one sentence each


def is_image(path: Path) -> bool:
    return path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES and not path.name.startswith(".")


def digest_files(paths: Iterable[Path], root: Path, digest: Callable[[Path], str] = file_digest) -> str:
    """One sha256 over the names (relative to root) and contents of some files, independent of their order.

    `digest` gives one file's sha256 (a caller that needs them again passes a cached one)."""
    h = hashlib.sha256()
    for name, p in sorted((Path(os.path.relpath(p, root)).as_posix(), p) for p in paths):
        h.update(f"{name}\0{digest(p)}\n".encode())
    return h.hexdigest()


def camera_index(cameras: list[Camera], camera: Camera) -> int:
    """Index of an identical camera in `cameras`, appending `camera` if there is none."""
    for k, c in enumerate(cameras):
        same = (c.model, c.width, c.height, c.fx, c.fy, c.cx, c.cy) == (camera.model, camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy)
        if same and np.array_equal(c.distortion, camera.distortion):
            return k
    cameras.append(camera)
    return len(cameras) - 1


def is_near_rotation(m: np.ndarray, tol: float = 1e-4) -> bool:
    return bool(np.abs(m @ m.T - np.eye(3)).max() <= tol and np.linalg.det(m) > 0)


def nearest_rotation(m: np.ndarray) -> np.ndarray:
    """The rotation closest to a [3, 3] near-rotation (files rounded to ~6 digits are orthonormal only to ~1e-6)."""
    u, _, vt = np.linalg.svd(m)
    return u @ vt
