"""`langsurf export-mesh`: a triangle mesh from the Gaussians by TSDF fusion of their rendered depth.

Each training view of the newest stage PLY (stage3 > stage2 > stage1, or `--ply`) is rendered; PGSR's
unbiased depth D(u) = d / (-N . K^-1 [u, v, 1]) (d the blended plane distance, N the blended camera-space
normal, which faces the camera) and the rendered colour are fused in Open3D's ScalableTSDFVolume. Marching
cubes gives the mesh; connected clusters smaller than `keep_clusters` x the largest are dropped.

Defaults scale to the scene: with R = 1 / scene.scale (the radius the camera centres normalise to), the voxel
is 2R / 256, the truncation 4 voxels and the depth limit 2R. Pixels with alpha <= 0.5 are not fused.

`--text T` colours each vertex by the relevancy (turbo) of its nearest Gaussian (field.answer on the same PLY,
which then needs lang_* properties); `--keep-query` keeps only the triangles whose three vertices' nearest
Gaussians are selected (`--instance` narrows the selection as in `query`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from scipy.spatial import cKDTree

from langsurf import field as field_mod
from langsurf import query3d as q3
from langsurf import scene_folder
from langsurf.errors import Interrupted, LangsurfError
from langsurf.formats import gaussians as ply_format
from langsurf.formats import mesh as mesh_format
from langsurf.formats.common import file_digest
from langsurf.progress import Progress, no_progress
from langsurf.splat.rasterize import RenderCamera, RenderOutput
from langsurf.training.common import background_tensor, data_to_gaussians, render_view

STAGES_NEWEST_FIRST = (3, 2, 1)
MIN_ALPHA = 0.5


@dataclass
class ExportMeshPaths:
    scene: Path
    out: Path
    ply: Path | None = None  # default: the newest stage PLY beside scene.h5


@dataclass
class ExportMeshConfig:
    voxel_size: float | None = None  # world units; default 2R / 256
    sdf_trunc: float | None = None  # world units; default 4 voxels
    depth_limit: float | None = None  # world units; default 2R
    keep_clusters: float = 0.05  # keep connected clusters with at least this share of the largest one's triangles
    views: str = "train"  # the views fused (see scene_folder.select_views)
    backend: str = "auto"
    text: str | None = None  # colour the vertices by this query's relevancy
    keep_query: bool = False  # with text: keep only the part near the selected Gaussians
    instance: str | None = None  # with text: None | best | index, as in `query --instance`
    threshold: float = q3.DEFAULT_THRESHOLD


@dataclass
class ExportMeshResult:
    out: Path
    ply: Path
    views: int
    vertices: int
    triangles: int
    voxel_size: float
    sdf_trunc: float
    depth_limit: float
    seconds: float


def newest_stage_ply(data: Path) -> Path:
    """DATA/stage3.ply, else stage2.ply, else stage1.ply; a LangsurfError when there is none."""
    path = scene_folder.newest_stage_ply(data, STAGES_NEWEST_FIRST)
    if path is not None:
        return path
    raise LangsurfError(f"{data / scene_folder.stage_ply(1)}: not found; run `langsurf train {data} --stage 1` first")


def unbiased_depth(out: RenderOutput, camera: RenderCamera) -> Tensor:  # [H, W]
    """PGSR's depth of the rendered plane through each pixel centre; 0 where alpha <= MIN_ALPHA or the plane is
    seen edge-on. The blended d and N carry the same alpha weights, so their ratio needs no division by alpha."""
    h, w = out.alpha.shape
    v, u = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
    rays = torch.stack([u, v, torch.ones_like(u)], dim=-1) @ torch.linalg.inv(camera.K).T  # [H, W, 3], z = 1
    facing = -(out.normal * rays).sum(-1)  # alpha x cos of the angle between the normal and the ray, x |ray|
    valid = (out.alpha > MIN_ALPHA) & (facing > 0.05 * out.alpha * rays.norm(dim=-1))
    return torch.where(valid, out.plane_distance / facing.clamp_min(1e-9), torch.zeros_like(facing))


def run_export_mesh(paths: ExportMeshPaths, config: ExportMeshConfig, progress: Progress = no_progress) -> ExportMeshResult:
    import open3d as o3d  # imported here: a second or so, and only this stage needs it

    start = time.perf_counter()
    _check(paths, config)
    scene = scene_folder.read_scene(paths.scene)
    ply = paths.ply or newest_stage_ply(paths.scene.parent)
    data = ply_format.read(scene_folder.require(ply, f"`langsurf train {paths.scene.parent}`"))
    options = data.provenance.get("options", {})
    radius = 1.0 / scene.scale
    voxel = config.voxel_size or 2 * radius / 256
    trunc = config.sdf_trunc or 4 * voxel
    depth_limit = config.depth_limit or 2 * radius
    views, _ = scene_folder.load_views(paths.scene, scene, scene_folder.scene_downscale(scene, options.get("downscale")))
    selected = scene_folder.select_views(views, [], config.views, options.get("eval_split", scene_folder.DEFAULT_EVAL_SPLIT))
    if not selected:
        raise LangsurfError(f"--views {config.views}: no such views in {paths.scene} (trained with --eval-split none? use --views all)")
    g = data_to_gaussians(data)
    background = background_tensor(options.get("background", "black"))
    volume = o3d.pipelines.integration.ScalableTSDFVolume(
        voxel_length=voxel, sdf_trunc=trunc, color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8
    )
    try:
        with torch.no_grad():
            for k, (_, view) in enumerate(selected):
                cam = view.camera
                out = render_view(g, cam, data.sh_degree, background, config.backend)
                depth = unbiased_depth(out, cam).numpy().astype(np.float32)
                color = (out.color.clamp(0, 1).numpy() * 255).round().astype(np.uint8)
                rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
                    o3d.geometry.Image(np.ascontiguousarray(color)), o3d.geometry.Image(depth),
                    depth_scale=1.0, depth_trunc=depth_limit, convert_rgb_to_intensity=False,
                )
                K = cam.K.double().numpy()
                # Open3D puts pixel index u at fx x / z + cx; here pixel u's centre is at u + 0.5.
                intrinsic = o3d.camera.PinholeCameraIntrinsic(cam.width, cam.height, K[0, 0], K[1, 1], K[0, 2] - 0.5, K[1, 2] - 0.5)
                volume.integrate(rgbd, intrinsic, cam.viewmat.double().numpy())
                progress("fuse views", k + 1, len(selected))
    except KeyboardInterrupt:
        raise Interrupted(f"export-mesh stopped while fusing view {k + 1} of {len(selected)}: {paths.out} was not written; run the same command again") from None
    mesh = _keep_largest_clusters(volume.extract_triangle_mesh(), config.keep_clusters)
    vertices = np.asarray(mesh.vertices, dtype=np.float32)
    if len(mesh.triangles) == 0:
        raise LangsurfError(f"{ply}: the fused mesh is empty; is --depth-limit {depth_limit:.3g} too short or --voxel-size {voxel:.3g} too large?")
    provenance = {
        "ply": str(ply), "inputs": {"ply": file_digest(ply), "scene": file_digest(paths.scene)},
        "options": {"voxel_size": voxel, "sdf_trunc": trunc, "depth_limit": depth_limit, "keep_clusters": config.keep_clusters, "views": config.views},
    }
    result = mesh_format.Mesh(
        vertices, (np.asarray(mesh.vertex_colors) * 255).round().astype(np.uint8), np.asarray(mesh.triangles, dtype=np.int32), provenance
    )
    if config.text is not None:
        result = query_mesh(result, field_mod.read_field(paths.scene.parent, ply), config)
    mesh_format.write(paths.out, result)
    return ExportMeshResult(
        paths.out, ply, len(selected), len(result.vertices), len(result.triangles), voxel, trunc, depth_limit, time.perf_counter() - start
    )


def query_mesh(mesh: mesh_format.Mesh, fld: field_mod.Field, config: ExportMeshConfig) -> mesh_format.Mesh:
    """`mesh` coloured by the relevancy of each vertex's nearest Gaussian to `config.text`; with `keep_query`, only
    the triangles whose vertices' nearest Gaussians are all selected (unused vertices dropped)."""
    ans = field_mod.answer(fld, config.text or "", config.threshold, "auto", config.instance)
    _, nearest = cKDTree(fld.gaussians.means).query(mesh.vertices)  # [V]
    colors = (scene_folder.turbo(ans.selection.relevancy[nearest][None])[0] * 255).round().astype(np.uint8)
    provenance = {**mesh.provenance, "query": {"text": config.text, "keep_query": config.keep_query, "instance": ans.instance, "selected": int(ans.mask.sum())}}
    if not config.keep_query:
        return mesh_format.Mesh(mesh.vertices, colors, mesh.triangles, provenance)
    triangles = mesh.triangles[ans.mask[nearest][mesh.triangles].all(axis=1)]
    if len(triangles) == 0:
        raise LangsurfError(f"--text {config.text!r} --keep-query: no part of the mesh is near the selected Gaussians; try without --keep-query")
    used, remapped = np.unique(triangles, return_inverse=True)
    return mesh_format.Mesh(mesh.vertices[used], colors[used], remapped.reshape(-1, 3).astype(np.int32), provenance)


