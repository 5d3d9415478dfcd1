"""`langsurf render DATA --out DIR`: PNG renders of a Gaussian PLY and a PSNR / SSIM table per view."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from langsurf import scene_folder
from langsurf.cli.common import (
    BackendOpt, BackgroundOpt, DataArg, DownscaleOpt, JsonOpt, QuietOpt, SceneOpt, TestSceneOpt, ViewsOpt, optional_value, print_summary,
    print_view_rows, progress_display,
)
from langsurf.stages.render import RenderConfig, RenderPaths, run_render

_D = RenderConfig()


def render(
    data: DataArg = Path("."),
    out: Annotated[Path, typer.Option("--out", help="Folder for the PNGs and metrics.csv / metrics.json.")] = Path("renders"),
    ply: Annotated[Optional[Path], typer.Option("--ply", help="Gaussian PLY to render (default DATA/stage1.ply); any 3DGS PLY works.")] = None,
    scene: SceneOpt = None,
    views: ViewsOpt = _D.views,
    test_scene: TestSceneOpt = None,
    downscale: DownscaleOpt = None,
    background: BackgroundOpt = None,
    backend: BackendOpt = _D.backend,
    quiet: QuietOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Render colour, depth and normal PNGs, a photo | render side-by-side, and PSNR / SSIM per view."""
    paths = RenderPaths(scene=scene or data / scene_folder.SCENE, ply=ply or data / scene_folder.stage_ply(1), out_dir=out, test_scene=test_scene)
    config = RenderConfig(views=views, downscale=downscale, background=optional_value(background), backend=backend)
    with progress_display(quiet) as progress:
        result = run_render(paths, config, progress)
    if not as_json:
        print_view_rows(result.rows, [
            ("split", lambda r: f"{r['split']:<5}"), ("psnr  ", lambda r: f"{r['psnr']:6.2f}"), ("ssim", lambda r: f"{r['ssim']:.4f}"),
        ])  # fmt: skip
    print_summary("render", {"out": result.out_dir, "views": len(result.rows), "psnr": result.psnr, "ssim": result.ssim}, as_json)
