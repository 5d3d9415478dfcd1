"""nerfstudio / instant-ngp `transforms.json`.

Expected layout::

    DATA/
      transforms.json    fl_x (or camera_angle_x), [fl_y, cx, cy, w, h, k1, k2, k3, p1, p2, camera_model],
                         frames: [{file_path, transform_matrix, [per-frame intrinsics]}]
      images/            the frames' files (file_path is relative to transforms.json)

Poses: `transform_matrix` is camera-to-world with OpenGL camera axes (x right, y up, z backward). The scene
stores world-to-camera with OpenCV axes in the same world frame:
    c2w_cv = c2w_gl @ diag(1, -1, -1, 1),  R = c2w_cv[:3, :3]^T,  t = -R @ c2w_cv[:3, 3]
(the rotation part projected onto the nearest rotation first, so the camera centre is exactly the file's).
Lens distortion (OPENCV: k1 k2 p1 p2 [k3]) is removed with OpenCV into `work_dir/undistorted/images`, keeping
the image size; the new pinhole intrinsics are those of `cv2.getOptimalNewCameraMatrix(alpha=0)` (no black
borders). Frames whose image file is missing are skipped and counted.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from langsurf.errors import LangsurfError
from langsurf.formats.scene import Camera, PosedImage
from langsurf.importers import ImportedScene, camera_index, is_near_rotation, nearest_rotation

FILENAME = "transforms.json"
OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])
INTRINSIC_KEYS = ("fl_x", "fl_y", "camera_angle_x", "camera_angle_y", "cx", "cy", "w", "h", "k1", "k2", "k3", "p1", "p2", "camera_model")
SUPPORTED_MODELS = ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE")


def c2w_opengl_to_w2c_opencv(c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """[4, 4] (or [3, 4]) camera-to-world in OpenGL axes -> world-to-camera (R [3, 3], t [3]) in OpenCV axes."""
    m = np.eye(4)
    m[:3, :4] = np.asarray(c2w, dtype=np.float64)[:3, :4]
    c2w_cv = m @ OPENGL_TO_OPENCV
    R = nearest_rotation(c2w_cv[:3, :3]).T  # so that the camera centre is exactly the file's translation
    return R, -R @ c2w_cv[:3, 3]


def read_json(data_dir: Path) -> dict[str, Any]:
    path = data_dir / FILENAME
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise LangsurfError(f"{path}: not a readable JSON file ({e})") from e
    if not isinstance(meta, dict):
        raise LangsurfError(f"{path}: expected a JSON object with 'frames'")
    if "frames" not in meta:
        raise LangsurfError(f"{path}: missing key 'frames'")
    if not isinstance(meta["frames"], list):
        raise LangsurfError(f"{path}: 'frames' must be a list")
    for i, frame in enumerate(meta["frames"]):
        for key in ("file_path", "transform_matrix"):
            if not isinstance(frame, dict) or key not in frame:
                raise LangsurfError(f"{path}: frame {i} is missing key '{key}'")
    return meta


def frame_path(data_dir: Path, file_path: str) -> Path | None:
    """The image file of a frame (instant-ngp allows file_path without an extension), or None if missing."""
    p = Path(os.path.normpath(data_dir / file_path))
    candidates = [p] if p.suffix else [p, p.with_suffix(".png"), p.with_suffix(".jpg")]
    return next((c for c in candidates if c.is_file()), None)


def input_files(data_dir: Path) -> list[Path]:
    """transforms.json and the frames' image files that exist."""
    meta = read_json(data_dir)
    return [data_dir / FILENAME] + [p for f in meta["frames"] if (p := frame_path(data_dir, f["file_path"])) is not None]


def _intrinsics(path: Path, meta: dict[str, Any], frame: dict[str, Any], index: int, image: Path) -> Camera:
    """Camera of one frame (frame keys override the file's)."""
    d = {k: frame.get(k, meta.get(k)) for k in INTRINSIC_KEYS}
    model = str(d["camera_model"] or "OPENCV")
    if model not in SUPPORTED_MODELS:
        raise LangsurfError(f"{path}: camera_model {model} is not supported (supported: {', '.join(SUPPORTED_MODELS)})")
    if d["w"] is None or d["h"] is None:
        img = cv2.imread(str(image), cv2.IMREAD_UNCHANGED | cv2.IMREAD_IGNORE_ORIENTATION)
        if img is None:
            raise LangsurfError(f"{image}: unreadable image")
        d["h"], d["w"] = img.shape[:2]
    w, h = int(d["w"]), int(d["h"])
    if d["fl_x"] is None and d["camera_angle_x"] is None:
        raise LangsurfError(f"{path}: missing key 'fl_x' (or 'camera_angle_x') for frame {index}")
    for key in ("camera_angle_x", "camera_angle_y"):
        if d[key] is not None and not 0 < float(d[key]) < math.pi:
            raise LangsurfError(f"{path}: frame {index} {key} = {d[key]}: must be an angle in radians between 0 and pi")
    fx = float(d["fl_x"]) if d["fl_x"] is not None else 0.5 * w / math.tan(0.5 * float(d["camera_angle_x"]))
    if d["fl_y"] is not None:
        fy = float(d["fl_y"])
    elif d["camera_angle_y"] is not None:
        fy = 0.5 * h / math.tan(0.5 * float(d["camera_angle_y"]))
    else:
        fy = fx
    cx = float(d["cx"]) if d["cx"] is not None else w / 2.0
    cy = float(d["cy"]) if d["cy"] is not None else h / 2.0
    dist = np.array([float(d[k] or 0.0) for k in ("k1", "k2", "p1", "p2", "k3")])
    values = {"w": w, "h": h, "fl_x": fx, "fl_y": fy, "cx": cx, "cy": cy, **dict(zip(("k1", "k2", "p1", "p2", "k3"), dist))}
    for key, value in values.items():
        if not math.isfinite(value) or (key in ("w", "h", "fl_x", "fl_y") and value <= 0):
            kind = "a positive number" if key in ("w", "h", "fl_x", "fl_y") else "a finite number"
            raise LangsurfError(f"{path}: frame {index} {key} = {value}: must be {kind}")
    return Camera("OPENCV" if np.any(dist) else "PINHOLE", w, h, fx, fy, cx, cy, distortion=dist)


