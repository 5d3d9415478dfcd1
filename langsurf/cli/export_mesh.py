"""`langsurf export-mesh DATA --out mesh.ply`: TSDF fusion of the rendered depth of the newest stage PLY."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from langsurf import scene_folder
from langsurf.cli.common import BackendOpt, DataArg, JsonOpt, QuietOpt, SceneOpt, ViewsOpt, print_summary, progress_display
from langsurf.stages.export_mesh import ExportMeshConfig, ExportMeshPaths, run_export_mesh

_D = ExportMeshConfig()


def export_mesh(
    data: DataArg = Path("."),
    out: Annotated[Path, typer.Option("--out", help="Triangle mesh PLY to write (its folder must exist); provenance in a .json beside it.")] = Path("mesh.ply"),
    ply: Annotated[Optional[Path], typer.Option("--ply", help="Gaussian PLY (default: the newest of DATA/stage3.ply, stage2.ply, stage1.ply).")] = None,
    scene: SceneOpt = None,
    voxel_size: Annotated[Optional[float], typer.Option("--voxel-size", help="TSDF voxel in world units. Default: 1/256 of the scene's diameter (camera ring).")] = None,
    sdf_trunc: Annotated[Optional[float], typer.Option("--sdf-trunc", help="TSDF truncation in world units. Default: 4 voxels.")] = None,
    depth_limit: Annotated[Optional[float], typer.Option("--depth-limit", help="Ignore depths beyond this (world units). Default: the scene's diameter.")] = None,
    keep_clusters: Annotated[float, typer.Option("--keep-clusters", help="Keep connected parts with at least this share of the largest part's triangles (0 = all).")] = _D.keep_clusters,
    views: ViewsOpt = _D.views,
    backend: BackendOpt = _D.backend,
    text: Annotated[Optional[str], typer.Option("--text", help="Colour the vertices by this query's relevancy (turbo; needs stage 2 or 3).")] = None,
    keep_query: Annotated[bool, typer.Option("--keep-query", help="With --text: keep only the mesh part near the selected Gaussians.")] = False,
    instance: Annotated[Optional[str], typer.Option("--instance", help="With --text: best or an instance index (0 = the largest), as in query.")] = None,
    quiet: QuietOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Fuse the rendered unbiased depth (PGSR) and colour of the training views into a coloured triangle mesh."""
    paths = ExportMeshPaths(scene=scene or data / scene_folder.SCENE, out=out, ply=ply)
    config = ExportMeshConfig(voxel_size=voxel_size, sdf_trunc=sdf_trunc, depth_limit=depth_limit, keep_clusters=keep_clusters, views=views, backend=backend,
                             text=text, keep_query=keep_query, instance=instance)  # fmt: skip
    with progress_display(quiet) as progress:
        r = run_export_mesh(paths, config, progress)
    summary = {
        "out": r.out, "ply": r.ply, "views": r.views, "vertices": r.vertices, "triangles": r.triangles,
        "voxel_size": r.voxel_size, "sdf_trunc": r.sdf_trunc, "depth_limit": r.depth_limit, "seconds": round(r.seconds, 2),
    }
    print_summary("export-mesh", summary, as_json)
