"""`langsurf colmap DATA`: camera poses and sparse points (SfM or import) -> DATA/scene.h5."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Literal, Optional

import typer

from langsurf.cli.common import DataArg, ForceOpt, JsonOpt, QuietOpt, print_summary, progress_display
from langsurf.stages.colmap import MAPPERS, MATCHERS, SFM_CAMERA_MODELS, SOURCES, ColmapConfig, run_colmap

_DEFAULTS = ColmapConfig()


def colmap(
    data: DataArg = Path("."),
    source: Annotated[
        Literal[SOURCES],
        typer.Option(
            "--from",
            help="Where the poses come from: auto (sparse/0 -> colmap, transforms.json -> transforms, *.camera -> "
            "strecha, else photos), photos (SfM from DATA/images), colmap (DATA/sparse/0, binary or text), "
            "transforms (nerfstudio / instant-ngp transforms.json), strecha (.camera files).",
        ),
    ] = _DEFAULTS.source,
    matcher: Annotated[
        Literal[MATCHERS],
        typer.Option(
            help="Feature matching: auto (exhaustive up to 150 images, sequential beyond), exhaustive, sequential "
            "(video-like order), spatial (needs GPS priors in the images).",
        ),
    ] = _DEFAULTS.matcher,
    mapper: Annotated[
        Literal[MAPPERS],
        typer.Option(help="SfM mapper: incremental (robust) or global (GLOMAP-style; faster, can fail silently on hard sets)."),
    ] = _DEFAULTS.mapper,
    camera_model: Annotated[
        Literal[SFM_CAMERA_MODELS],
        typer.Option(help="COLMAP camera model SfM estimates (SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV, FULL_OPENCV); the output is undistorted to PINHOLE."),
    ] = _DEFAULTS.camera_model,
    single_camera: Annotated[
        Optional[bool],
        typer.Option(
            "--single-camera/--per-image-camera",
            help="One camera (intrinsics) for all photos, or one per photo. Default: one when all photos share a size.",
            show_default=False,
        ),
    ] = _DEFAULTS.single_camera,
    max_image_size: Annotated[
        int, typer.Option(help="SIFT runs on photos downscaled to this longest side, in px (COLMAP's own default: 3200).")
    ] = _DEFAULTS.max_image_size,
    threads: Annotated[int, typer.Option(help="CPU threads for COLMAP; -1 uses all cores.")] = _DEFAULTS.threads,
    force: ForceOpt = False,
    as_json: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Camera poses and sparse points for a scene folder, written to DATA/scene.h5 (undistorted, pinhole).

    From photos in DATA/images: SIFT features, matching and incremental mapping with pycolmap on the CPU; the
    model stays in DATA/sparse/0 (COLMAP binary) and the undistorted images in DATA/undistorted/images.
    From existing poses (a COLMAP model, transforms.json, Strecha .camera files): imported, undistorted when
    the source has lens distortion, and given sparse points by triangulating SIFT matches when it has none.
    A rerun with unchanged inputs and options does nothing (--force redoes it).
    """
    config = ColmapConfig(
        source=source, matcher=matcher, mapper=mapper, camera_model=camera_model, single_camera=single_camera,
        max_image_size=max_image_size, threads=threads, force=force,
    )
    with progress_display(quiet) as progress:
        result = run_colmap(data, config, progress)
    for note in result.notes:
        print(f"note: {note}", file=sys.stderr)
    summary = {
        "scene": result.scene_path,
        "source": result.source,
        "up_to_date": result.up_to_date,
        "images": result.images,
        "registered": result.registered,
        "skipped": result.skipped,
        "points": result.points,
        "mean_reprojection_error": result.mean_reprojection_error,
        "seconds": round(result.seconds, 2),
    }
    print_summary("langsurf colmap", summary, as_json)
