"""`scene.h5`: cameras, posed images, sparse points and the scene's normalisation.

Conventions
- Poses are world-to-camera, OpenCV/COLMAP axes (x right, y down, z forward): x_cam = R @ x_world + t.
- Cameras are stored with their model name, size, pinhole intrinsics and distortion coefficients
  (OpenCV order k1, k2, p1, p2, k3; zeros for PINHOLE). `langsurf colmap` undistorts, so its output is PINHOLE.
- Image names are paths relative to `image_dir`, which is relative to the folder holding `scene.h5`.
- Normalisation: x_normalised = (x_world - center) * scale maps the scene into about the unit sphere.
  Artifacts written for the user stay in world units; the normalisation is for internal thresholds.
- Image digests: `images/sha256` records each image file's content (the file scene.h5 points to), so that
  later stages can tell photos replaced after `langsurf colmap` (`check_image_digests`). It is optional:
  files written before it existed, or scenes written without digests, load as before and are not checked.

HDF5 layout (FORMAT_VERSION 1)
    attrs     format="langsurf.scene", format_version, image_dir, tool_version, created, inputs, options,
              mean_reprojection_error (px, COLMAP's mean over all observations; NaN if unknown; optional)
    cameras/  model [K] str, size [K, 2] int32 (width, height), intrinsics [K, 4] f64 (fx, fy, cx, cy),
              distortion [K, 5] f64
    images/   name [N] str, camera [N] int32 (index into cameras), R [N, 3, 3] f64, t [N, 3] f64,
              sha256 [N] str (optional: hex sha256 of each image file, "" where unknown)
    points/   xyz [P, 3] f64, rgb [P, 3] uint8, error [P] f32 (reprojection error in px, NaN if unknown)
    normalization/  attrs center [3] f64, scale f64
Every dataset (and the normalisation group) carries `convention` (and `units` where it has any) attributes
saying the above (DESCRIPTIONS), so the file explains itself in h5dump, h5py and `langsurf info`.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from langsurf.errors import LangsurfError, listing
from langsurf.formats.common import atomic_path, describe, file_digest, open_h5, provenance, read_json_attr, write_attrs

KIND = "langsurf.scene"
FORMAT_VERSION = 1
CAMERA_MODELS = ("PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")
_AXES = "OpenCV/COLMAP camera axes: x right, y down, z forward"
DESCRIPTIONS = {
    "cameras/model": {"convention": "COLMAP camera model name; PINHOLE after langsurf colmap undistorted the images"},
    "cameras/size": {"convention": "width, height", "units": "px"},
    "cameras/intrinsics": {"convention": "fx, fy, cx, cy (COLMAP: the top-left pixel's centre is at 0.5, 0.5)", "units": "px"},
    "cameras/distortion": {"convention": "OpenCV order k1, k2, p1, p2, k3; zeros for PINHOLE"},
    "images/name": {"convention": "image path relative to the file attribute image_dir"},
    "images/camera": {"convention": "0-based index into the rows of cameras/*"},
    "images/R": {"convention": f"world-to-camera rotation, {_AXES}: x_cam = R @ x_world + t"},
    "images/t": {"convention": f"world-to-camera translation, {_AXES}: x_cam = R @ x_world + t", "units": "world units of the input poses"},
    "images/sha256": {"convention": "hex sha256 of the image file image_dir/name; empty where unknown"},
    "points/xyz": {"convention": "sparse points in the world frame of the input poses", "units": "world units of the input poses"},
    "points/rgb": {"convention": "sRGB colour, 0-255"},
    "points/error": {"convention": "reprojection error; NaN where unknown", "units": "px"},
    "normalization": {"convention": "x_normalised = (x_world - center) * scale, about the unit sphere; internal thresholds only"},
}


@dataclass
class Camera:
    model: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: np.ndarray = field(default_factory=lambda: np.zeros(5))  # [5] k1 k2 p1 p2 k3

    @property
    def K(self) -> np.ndarray:
        """[3, 3] intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass
class PosedImage:
    name: str  # relative to Scene.image_dir
    camera: int  # index into Scene.cameras
    R: np.ndarray  # [3, 3] world-to-camera rotation
    t: np.ndarray  # [3] world-to-camera translation
    sha256: str | None = None  # hex digest of the image file scene.h5 was made from; None if unknown

    @property
    def center(self) -> np.ndarray:
        """[3] camera centre in world coordinates."""
        return -self.R.T @ self.t

    @property
    def world_to_camera(self) -> np.ndarray:
        """[4, 4] world-to-camera matrix."""
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = self.R, self.t
        return m


