"""Strecha `.camera` files (the EPFL multi-view benchmark: fountain-P11, Herz-Jesus-P8, ...).

Expected layout (the .camera files may also sit in DATA itself or beside the images)::

    DATA/
      images/0000.jpg, ...
      gt_dense_cameras/0000.jpg.camera, ...   one per image, named after it

A .camera file has 9 lines: K (3 lines), radial distortion (1 line, must be 0 0 0), R (3 lines,
camera-to-world: its columns are the camera's x, y, z axes in the world, OpenCV axes), the camera centre C
(1 line, world units: metres) and "width height". The scene stores R_w2c = R^T, t = -R^T C, with R
first projected onto the nearest rotation (the files round to 6 digits).
Camera files whose image is missing are skipped and counted.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from langsurf.errors import LangsurfError
from langsurf.formats.scene import Camera, PosedImage
from langsurf.importers import ImportedScene, camera_index, is_near_rotation, nearest_rotation

SUFFIX = ".camera"
CAMERA_FOLDERS = ("gt_dense_cameras", "cameras", "images", ".")


def camera_files(data_dir: Path) -> list[Path]:
    """The .camera files of the first folder that has any (in the order of CAMERA_FOLDERS)."""
    for folder in CAMERA_FOLDERS:
        found = sorted((data_dir / folder).glob(f"*{SUFFIX}"))
        if found:
            return found
    return []


def image_for(data_dir: Path, camera_file: Path) -> Path | None:
    name = camera_file.name[: -len(SUFFIX)]
    return next((p for p in (data_dir / "images" / name, camera_file.parent / name) if p.is_file()), None)


def input_files(data_dir: Path) -> list[Path]:
    """The .camera files and the images that exist."""
    files = camera_files(data_dir)
    return files + [p for f in files if (p := image_for(data_dir, f)) is not None]


def parse(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, int]:
    """(K [3, 3], R_c2w [3, 3], C [3], width, height) of one .camera file."""
    try:
        rows = [line.split() for line in path.read_text().splitlines() if line.strip()]
        if len(rows) < 9:
            raise ValueError(f"{len(rows)} lines, expected 9")
        K = np.array(rows[0:3], dtype=np.float64)
        dist = np.array(rows[3], dtype=np.float64)
        R = np.array(rows[4:7], dtype=np.float64)
        C = np.array(rows[7], dtype=np.float64)
        width, height = (int(float(v)) for v in rows[8][:2])
        if K.shape != (3, 3) or R.shape != (3, 3) or C.shape != (3,):
            raise ValueError("K and R must be 3x3 and the centre 3 numbers")
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise LangsurfError(f"{path}: not a Strecha .camera file ({e})") from e
    if not is_near_rotation(R):
        raise LangsurfError(f"{path}: R is not a rotation matrix")
    R = nearest_rotation(R)  # the files round to 6 digits; the centre stays exactly the file's
    if np.any(dist != 0):
        raise LangsurfError(f"{path}: non-zero distortion {dist.tolist()} is not supported (undistort the images first)")
    if abs(K[0, 1]) > 1e-9 * abs(K[0, 0]):
        raise LangsurfError(f"{path}: K has a skew term, which a pinhole camera cannot hold")
    return K, R, C, width, height


def load(data_dir: Path, work_dir: Path) -> ImportedScene:
    """Import the .camera files of `data_dir` (see the module docstring for the layout)."""
    files = camera_files(data_dir)
    if not files:
        raise LangsurfError(f"{data_dir}: no {SUFFIX} files in {', '.join(CAMERA_FOLDERS)}")
    posed = [(f, image) for f in files if (image := image_for(data_dir, f)) is not None]
    if not posed:
        raise LangsurfError(f"{data_dir}: none of the {len(files)} {SUFFIX} files has its image in images/ or beside it")
    image_dir = posed[0][1].parent
    cameras: list[Camera] = []
    images = []
    for f, image in posed:
        if image.parent != image_dir:
            raise LangsurfError(f"{image}: all images must be in one folder ({image_dir})")
        K, R_c2w, C, width, height = parse(f)
        key = camera_index(cameras, Camera("PINHOLE", width, height, *(float(v) for v in K[[0, 1, 0, 1], [0, 1, 2, 2]])))
        R = R_c2w.T
        images.append(PosedImage(image.name, key, R, -R @ C))
    return ImportedScene("strecha", cameras, images, image_dir, skipped=len(files) - len(posed), found=len(files))