def load(data_dir: Path, work_dir: Path) -> ImportedScene:
    """Import `data_dir/transforms.json` (see the module docstring for the layout and the axis conversion)."""
    path = data_dir / FILENAME
    meta = read_json(data_dir)
    frames = []  # (image path, Camera, R, t)
    skipped = 0
    seen: dict[Path, int] = {}
    for i, frame in enumerate(meta["frames"]):
        image = frame_path(data_dir, frame["file_path"])
        if image is None:
            skipped += 1
            continue
        if image in seen:
            raise LangsurfError(f"{path}: frame {i} lists the image {frame['file_path']} of frame {seen[image]} again; list each image once")
        seen[image] = i
        try:
            c2w = np.asarray(frame["transform_matrix"], dtype=np.float64)
            camera = _intrinsics(path, meta, frame, i, image)
        except (TypeError, ValueError) as e:
            raise LangsurfError(f"{path}: frame {i} has a malformed number or matrix ({e})") from e
        if c2w.shape not in ((4, 4), (3, 4)) or not np.all(np.isfinite(c2w)):
            raise LangsurfError(f"{path}: frame {i} transform_matrix must be a finite 4x4 or 3x4 matrix")
        if not is_near_rotation(c2w[:3, :3]):
            raise LangsurfError(f"{path}: frame {i} transform_matrix has no rotation part (it is scaled, sheared or mirrored)")
        frames.append((image, camera, *c2w_opengl_to_w2c_opencv(c2w)))
    if not frames:
        raise LangsurfError(f"{path}: none of the {len(meta['frames'])} frames' image files exist")
    source_dir = Path(os.path.commonpath([str(f[0].parent) for f in frames]))
    cameras: list[Camera] = []
    images = []
    for image, camera, R, t in frames:
        images.append(PosedImage(image.relative_to(source_dir).as_posix(), camera_index(cameras, camera), R, t))
    image_dir = source_dir
    if any(c.model == "OPENCV" for c in cameras):
        image_dir = work_dir / "undistorted" / "images"
        cameras = _undistort(source_dir, image_dir, cameras, images)
    images.sort(key=lambda i: i.name)
    return ImportedScene("transforms", cameras, images, image_dir, skipped=skipped, found=len(meta["frames"]))


def _undistort(source_dir: Path, out_dir: Path, cameras: list[Camera], images: list[PosedImage]) -> list[Camera]:
    """Write undistorted copies of the images; return the pinhole cameras they now have."""
    pinhole = []
    maps = []
    for c in cameras:
        if c.model != "OPENCV":
            pinhole.append(c)
            maps.append(None)
            continue
        size = (c.width, c.height)
        new_k, _ = cv2.getOptimalNewCameraMatrix(c.K, c.distortion, size, alpha=0.0)
        maps.append(cv2.initUndistortRectifyMap(c.K, c.distortion, None, new_k, size, cv2.CV_32FC1))
        pinhole.append(Camera("PINHOLE", c.width, c.height, *(float(v) for v in new_k[[0, 1, 0, 1], [0, 1, 2, 2]])))
    for im in images:
        src, dst = source_dir / im.name, out_dir / im.name
        dst.parent.mkdir(parents=True, exist_ok=True)
        c = cameras[im.camera]
        if maps[im.camera] is None:
            dst.write_bytes(src.read_bytes())
            continue
        img = cv2.imread(str(src), cv2.IMREAD_UNCHANGED | cv2.IMREAD_IGNORE_ORIENTATION)
        if img is None:
            raise LangsurfError(f"{src}: unreadable image")
        if img.shape[:2] != (c.height, c.width):
            raise LangsurfError(f"{src}: image is {img.shape[1]}x{img.shape[0]} but transforms.json says {c.width}x{c.height}")
        out = cv2.remap(img, *maps[im.camera], interpolation=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
        if not cv2.imwrite(str(dst), out, [cv2.IMWRITE_JPEG_QUALITY, 95]):
            raise LangsurfError(f"{dst}: could not write the undistorted image")
    return pinhole