@dataclass
class Scene:
    cameras: list[Camera]
    images: list[PosedImage]
    points_xyz: np.ndarray  # [P, 3] f64, world
    points_rgb: np.ndarray  # [P, 3] uint8
    points_error: np.ndarray  # [P] f32, px
    image_dir: str = "images"  # relative to the folder holding scene.h5
    center: np.ndarray = field(default_factory=lambda: np.zeros(3))  # [3]
    scale: float = 1.0
    mean_reprojection_error: float = float("nan")  # px, over all observations of the points; NaN if unknown
    provenance: dict[str, Any] = field(default_factory=dict)  # filled on read: inputs, options, tool_version

    def image_path(self, root: str | os.PathLike, index: int) -> Path:
        """Path of image `index` for a scene.h5 stored in folder `root`."""
        return Path(root) / self.image_dir / self.images[index].name

    def validate(self, source: str = "scene") -> None:
        """Raise LangsurfError if shapes or values are inconsistent."""
        if not self.cameras:
            raise LangsurfError(f"{source}: no cameras")
        if not self.images:
            raise LangsurfError(f"{source}: no images")
        for i, cam in enumerate(self.cameras):
            if cam.model not in CAMERA_MODELS:
                raise LangsurfError(f"{source}: camera {i} has unknown model {cam.model!r} (known: {', '.join(CAMERA_MODELS)})")
            if cam.width <= 0 or cam.height <= 0 or not (cam.fx > 0 and cam.fy > 0):
                raise LangsurfError(f"{source}: camera {i} has a non-positive size or focal length")
            if np.asarray(cam.distortion).shape != (5,):
                raise LangsurfError(f"{source}: camera {i} distortion must have 5 coefficients")
        for img in self.images:
            if not 0 <= img.camera < len(self.cameras):
                raise LangsurfError(f"{source}: image {img.name} names camera {img.camera}, which does not exist")
            if np.asarray(img.R).shape != (3, 3) or np.asarray(img.t).shape != (3,):
                raise LangsurfError(f"{source}: image {img.name} pose has wrong shapes")
            if not (np.all(np.isfinite(img.R)) and np.all(np.isfinite(img.t))):
                raise LangsurfError(f"{source}: image {img.name} pose is not finite")
            if img.sha256 is not None and not re.fullmatch("[0-9a-f]{64}", img.sha256):
                raise LangsurfError(f"{source}: image {img.name} digest is not a hex sha256")
            if abs(np.linalg.det(img.R) - 1.0) > 1e-3:
                raise LangsurfError(f"{source}: image {img.name} rotation is not a rotation (det {np.linalg.det(img.R):.4f})")
        p = len(self.points_xyz)
        if self.points_xyz.shape != (p, 3) or self.points_rgb.shape != (p, 3) or self.points_error.shape != (p,):
            raise LangsurfError(f"{source}: sparse point arrays have inconsistent shapes")
        if not (self.scale > 0 and np.isfinite(self.scale)):
            raise LangsurfError(f"{source}: normalisation scale must be positive")


