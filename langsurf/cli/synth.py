"""`langsurf synth OUT`: a procedural textured room with coloured objects, true poses and ground truth."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from langsurf.cli.common import JsonOpt, QuietOpt, Timer, print_summary, progress_display


def synth(
    out: Annotated[Path, typer.Argument(help="Folder to create (absent or empty): images/, sparse/0 (true poses), gt/.")],
    seed: Annotated[int, typer.Option(help="Seed of the layout: object shapes, colours and positions, cameras, textures.")] = 0,
    views: Annotated[int, typer.Option(min=2, max=1000, help="Number of views, on a ring around and above the objects.")] = 24,
    width: Annotated[int, typer.Option(help="Image width in pixels.")] = 320,
    height: Annotated[int, typer.Option(help="Image height in pixels.")] = 240,
    objects: Annotated[int, typer.Option(help="Number of objects (2-9); at least one colour is used twice.")] = 6,
    arc: Annotated[float, typer.Option(help="Degrees of the ring the cameras cover (360: all around).")] = 360.0,
    force: Annotated[bool, typer.Option("--force", help="Replace OUT if it is not empty.")] = False,
    as_json: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Render a synthetic scene: a textured room with coloured primitives, cameras around them, ground truth."""
    from langsurf.synth import SynthConfig, generate  # open3d is slow to import: only when this command runs

    timer = Timer()
    config = SynthConfig(seed=seed, views=views, width=width, height=height, objects=objects, arc=arc)
    with progress_display(quiet) as progress:
        result = generate(out, config, progress, force=force)
    summary = {
        "out": str(out),
        "views": result.views,
        "size": f"{width}x{height}",
        "objects": len(result.instances),
        "categories": result.categories,
        "instances": [f"{i.category} {i.primitive}" for i in result.instances],
        "labelled_views": len(result.label_files),
        "sparse_points": result.sparse_points,
        "seconds": round(timer.seconds, 2),
    }
    print_summary(f"synthetic scene written to {out}", summary, as_json)
