"""The scene folder DATA as every stage sees it: standard file names, views, images, PNGs, colour maps.

    DATA/
      images/ (or where scene.h5 says)   the photos
      scene.h5                           `langsurf colmap` (or an importer)
      hcam.h5                            `langsurf extract-hcam`
      autoencoder.h5                     `langsurf fit-autoencoder`
      stage1.ply, stage1.ckpt, ...       `langsurf train --stage N` (PLY and its resume checkpoint)

Stages import what they share from here (or from `training/`), never from each other.
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, TypeVar

import cv2
import numpy as np
import torch
from torch import Tensor

from langsurf.errors import LangsurfError, listing
from langsurf.formats import autoencoder as ae_format
from langsurf.formats import hcam as hcam_format
from langsurf.formats import scene as scene_format
from langsurf.formats.common import atomic_path, file_digest
from langsurf.models.base import fit_within
from langsurf.splat.rasterize import RenderCamera

SCENE = "scene.h5"
HCAM = hcam_format.FILENAME
AUTOENCODER = ae_format.FILENAME
EVAL_SPLITS = ("every8", "none")  # hold out every 8th view (3DGS's LLFF protocol), or none
DEFAULT_EVAL_SPLIT = "every8"  # the test views of `train`, `render` and `query`
AUTO_MAX_SIDE = 320  # auto downscale: the smallest power of two that brings the longer side to this


def stage_ply(stage: int) -> str:
    return f"stage{stage}.ply"


def newest_stage_ply(data: Path, stages: tuple[int, ...] = (3, 2)) -> Path | None:
    """The first of DATA/stage<N>.ply for N in `stages` (newest first) that exists, else None."""
    return next((p for p in (data / stage_ply(n) for n in stages) if p.is_file()), None)


def stage_checkpoint(stage: int) -> str:
    return f"stage{stage}.ckpt"


def require(path: Path, made_by: str) -> Path:
    """`path` if it is a file, else a LangsurfError naming the step that makes it ("`langsurf colmap DATA`")."""
    if not path.is_file():
        raise LangsurfError(f"{path}: not found; run {made_by} first")
    return path


def read_scene(path: Path) -> scene_format.Scene:
    """scene.h5 at `path`; if it is missing, the error says to run `langsurf colmap` first."""
    return scene_format.read(require(path, f"`langsurf colmap {path.parent}` (or an importer)"))


def flat_name(image_name: str) -> str:
    """An image name (may hold folders) as one file name without suffix: "left/0001.jpg" -> "left__0001"."""
    return Path(image_name).with_suffix("").as_posix().replace("/", "__")


# The one orientation rule of every stage is COLMAP's: pixels as stored, the EXIF orientation tag ignored
# (COLMAP's feature extractor and undistorter read them so), so a rotated phone JPEG has one size in colmap,
# train, render and extract-hcam. Rotate such photos upright before `langsurf colmap` if that matters.
_AS_STORED = cv2.IMREAD_IGNORE_ORIENTATION


def read_image(path: Path, max_size: int = 0) -> np.ndarray:
    """[H, W, 3] uint8 RGB, downscaled (area filter) so that its longest side is at most `max_size` (0 = any);
    EXIF orientation ignored (see _AS_STORED)."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR | _AS_STORED)
    if bgr is None:
        raise LangsurfError(f"{path}: not a readable image; remove or replace it")
    return cv2.cvtColor(fit_within(bgr, max_size), cv2.COLOR_BGR2RGB)


def read_pixels(path: Path) -> np.ndarray:
    """An image as stored: [H, W] or [H, W, C] (BGR, BGRA), its bit depth kept; EXIF orientation ignored."""
    try:
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED | _AS_STORED)
    except cv2.error as e:  # OpenCV refuses a header that claims more pixels than it allows
        raise LangsurfError(f"{path}: unreadable image ({str(e).strip().splitlines()[-1]}); remove or replace it") from e
    if img is None:
        raise LangsurfError(f"{path}: not a readable image; remove or replace it")
    return img


def write_png(path: Path, rgb: np.ndarray) -> None:
    """Write an [H, W, 3] float image in [0, 1] as an 8-bit PNG, atomically."""
    px = (np.clip(rgb, 0, 1) * 255).round().astype(np.uint8)
    ok, encoded = cv2.imencode(".png", cv2.cvtColor(px, cv2.COLOR_RGB2BGR))
    if not ok:
        raise LangsurfError(f"{path}: could not encode the PNG")
    with atomic_path(path) as tmp:
        tmp.write_bytes(encoded.tobytes())


def turbo(values: np.ndarray) -> np.ndarray:
    """[H, W] in [0, 1] -> [H, W, 3] RGB in [0, 1], turbo colour map (0 dark blue, 1 dark red)."""
    bgr = cv2.applyColorMap((np.clip(values, 0, 1) * 255).round().astype(np.uint8), cv2.COLORMAP_TURBO)
    return bgr[..., ::-1] / 255.0