def normalization_from_cameras(images: list[PosedImage], points_xyz: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """Centre and scale that map the camera centres (as nerfstudio and 3DGS do) into a sphere of radius ~1.

    The radius is 1.1x the largest camera distance from their mean; with one camera, the points decide.
    """
    centers = np.stack([img.center for img in images])
    center = centers.mean(axis=0)
    radius = 1.1 * float(np.max(np.linalg.norm(centers - center, axis=1)))
    if radius <= 1e-9 and points_xyz is not None and len(points_xyz):
        radius = float(np.max(np.linalg.norm(points_xyz - center, axis=1)))
    return center, 1.0 / max(radius, 1e-9)


def write(path: str | os.PathLike, scene: Scene, inputs: dict[str, str] | None = None, options: dict[str, Any] | None = None) -> None:
    """Validate `scene` and write it atomically to `path`."""
    scene.validate(str(path))
    str_dtype = h5py.string_dtype()
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        write_attrs(f, {"format": KIND, "format_version": FORMAT_VERSION, "image_dir": scene.image_dir,
                        "mean_reprojection_error": float(scene.mean_reprojection_error)})
        write_attrs(f, provenance(inputs, options))
        g = f.create_group("cameras")
        g["model"] = np.array([c.model for c in scene.cameras], dtype=str_dtype)
        g["size"] = np.array([[c.width, c.height] for c in scene.cameras], dtype=np.int32)
        g["intrinsics"] = np.array([[c.fx, c.fy, c.cx, c.cy] for c in scene.cameras], dtype=np.float64)
        g["distortion"] = np.array([np.asarray(c.distortion, dtype=np.float64) for c in scene.cameras])
        g = f.create_group("images")
        g["name"] = np.array([i.name for i in scene.images], dtype=str_dtype)
        g["camera"] = np.array([i.camera for i in scene.images], dtype=np.int32)
        g["R"] = np.array([i.R for i in scene.images], dtype=np.float64)
        g["t"] = np.array([i.t for i in scene.images], dtype=np.float64)
        if any(i.sha256 for i in scene.images):
            g["sha256"] = np.array([i.sha256 or "" for i in scene.images], dtype=str_dtype)
        g = f.create_group("points")
        g["xyz"] = np.asarray(scene.points_xyz, dtype=np.float64).reshape(-1, 3)
        g["rgb"] = np.asarray(scene.points_rgb, dtype=np.uint8).reshape(-1, 3)
        g["error"] = np.asarray(scene.points_error, dtype=np.float32).reshape(-1)
        g = f.create_group("normalization")
        write_attrs(g, {"center": np.asarray(scene.center, dtype=np.float64), "scale": float(scene.scale)})
        describe(f, DESCRIPTIONS)


def read(path: str | os.PathLike) -> Scene:
    """Read and validate a scene.h5; every problem is a LangsurfError naming the file."""
    with open_h5(path, KIND, (FORMAT_VERSION,)) as f:
        cams = f["cameras"]
        models = [_str(m) for m in cams["model"][()]]
        size, intr, dist = cams["size"][()], cams["intrinsics"][()], cams["distortion"][()]
        cameras = [
            Camera(models[k], int(size[k, 0]), int(size[k, 1]), *map(float, intr[k]), distortion=dist[k].copy())
            for k in range(len(models))
        ]
        imgs = f["images"]
        names = [_str(n) for n in imgs["name"][()]]
        cam_idx, R, t = imgs["camera"][()], imgs["R"][()], imgs["t"][()]
        digests = [_str(d) or None for d in imgs["sha256"][()]] if "sha256" in imgs else [None] * len(names)
        if len(digests) != len(names):
            raise ValueError(f"{len(digests)} image digests for {len(names)} images")
        images = [PosedImage(names[i], int(cam_idx[i]), R[i].copy(), t[i].copy(), digests[i]) for i in range(len(names))]
        pts = f["points"]
        norm = f["normalization"].attrs
        scene = Scene(
            cameras=cameras,
            images=images,
            points_xyz=pts["xyz"][()].reshape(-1, 3),
            points_rgb=pts["rgb"][()].reshape(-1, 3),
            points_error=pts["error"][()].reshape(-1),
            image_dir=str(f.attrs["image_dir"]),
            center=np.asarray(norm["center"], dtype=np.float64),
            scale=float(norm["scale"]),
            mean_reprojection_error=float(f.attrs.get("mean_reprojection_error", np.nan)),
            provenance={
                "tool_version": str(f.attrs.get("tool_version", "")),
                "created": str(f.attrs.get("created", "")),
                "inputs": read_json_attr(f, "inputs"),
                "options": read_json_attr(f, "options"),
            },
        )
    scene.validate(str(path))
    return scene


def verify_image_files(scene: Scene, scene_path: str | os.PathLike) -> dict[str, str]:
    """{name: sha256} of every image of the scene.h5 at `scene_path`, checked against what it recorded.

    Raises LangsurfError naming the first missing image, or the images whose content changed.
    """
    digests = {}
    for i, img in enumerate(scene.images):
        path = scene.image_path(Path(scene_path).parent, i)
        if not path.is_file():
            raise LangsurfError(f"{path}: image listed in {scene_path} not found")
        digests[img.name] = file_digest(path)
    check_image_digests(scene, scene_path, digests)
    return digests


def check_image_digests(scene: Scene, scene_path: str | os.PathLike, digests: Mapping[str, str]) -> None:
    """Raise LangsurfError if an image file's content (`digests`: name -> sha256) differs from what scene.h5 recorded.

    Images without a recorded digest (older files) or absent from `digests` are not checked.
    """
    changed = [img.name for img in scene.images if img.sha256 and img.name in digests and digests[img.name] != img.sha256]
    if changed:
        shown = listing([(Path(scene.image_dir) / n).as_posix() for n in changed])
        what = f"image {shown} is" if len(changed) == 1 else f"images {shown} are"
        raise LangsurfError(
            f"{scene_path}: {what} not what this scene.h5 was made from (the content changed since "
            f"`langsurf colmap`); rerun `langsurf colmap {Path(scene_path).parent}`"
        )


def _str(value: Any) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)
