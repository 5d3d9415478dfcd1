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

import numpy as np
import torch

from langsurf import scene_folder
from langsurf.errors import Interrupted, LangsurfError, check_range
from langsurf.formats import gaussians as ply_format
from langsurf.formats.common import atomic_path, check_writable
from langsurf.progress import Progress, no_progress
from langsurf.scene_folder import View
from langsurf.splat import losses
from langsurf.training.common import background_tensor, data_to_gaussians, render_view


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

    def __post_init__(self) -> None:
        check_range("--downscale", self.downscale, 1)


@dataclass
class RenderResult:
    out_dir: Path
    rows: list[dict[str, float | str]] = field(default_factory=list)  # view, split, psnr, ssim
    psnr: float = math.nan  # means over the rendered views
    ssim: float = math.nan


def run_render(paths: RenderPaths, config: RenderConfig, progress: Progress = no_progress) -> RenderResult:
    check_writable(paths.out_dir)
    scene = scene_folder.read_scene(paths.scene)
    data = ply_format.read(paths.ply)
    options = data.provenance.get("options", {})
    downscale = scene_folder.scene_downscale(scene, config.downscale or options.get("downscale"))
    background = background_tensor(config.background or options.get("background", "black"))
    views, _ = scene_folder.load_views(paths.scene, scene, downscale)
    extra: list[View] = []
    if paths.test_scene is not None:
        extra, _ = scene_folder.load_views(paths.test_scene, scene_folder.read_scene(paths.test_scene), downscale)
    selected = scene_folder.select_views(views, extra, config.views, options.get("eval_split", scene_folder.DEFAULT_EVAL_SPLIT))
    if not selected:
        raise LangsurfError(f"--views {config.views}: no such views in {paths.scene} (trained with --eval-split none? use --views all)")
    g = data_to_gaussians(data)
    result = RenderResult(paths.out_dir)
    paths.out_dir.mkdir(parents=True, exist_ok=True)
    try:
        with torch.no_grad():
            for k, (split, view) in enumerate(selected):
                out = render_view(g, view.camera, data.sh_degree, background, config.backend)
                color = out.color.clamp(0, 1)
                row = {"view": view.name, "split": split, "psnr": losses.psnr(color, view.image), "ssim": float(losses.ssim(color, view.image))}
                result.rows.append(row)
                stem = scene_folder.flat_name(view.name)
                alpha = out.alpha.numpy()
                normal = out.normal.numpy() / np.maximum(alpha, 1e-6)[..., None]
                scene_folder.write_png(paths.out_dir / f"{stem}_color.png", color.numpy())
                scene_folder.write_png(paths.out_dir / f"{stem}_depth.png", scene_folder.depth_rgb(out.depth.numpy(), alpha))
                scene_folder.write_png(paths.out_dir / f"{stem}_normal.png", np.where(alpha[..., None] > 0.5, (normal + 1) / 2, 0.0))
                scene_folder.write_png(paths.out_dir / f"{stem}_compare.png", np.concatenate([view.image.numpy(), color.numpy()], axis=1))
                progress("render", k + 1, len(selected), psnr=row["psnr"])
    except KeyboardInterrupt:
        raise Interrupted(
            f"render stopped after {len(result.rows)} of {len(selected)} views; their PNGs are in {paths.out_dir}, "
            "metrics.csv and metrics.json were not updated; run the same command again"
        ) from None
    result.psnr = float(np.mean([r["psnr"] for r in result.rows]))
    result.ssim = float(np.mean([r["ssim"] for r in result.rows]))
    with atomic_path(paths.out_dir / "metrics.csv") as tmp, open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["view", "split", "psnr", "ssim"])
        writer.writeheader()
        writer.writerows(result.rows)
    with atomic_path(paths.out_dir / "metrics.json") as tmp:
        tmp.write_text(json.dumps({"views": result.rows, "psnr": result.psnr, "ssim": result.ssim, "ply": str(paths.ply)}, indent=1))
    return result
