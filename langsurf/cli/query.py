"""`langsurf query DATA --text TEXT`: where a text is, in the views (--heatmaps DIR, from hcam.h5) or in 3D
(--out pc.ply / --heatmap PLY, from the stage-2/3 Gaussians)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal, Optional

import typer

from langsurf import scene_folder
from langsurf.cli.common import DataArg, JsonOpt, Level, QuietOpt, SceneOpt, ViewsOpt, print_summary, print_view_rows, progress_display
from langsurf.relevancy_maps import SOURCES
from langsurf.stages.query import Query3DConfig, Query3DPaths, QueryConfig, QueryPaths, run_query, run_query_3d

_D = QueryConfig(text="")
_D3 = Query3DConfig(text="")

PlyOpt = Annotated[Optional[Path], typer.Option("--ply", help="Gaussian PLY with language features (default: the newest of DATA/stage3.ply, DATA/stage2.ply).")]
AutoencoderOpt = Annotated[Optional[Path], typer.Option("--autoencoder", help=f"autoencoder.h5 that made the latents (default DATA/{scene_folder.AUTOENCODER}).")]
ThresholdOpt = Annotated[
    Optional[float],
    typer.Option("--threshold", help=f"2D: on the min-max normalised relevancy (default {_D.threshold}); 3D: on the raw relevancy (default {_D3.threshold}: closer to the text than to every canonical negative)."),
]
InstanceOpt = Annotated[
    Optional[str],
    typer.Option("--instance", help="3D: cluster the answer by instance features (stage 3): best (highest relevancy), all (one PLY per instance), or an index (0 = the largest)."),
]
SourceOpt = Annotated[
    Literal[SOURCES],
    typer.Option("--source", help="2D maps: auto (the language field of the newest stage3.ply/stage2.ply rendered at the views when one exists, else hcam.h5), field, or hcam (hcam.h5's segment features: before 3D training)."),
]
LevelOpt = Annotated[Level, typer.Option("--level", help="Level: auto (2D: the coarsest level whose relevancy is about the highest; 3D: the level with the highest mean of its 64 highest relevancies), max (LangSplat's rule, made for CLIP: the highest; in 3D as auto), s, m or l.")]


def query(
    data: DataArg = Path("."),
    text: Annotated[str, typer.Option("--text", help='What to look for, e.g. "red" (the built-in palette encoder knows colour words only).')] = "",
    heatmaps: Annotated[Path, typer.Option("--heatmaps", help="Folder for the heatmap, mask and overlay PNGs per view and query.csv / query.json.")] = Path("heatmaps"),
    out: Annotated[Optional[Path], typer.Option("--out", help="3D answer: point cloud PLY of the selected Gaussians (x y z, red green blue, relevancy); needs stage 2.")] = None,
    heatmap: Annotated[Optional[Path], typer.Option("--heatmap", help="3D: point cloud PLY of every Gaussian coloured by relevancy (turbo).")] = None,
    instance: InstanceOpt = None,
    ply: PlyOpt = None,
    autoencoder: AutoencoderOpt = None,
    exact: Annotated[bool, typer.Option("--exact", help="3D: decode every Gaussian's latent instead of the tabulated relevancy (slow; the same selection).")] = False,
    views: ViewsOpt = _D.views,
    level: LevelOpt = Level(_D.level),
    threshold: ThresholdOpt = None,
    scene: SceneOpt = None,
    hcam: Annotated[Optional[Path], typer.Option("--hcam", help=f"hcam.h5 with the segment features (default DATA/{scene_folder.HCAM}).")] = None,
    source: SourceOpt = _D.source,
    force: Annotated[bool, typer.Option("--force", help="Write into a --heatmaps folder that holds other files.")] = False,
    quiet: QuietOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Relevancy of a text (LERF/LangSplat). With --out/--heatmap: the Gaussians of stage 2/3 that answer it, as a
    point cloud. Otherwise per view from hcam.h5's s/m/l segments: a heatmap, the mask of the answer and an overlay."""
    if out is not None or heatmap is not None:
        _query_3d(data, text, out, heatmap, instance, ply, autoencoder, exact, level, threshold, quiet, as_json)
        return
    paths = QueryPaths(scene=scene or data / scene_folder.SCENE, hcam=hcam or data / scene_folder.HCAM, heatmaps=heatmaps)
    config = QueryConfig(text=text, views=views, level=level.value, threshold=_D.threshold if threshold is None else threshold, force=force,
                         source=source)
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


def _query_3d(data: Path, text: str, out: Path | None, heatmap: Path | None, instance: str | None, ply: Path | None,
              autoencoder: Path | None, exact: bool, level: Level, threshold: float | None, quiet: bool, as_json: bool) -> None:
    paths = Query3DPaths(data=data, out=out, heatmap=heatmap, ply=ply, autoencoder=autoencoder)
    config = Query3DConfig(text=text, level=level.value, threshold=_D3.threshold if threshold is None else threshold, instance=instance, exact=exact)
    r = run_query_3d(paths, config)
    summary = {
        "text": r.text, "gaussians_ply": r.ply, "level": r.level, "threshold": r.threshold, "count": r.count,
        "of": r.gaussians, "max_relevancy": round(r.max_relevancy, 4), "bbox": r.bbox, "files": ", ".join(map(str, r.files)) or "none",
        "seconds": round(r.seconds, 3),
    }
    if r.instance_sizes is not None:
        summary.update(instance=r.instance, instance_sizes=r.instance_sizes)
    if as_json:
        summary["files"] = [str(f) for f in r.files]
    print_summary("query", summary, as_json)
    if r.count == 0 and not quiet:
        typer.echo(f"note: no Gaussian is more relevant to {text!r} than the threshold {r.threshold} (highest {r.max_relevancy:.3f}); nothing written", err=True)
