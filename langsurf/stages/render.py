"""`langsurf render`: render a Gaussian PLY into the views of scene.h5; PNGs and a PSNR / SSIM table.

Per view, in the output folder: `<view>_color.png`, `<view>_depth.png` (turbo colour map of the expected
depth, near = warm), `<view>_normal.png` (camera-space normal, (n + 1) / 2 as RGB), `<view>_compare.png`
(photo | render); `metrics.csv` and `metrics.json` hold PSNR and SSIM per view and their means.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, TypeVar

import cv2
import numpy as np
import torch

from langsurf.errors import LangsurfError
from langsurf.formats import gaussians as ply_format
from langsurf.formats import scene as scene_format
from langsurf.formats.common import atomic_path
from langsurf.progress import Progress, no_progress
from langsurf.splat import losses
from langsurf.stages.train import TrainConfig, View, background_tensor, data_to_gaussians, downscale_for, load_views, render_view, split_views


@dataclass
class RenderPaths:
    scene: Path
    ply: Path
    out_dir: Path
    test_scene: Path | None = None  # extra test views (all its images), as in training


@dataclass
class RenderConfig:
    views: str = "test"  # test | train | all | comma-separated indices or image names of scene.h5
    downscale: int | None = None  # default: the one the PLY was trained with (else automatic)
    background: str | None = None  # default: the one the PLY was trained with (else black)
    backend: str = "auto"


@dataclass
class RenderResult:
    out_dir: Path
    rows: list[dict[str, float | str]] = field(default_factory=list)  # view, split, psnr, ssim
    psnr: float = math.nan  # means over the rendered views
    ssim: float = math.nan


class _Named(Protocol):
    name: str


V = TypeVar("V", bound=_Named)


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
        index = int(item) if item.isdigit() else by_name.get(item)
        if index is None or not 0 <= index < len(views):
            raise LangsurfError(f"--views: {item!r} is neither test, train, all, an image index (0-{len(views) - 1}) nor an image name of the scene")
        chosen.append(tagged[index])
    return chosen


def write_png(path: Path, rgb: np.ndarray) -> None:
    """Write an [H, W, 3] float image in [0, 1] as an 8-bit PNG, atomically."""
    px = (np.clip(rgb, 0, 1) * 255).round().astype(np.uint8)
    ok, encoded = cv2.imencode(".png", cv2.cvtColor(px, cv2.COLOR_RGB2BGR))
    if not ok:
        raise LangsurfError(f"{path}: could not encode the PNG")
    with atomic_path(path) as tmp:
        tmp.write_bytes(encoded.tobytes())


def _depth_rgb(depth: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    valid = alpha > 0.5
    d = np.where(valid, depth / np.maximum(alpha, 1e-6), 0.0)
    if valid.any():
        lo, hi = np.percentile(d[valid], [1, 99])
        scaled = np.clip((hi - d) / max(hi - lo, 1e-9), 0, 1)
    else:
        scaled = np.zeros_like(d)
    coloured = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1] / 255.0
    return np.where(valid[..., None], coloured, 0.0)


def run_render(paths: RenderPaths, config: RenderConfig, progress: Progress = no_progress) -> RenderResult:
    data = ply_format.read(paths.ply)
    options = data.provenance.get("options", {})
    scene = scene_format.read(paths.scene)
    cam0 = scene.cameras[scene.images[0].camera]
    downscale = downscale_for(cam0.width, cam0.height, config.downscale or options.get("downscale"))
    background = background_tensor(config.background or options.get("background", "black"))
    views, _ = load_views(paths.scene, scene, downscale)
    extra: list[View] = []
    if paths.test_scene is not None:
        extra, _ = load_views(paths.test_scene, scene_format.read(paths.test_scene), downscale)
    selected = select_views(views, extra, config.views, options.get("eval_split", TrainConfig.eval_split))
    if not selected:
        raise LangsurfError(f"--views {config.views}: no such views in {paths.scene} (trained with --eval-split none? use --views all)")
    g = data_to_gaussians(data)
    result = RenderResult(paths.out_dir)
    paths.out_dir.mkdir(parents=True, exist_ok=True)
    with torch.no_grad():
        for k, (split, view) in enumerate(selected):
            out = render_view(g, view.camera, data.sh_degree, background, config.backend)
            color = out.color.clamp(0, 1)
            row = {"view": view.name, "split": split, "psnr": losses.psnr(color, view.image), "ssim": float(losses.ssim(color, view.image))}
            result.rows.append(row)
            stem = Path(view.name).with_suffix("").as_posix().replace("/", "_")
            alpha = out.alpha.numpy()
            normal = out.normal.numpy() / np.maximum(alpha, 1e-6)[..., None]
            write_png(paths.out_dir / f"{stem}_color.png", color.numpy())
            write_png(paths.out_dir / f"{stem}_depth.png", _depth_rgb(out.depth.numpy(), alpha))
            write_png(paths.out_dir / f"{stem}_normal.png", np.where(alpha[..., None] > 0.5, (normal + 1) / 2, 0.0))
            write_png(paths.out_dir / f"{stem}_compare.png", np.concatenate([view.image.numpy(), color.numpy()], axis=1))
            progress("render", k + 1, len(selected), psnr=row["psnr"])
    result.psnr = float(np.mean([r["psnr"] for r in result.rows]))
    result.ssim = float(np.mean([r["ssim"] for r in result.rows]))
    with atomic_path(paths.out_dir / "metrics.csv") as tmp, open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["view", "split", "psnr", "ssim"])
        writer.writeheader()
        writer.writerows(result.rows)
    with atomic_path(paths.out_dir / "metrics.json") as tmp:
        tmp.write_text(json.dumps({"views": result.rows, "psnr": result.psnr, "ssim": result.ssim, "ply": str(paths.ply)}, indent=1))
    return result