def depth_rgb(depth: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Expected depth [H, W] (alpha-weighted, as rendered) -> turbo RGB, near = warm, 1-99 percentile range;
    black where alpha <= 0.5."""
    valid = alpha > 0.5
    d = np.where(valid, depth / np.maximum(alpha, 1e-6), 0.0)
    if valid.any():
        lo, hi = np.percentile(d[valid], [1, 99])
        scaled = np.clip((hi - d) / max(hi - lo, 1e-9), 0, 1)
    else:
        scaled = np.zeros_like(d)
    return np.where(valid[..., None], turbo(scaled), 0.0)


@dataclass
class View:
    """One posed photo, downscaled, ready to render against."""

    name: str
    camera: RenderCamera
    image: Tensor  # [H, W, 3] float32 in [0, 1]


def downscale_for(width: int, height: int, requested: int | None) -> int:
    if requested is not None:
        if requested < 1:
            raise LangsurfError(f"--downscale must be >= 1, got {requested}")
        return requested
    factor = 1
    while max(width, height) / factor > AUTO_MAX_SIDE:
        factor *= 2
    return factor


def scene_downscale(scene: scene_format.Scene, requested: int | None) -> int:
    """The downscale factor for the scene's first camera (`requested`, or automatic when None)."""
    cam0 = scene.cameras[scene.images[0].camera]
    return downscale_for(cam0.width, cam0.height, requested)


def load_views(scene_path: Path, scene: scene_format.Scene, downscale: int) -> tuple[list[View], dict[str, str]]:
    """Every image of `scene`, checked against its camera and downscaled; also {name: sha256} of the files.

    Missing images, images whose size differs from their camera's and images whose content differs from the
    digest scene.h5 recorded are a LangsurfError.
    """
    views, digests = [], {}
    root = scene_path.parent
    missing = [img.name for i, img in enumerate(scene.images) if not scene.image_path(root, i).is_file()]
    if missing:
        raise LangsurfError(
            f"{scene_path}: images not found in {root / scene.image_dir}: {listing(missing)}; "
            "is this scene.h5 from another scene, or were the images moved?"
        )
    for i, img in enumerate(scene.images):
        path = scene.image_path(root, i)
        pixels = read_image(path)
        cam = scene.cameras[img.camera]
        if pixels.shape[:2] != (cam.height, cam.width):
            raise LangsurfError(
                f"{path}: image is {pixels.shape[1]}x{pixels.shape[0]} but its camera in {scene_path} is "
                f"{cam.width}x{cam.height}; is this scene.h5 from another scene (rerun langsurf colmap)?"
            )
        w, h = max(1, round(cam.width / downscale)), max(1, round(cam.height / downscale))
        if downscale != 1:
            pixels = cv2.resize(pixels, (w, h), interpolation=cv2.INTER_AREA)
        rgb = torch.from_numpy(pixels).float() / 255.0
        sx, sy = w / cam.width, h / cam.height
        K = torch.tensor([[cam.fx * sx, 0, cam.cx * sx], [0, cam.fy * sy, cam.cy * sy], [0, 0, 1]], dtype=torch.float32)
        viewmat = torch.from_numpy(img.world_to_camera).float()
        near = 0.01 / scene.scale  # 1% of the normalised radius, in world units
        views.append(View(img.name, RenderCamera(viewmat, K, w, h, near=near), rgb))
        digests[img.name] = file_digest(path)
    scene_format.check_image_digests(scene, scene_path, digests)
    return views, digests


class _Named(Protocol):
    name: str


V = TypeVar("V", bound=_Named)


def split_views(views: list[V], eval_split: str) -> tuple[list[V], list[V]]:
    """(train, test): every 8th view (index 0, 8, 16, ...) is a test view, as 3DGS's LLFF hold-out."""
    if eval_split == "none":
        return views, []
    if eval_split != "every8":
        raise LangsurfError(f"--eval-split must be {' or '.join(EVAL_SPLITS)}, got {eval_split!r}")
    return [v for i, v in enumerate(views) if i % 8], [v for i, v in enumerate(views) if i % 8 == 0]


def select_views(views: list[V], extra: list[V], spec: str, eval_split: str) -> list[tuple[str, V]]:
    """(split, view) pairs of `--views` spec: test, train, all or comma-separated indices / names of `views`.

    `extra` views (a second test scene) are test views, selected by test and all only.
    """
    train, test = split_views(views, eval_split)
    test_names = {v.name for v in test}
    tagged = [("test" if v.name in test_names else "train", v) for v in views] + [("test", v) for v in extra]
    if spec == "all":
        return tagged
    if spec in ("test", "train"):
        return [(s, v) for s, v in tagged if s == spec]
    chosen = []
    by_name = {v.name: i for i, v in enumerate(views)}
    for item in (s.strip() for s in spec.split(",") if s.strip()):
        index = int(item) if item.isdecimal() and item.isascii() else by_name.get(item)
        if index is None or not 0 <= index < len(views):
            raise LangsurfError(f"--views: {item!r} is neither test, train, all, an image index (0-{len(views) - 1}) nor an image name of the scene")
        chosen.append(tagged[index])
    return chosen


def read_hcam(
    scene: scene_format.Scene, scene_path: Path, hcam_path: Path, maps: bool | Collection[str] = True
) -> tuple[hcam_format.Hcam, dict[str, str]]:
    """hcam.h5 of `scene`, both checked against the image files: (hcam, {image name: sha256}).

    `maps`: load every segment map (True), none (False) or those of the images named.
    """
    hcam = hcam_format.read(require(hcam_path, f"`langsurf extract-hcam {hcam_path.parent}`"), maps=maps)
    digests = scene_format.verify_image_files(scene, scene_path)
    hcam_format.check_images(hcam, digests, hcam_path)
    return hcam, digests
