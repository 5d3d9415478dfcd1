"""`langsurf synth OUT`: a procedural textured room with coloured objects, true poses and ground truth."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from langsurf.cli.common import JsonOpt, QuietOpt, Timer, print_summary, progress_display


def synth(
    out: Annotated[Path, typer.Argument(help="Folder to create (absent or empty): images/, sparse/0 (true poses), gt/.")],
    seed: Annotated[int, typer.Option(help="Seed of the layout: object shapes, colours and positions, cameras, textures.")] = 0,
    views: Annotated[int, typer.Option(min=2, max=1000, help="Number of views, on a ring around and above the objects.")] = 24,
    width: Annotated[int, typer.Option(help="Image width in pixels.")] = 320,
    height: Annotated[int, typer.Option(help="Image height in pixels.")] = 240,
    objects: Annotated[int, typer.Option(help="Number of objects (2-9, 2-11 with --colours all); at least one colour is used twice.")] = 6,
    arc: Annotated[float, typer.Option(help="Degrees of the ring the cameras cover (360: all around).")] = 360.0,
    preset: Annotated[str, typer.Option(help="Light and materials: easy (soft light, light room, plain objects) or hard (strong sun with cast shadows, dark room, patterned and glossy objects, black and white ones too); the options below override it.")] = "easy",
    ambient: Annotated[Optional[float], typer.Option(help="Light reaching every surface, shadowed ones too (easy 0.62, hard 0.3).")] = None,
    sun: Annotated[Optional[float], typer.Option(help="Directional light with cast shadows, times cos(normal, light) (easy 0.38, hard 0.75).")] = None,
    room: Annotated[Optional[str], typer.Option(help="Floor and wall tones: light, dark or bright (easy light, hard dark).")] = None,
    pattern: Annotated[Optional[str], typer.Option(help="Object textures: plain, checker, stripes, blotches, or mixed (one drawn per object; hard).")] = None,
    pattern_shade: Annotated[Optional[float], typer.Option(help="L* offset of the pattern's second shade (0: -25 or +20 drawn per object).")] = None,
    specular: Annotated[Optional[float], typer.Option(help="Strength of white highlights on glossy objects (easy 0, hard 0.4); makes colour view-dependent.")] = None,
    colours: Annotated[Optional[str], typer.Option(help="Object colours: chromatic (easy) or all (also black and white; hard).")] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace OUT if it is not empty.")] = False,
    as_json: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Render a synthetic scene: a textured room with coloured primitives, cameras around them, ground truth."""
    from langsurf.synth import generate, preset_config  # open3d is slow to import: only when this command runs

    timer = Timer()
    config = preset_config(
        preset, seed=seed, views=views, width=width, height=height, objects=objects, arc=arc, ambient=ambient, sun=sun,
        room=room, pattern=pattern, pattern_shade=pattern_shade, specular=specular, colours=colours,
    )
    with progress_display(quiet) as progress:
        result = generate(out, config, progress, force=force)
    summary = {
        "out": str(out),
        "views": result.views,
        "image_size": f"{width}x{height}",
        "preset": preset,
        "objects": len(result.instances),
        "categories": result.categories,
        "instances": [f"{i.category} {i.primitive}" + ("" if i.pattern == "plain" else f" {i.pattern}") for i in result.instances],
        "labelled_views": len(result.label_files),
        "sparse_points": result.sparse_points,
        "seconds": round(timer.seconds, 2),
    }
    print_summary(f"synthetic scene written to {out}", summary, as_json)
