"""`langsurf render DATA --out DIR`: PNG renders of a Gaussian PLY and a PSNR / SSIM table per view."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from langsurf.cli.common import BackendOpt, DataArg, JsonOpt, QuietOpt, print_summary, print_view_rows, progress_display
from langsurf.stages.render import RenderConfig, RenderPaths, run_render


def render(
    data: DataArg = Path("."),
    out: Annotated[Path, typer.Option("--out", help="Folder for the PNGs and metrics.csv / metrics.json.")] = Path("renders"),
    ply: Annotated[Optional[Path], typer.Option("--ply", help="Gaussian PLY to render (default DATA/stage1.ply); any 3DGS PLY works.")] = None,
    scene: Annotated[Optional[Path], typer.Option("--scene", help="scene.h5 with the views (default DATA/scene.h5).")] = None,
    views: Annotated[str, typer.Option("--views", help="test (held-out views), train, all, or comma-separated image indices or names.")] = "test",
    test_scene: Annotated[Optional[Path], typer.Option("--test-scene", help="A second scene.h5 whose images are extra test views (as in training).")] = None,
    downscale: Annotated[Optional[int], typer.Option("--downscale", help="Image downscale (default: the one used in training).")] = None,
    background: Annotated[Optional[str], typer.Option("--background", help="black or white (default: the one used in training).")] = None,
    backend: BackendOpt = "auto",
    quiet: QuietOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Render colour, depth and normal PNGs, a photo | render side-by-side, and PSNR / SSIM per view."""
    paths = RenderPaths(scene=scene or data / "scene.h5", ply=ply or data / "stage1.ply", out_dir=out, test_scene=test_scene)
    config = RenderConfig(views=views, downscale=downscale, background=background, backend=backend)
    with progress_display(quiet) as progress:
        result = run_render(paths, config, progress)
    if not as_json:
        print_view_rows(result.rows, [
            ("split", lambda r: f"{r['split']:<5}"), ("psnr  ", lambda r: f"{r['psnr']:6.2f}"), ("ssim", lambda r: f"{r['ssim']:.4f}"),
        ])  # fmt: skip
    print_summary("render", {"out": result.out_dir, "views": len(result.rows), "psnr": result.psnr, "ssim": result.ssim}, as_json)
