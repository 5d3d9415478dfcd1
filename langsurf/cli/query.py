"""`langsurf query DATA --text TEXT --heatmaps DIR`: where a text is in the views (2D, from hcam.h5)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from langsurf import scene_folder
from langsurf.cli.common import DataArg, JsonOpt, Level, QuietOpt, SceneOpt, ViewsOpt, print_summary, print_view_rows, progress_display
from langsurf.stages.query import QueryConfig, QueryPaths, run_query

_D = QueryConfig(text="")


def query(
    data: DataArg = Path("."),
    text: Annotated[str, typer.Option("--text", help='What to look for, e.g. "red" (the built-in palette encoder knows colour words only).')] = "",
    heatmaps: Annotated[Path, typer.Option("--heatmaps", help="Folder for the heatmap, mask and overlay PNGs per view and query.csv / query.json.")] = Path("heatmaps"),
    out: Annotated[Optional[Path], typer.Option("--out", help="PLY point cloud of the 3D answer: needs `langsurf train --stage 2`, not in this version yet.")] = None,
    views: ViewsOpt = _D.views,
    level: Annotated[Level, typer.Option("--level", help="Mask level: auto (per view, the one with the highest relevancy, as LangSplat's mIoU), s, m or l.")] = Level(_D.level),
    threshold: Annotated[float, typer.Option("--threshold", help="Mask threshold on the min-max normalised relevancy.")] = _D.threshold,
    scene: SceneOpt = None,
    hcam: Annotated[Optional[Path], typer.Option("--hcam", help=f"hcam.h5 with the segment features (default DATA/{scene_folder.HCAM}).")] = None,
    source: Annotated[str, typer.Option("--source", help="auto: the language field of the newest stage3.ply/stage2.ply rendered at the views when one exists, else hcam.h5; field; hcam: hcam.h5's segment features (before 3D training).")] = _D.source,
    force: Annotated[bool, typer.Option("--force", help="Write into a --heatmaps folder that holds other files.")] = False,
    quiet: QuietOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Relevancy of a text to every s/m/l segment of hcam.h5 (LERF/LangSplat), per view: a heatmap, the mask of
    the answer and an overlay on the photo. Works before any 3D training; the 3D answer (--out) needs stage 2."""
    paths = QueryPaths(scene=scene or data / scene_folder.SCENE, hcam=hcam or data / scene_folder.HCAM, heatmaps=heatmaps, out_ply=out)
    config = QueryConfig(text=text, views=views, level=level.value, threshold=threshold, force=force, source=source)
    with progress_display(quiet) as progress:
        result = run_query(paths, config, progress)
    if not as_json:
        print_view_rows(result.rows, [
            ("split", lambda r: f"{r['split']:<5}"), ("level", lambda r: f"{r['level']:<5}"),
            ("max relevancy", lambda r: f"{r['max_relevancy']:13.3f}"), ("mask area", lambda r: f"{100 * r['mask_area']:8.1f}%"),
        ])  # fmt: skip
    summary = {
        "text": result.text,
        "encoder": result.encoder,
        "views": len(result.rows),
        "level": ", ".join(f"{lv} ({n})" for lv, n in result.levels.items()),
        "max_relevancy": result.max_relevancy,
        "map_size": f"{result.width}x{result.height}",
        "heatmaps": result.heatmaps,
        "seconds": round(result.seconds, 2),
    }
    if as_json:
        summary.update(level=result.levels, per_view=result.rows)
    print_summary("query", summary, as_json)
    if result.max_relevancy <= 0.5 and not quiet:
        typer.echo(f"note: no segment is closer to {result.text!r} than to the canonical negatives in any view; the masks are the least unlikely regions, not a match", err=True)
