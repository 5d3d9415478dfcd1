"""nerfstudio / instant-ngp `transforms.json`, and Blender / NeRF-synthetic `transforms_train.json`.

Expected layout::

    DATA/
      transforms.json    fl_x (or camera_angle_x), [fl_y, cx, cy, w, h, k1, k2, k3, p1, p2, camera_model],
                         [applied_transform, ply_file_path],
                         frames: [{file_path, transform_matrix, [per-frame intrinsics], [mask_path]}]
      images/            the frames' files (file_path is relative to transforms.json)
      sparse_pc.ply      [ply_file_path: the sparse points, x y z red green blue, in the file's world frame]

or, for a Blender scene (NeRF-synthetic), no transforms.json but transforms_train.json (camera_angle_x,
frames with file_path "./train/r_0" without extension) beside train/. Its transforms_test.json and
transforms_val.json are not imported: langsurf holds views out with `train --eval-split`.

World frame: nerfstudio's `ns-process-data` rotates (and may move) the COLMAP world it came from and records
that as `applied_transform` (3x4, x_file = A @ x_colmap); the importer undoes it, for the poses and the
`ply_file_path` points, so the scene is in the COLMAP frame again. Only a rigid transform can be undone.
Alpha: frames with an alpha channel (RGBA PNGs, as in Blender scenes) are composited onto black, train's
default `--background`, into `work_dir/undistorted/images`. `mask_path` masks are not used (the note says so).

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

from langsurf import scene_folder
from langsurf.errors import LangsurfError
from langsurf.formats import ply
from langsurf.formats.scene import Camera, PosedImage
from langsurf.importers import ImportedScene, camera_index, is_near_rotation, nearest_rotation

FILENAME = "transforms.json"
BLENDER_FILENAME = "transforms_train.json"  # read when there is no transforms.json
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


def json_path(data_dir: Path) -> Path | None:
    """DATA/transforms.json, else DATA/transforms_train.json, else None."""
    return next((p for p in (data_dir / FILENAME, data_dir / BLENDER_FILENAME) if p.is_file()), None)


def read_json(data_dir: Path) -> dict[str, Any]:
    path = json_path(data_dir) or data_dir / FILENAME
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
    """transforms.json, its points' PLY and the frames' image files that exist."""
    path = json_path(data_dir)
    if path is None:
        return []
    meta = read_json(data_dir)
    points = [data_dir / meta["ply_file_path"]] if isinstance(meta.get("ply_file_path"), str) else []
    return [path, *points] + [p for f in meta["frames"] if (p := frame_path(data_dir, f["file_path"])) is not None]


def world_from_file(path: Path, meta: dict[str, Any]) -> np.ndarray:
    """[4, 4] rigid transform that undoes `applied_transform` (identity without one): x_colmap = M @ x_file."""
    if "applied_transform" not in meta:
        return np.eye(4)
    try:
        a = np.asarray(meta["applied_transform"], dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise LangsurfError(f"{path}: applied_transform is not a matrix of numbers ({e})") from e
    if a.shape not in ((3, 4), (4, 4)) or not np.all(np.isfinite(a)):
        raise LangsurfError(f"{path}: applied_transform must be a finite 3x4 or 4x4 matrix, got shape {a.shape}")
    if not is_near_rotation(a[:3, :3]) or (a.shape == (4, 4) and not np.allclose(a[3], [0, 0, 0, 1])):
        raise LangsurfError(f"{path}: applied_transform is not a rotation and translation (scaled or sheared), which cannot be undone")
    R = nearest_rotation(a[:3, :3])
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = R.T, -R.T @ a[:3, 3]
    return m


def _points(data_dir: Path, path: Path, meta: dict[str, Any], world: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The `ply_file_path` points (xyz [P, 3] in the COLMAP frame, rgb [P, 3] uint8, error [P] NaN); none without one."""
    if not isinstance(meta.get("ply_file_path"), str):
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros(0, np.float32)
    ply_path = data_dir / meta["ply_file_path"]
    header = ply.read_header(ply_path)
    names = {p for p, _ in header.element("vertex").properties} if header.element("vertex") else set()
    if not {"x", "y", "z"} <= names:
        raise LangsurfError(f"{ply_path}: ply_file_path of {path.name} has no x, y, z vertex properties")
    v = ply.read_vertices(ply_path, header)
    xyz = np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float64) @ world[:3, :3].T + world[:3, 3]
    colours = ("red", "green", "blue")
    rgb = np.stack([v[c] for c in colours], axis=1).astype(np.uint8) if set(colours) <= names else np.full((len(v), 3), 128, np.uint8)
    return xyz, rgb, np.full(len(v), np.nan, np.float32)