def _check(paths: ExportMeshPaths, config: ExportMeshConfig) -> None:
    for name, value in (("--voxel-size", config.voxel_size), ("--sdf-trunc", config.sdf_trunc), ("--depth-limit", config.depth_limit)):
        if value is not None and not value > 0:
            raise LangsurfError(f"{name} {value}: must be positive (world units), or left out to scale to the scene")
    if not 0 <= config.keep_clusters <= 1:
        raise LangsurfError(f"--keep-clusters {config.keep_clusters}: must be between 0 (keep all) and 1 (the largest only)")
    if config.keep_query and config.text is None:
        raise LangsurfError("--keep-query keeps the part that answers --text; give --text too")
    if not paths.out.parent.is_dir():
        raise LangsurfError(f"--out {paths.out}: folder {paths.out.parent} does not exist; create it or choose another path")
    if paths.out.suffix.lower() != ".ply":
        raise LangsurfError(f"--out {paths.out}: the mesh is written as PLY; give a path ending in .ply")


def _keep_largest_clusters(mesh: object, share: float) -> object:
    """`mesh` without the connected clusters whose triangle count is below `share` x the largest's."""
    clusters, counts, _ = mesh.cluster_connected_triangles()
    counts = np.asarray(counts)
    if len(counts) == 0:
        return mesh
    small = counts < share * counts.max()
    mesh.remove_triangles_by_mask(small[np.asarray(clusters)])
    mesh.remove_unreferenced_vertices()
    return mesh