def _intrinsics(path: Path, meta: dict[str, Any], frame: dict[str, Any], index: int, image: Path) -> Camera:
    """Camera of one frame (frame keys override the file's)."""
    d = {k: frame.get(k, meta.get(k)) for k in INTRINSIC_KEYS}
    model = str(d["camera_model"] or "OPENCV")
    if model not in SUPPORTED_MODELS:
        raise LangsurfError(f"{path}: camera_model {model} is not supported (supported: {', '.join(SUPPORTED_MODELS)})")
    if d["w"] is None or d["h"] is None:
        d["h"], d["w"] = scene_folder.read_pixels(image).shape[:2]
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
    path = json_path(data_dir) or data_dir / FILENAME
    meta = read_json(data_dir)
    world = world_from_file(path, meta)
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
        m = np.eye(4)
        m[:3, :4] = c2w[:3, :4]
        frames.append((image, camera, *c2w_opengl_to_w2c_opencv(world @ m)))
    if not frames:
        raise LangsurfError(f"{path}: none of the {len(meta['frames'])} frames' image files exist")
    source_dir = Path(os.path.commonpath([str(f[0].parent) for f in frames]))
    cameras: list[Camera] = []
    images = []
    for image, camera, R, t in frames:
        images.append(PosedImage(image.relative_to(source_dir).as_posix(), camera_index(cameras, camera), R, t))
    image_dir = source_dir
    notes = []
    with_alpha = {im.name for im in images if _has_alpha(source_dir / im.name)}
    if with_alpha:
        notes.append(f"{path.name}: the alpha of {len(with_alpha)} images is composited onto black (train with --background black)")
    if path.name == BLENDER_FILENAME:
        held_out = [p.name for p in (data_dir / "transforms_val.json", data_dir / "transforms_test.json") if p.is_file()]
        if held_out:
            notes.append(f"{' and '.join(held_out)} not imported: the scene is {path.name}'s frames (hold views out with train --eval-split)")
    masked = sum("mask_path" in f for f in meta["frames"])
    if masked:
        notes.append(f"{path.name}: mask_path of {masked} frames is not used: every pixel is trained on")
    if any(c.model == "OPENCV" for c in cameras) or with_alpha:
        image_dir = work_dir / "undistorted" / "images"
        cameras = _undistort(source_dir, image_dir, cameras, images, with_alpha)
    images.sort(key=lambda i: i.name)
    xyz, rgb, err = _points(data_dir, path, meta, world)
    return ImportedScene("transforms", cameras, images, image_dir, xyz, rgb, err, skipped=skipped, found=len(meta["frames"]), notes=notes)


def _has_alpha(path: Path) -> bool:
    if path.suffix.lower() not in (".png", ".tif", ".tiff"):
        return False
    img = scene_folder.read_pixels(path)
    return img.ndim == 3 and img.shape[2] == 4


def _composite(img: np.ndarray) -> np.ndarray:
    """[H, W, 4] BGRA -> [H, W, 3] BGR over black; other images as they are."""
    if img.ndim != 3 or img.shape[2] != 4:
        return img
    alpha = img[..., 3:].astype(np.float32) / np.iinfo(img.dtype).max
    return np.round(img[..., :3] * alpha).astype(img.dtype)


def _undistort(source_dir: Path, out_dir: Path, cameras: list[Camera], images: list[PosedImage], with_alpha: set[str]) -> list[Camera]:
    """Write undistorted copies of the images, those named in `with_alpha` composited onto black; return the
    pinhole cameras they now have."""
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
        if maps[im.camera] is None and im.name not in with_alpha:
            dst.write_bytes(src.read_bytes())
            continue
        img = scene_folder.read_pixels(src)
        if img.shape[:2] != (c.height, c.width):
            raise LangsurfError(f"{src}: image is {img.shape[1]}x{img.shape[0]} but transforms.json says {c.width}x{c.height}")
        img = _composite(img)
        out = img if maps[im.camera] is None else cv2.remap(img, *maps[im.camera], interpolation=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
        if not cv2.imwrite(str(dst), out, [cv2.IMWRITE_JPEG_QUALITY, 95] if dst.suffix.lower() in (".jpg", ".jpeg") else []):
            raise LangsurfError(f"{dst}: could not write the undistorted image")
    return pinhole
