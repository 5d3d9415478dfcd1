"""export-mesh acceptance on a synthetic scene: Chamfer and F-score of the mesh of each stage PLY present
against the ground-truth surface points that some training view sees, and the time of the export.

    python bench/mesh.py DATA [--json]     (DATA made by `langsurf synth` and trained with `langsurf train`)

Issue 20's targets: Chamfer < 1% of the visible points' bounding-box diagonal, F-score at tau = 0.05
(world units, as `evaluate`; also printed at 0.05 in normalised scene units, the reading of an earlier session) >= 0.8, at most 60 s for 24 views of 320x240. With a language field (stage 2/3),
per category of the scene, `--text C --keep-query` (query_mesh on the stage's fused mesh): the share of C's
visible ground-truth surface within tau (0.05 world units, as `evaluate`) of the kept mesh (target >= 90%) and the share of the rest's
(objects of other categories and the room; target <= 5%).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from langsurf import field as field_mod
from langsurf import query3d as q3
from langsurf import scene_folder
from langsurf.formats import gaussians as ply_format
from langsurf.formats import mesh as mesh_format
from langsurf.stages.export_mesh import ExportMeshConfig, ExportMeshPaths, query_mesh, run_export_mesh
from langsurf.synth import ground_truth


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("data", type=Path)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    scene = scene_folder.read_scene(args.data / scene_folder.SCENE)
    tau = q3.TAU  # world units, as evaluate and bench/ablation.py
    gt = ground_truth.read_points(args.data)
    rows, keep_rows = [], []
    for stage in (1, 2, 3):
        ply = args.data / scene_folder.stage_ply(stage)
        if not ply.is_file():
            continue
        test = set(ply_format.read_provenance(ply).get("test_views", []))
        seen = ground_truth.visible(args.data, gt.xyz, [img.name for img in scene.images if img.name not in test])
        points = gt.xyz[seen]
        diagonal = float(np.linalg.norm(points.max(0) - points.min(0)))
        with tempfile.TemporaryDirectory() as tmp:
            r = run_export_mesh(ExportMeshPaths(args.data / scene_folder.SCENE, Path(tmp) / "mesh.ply", ply), ExportMeshConfig())
            mesh = mesh_format.read(r.out)
        if stage >= 2 and "lang" in ply_format.read(ply).features:
            keep_rows.extend(keep_query_rows(args.data, ply, mesh, gt, seen, tau, stage))
        s = ground_truth.surface_scores(mesh.vertices, points, tau)
        normalised = ground_truth.surface_scores(mesh.vertices, points, 0.05 / scene.scale)  # tau 0.05 in normalised units
        tight = ground_truth.surface_scores(mesh.vertices, points, r.voxel_size)  # a stricter view: tau = one voxel
        rows.append({
            "stage": stage, "views": r.views, "triangles": r.triangles, "seconds": round(r.seconds, 2), "gt_points": len(points),
            "chamfer": s.chamfer, "chamfer_of_diagonal": s.chamfer / diagonal, "precision": s.precision, "recall": s.recall,
            "fscore": s.fscore, "tau": tau, "fscore_normalised_tau": normalised.fscore, "voxel": r.voxel_size, "fscore_voxel": tight.fscore,
        })
    if args.json:
        print(json.dumps({"mesh": rows, "keep_query": keep_rows}))
        return
    print(f"stage  views  triangles  seconds  chamfer  % of diag  precision  recall  F@tau  F@norm  F@voxel  (tau = {tau} world units;"
          f" norm: 0.05 normalised = {0.05 / scene.scale:.3f} world)")
    for r in rows:
        print(f"{r['stage']:>5}  {r['views']:>5}  {r['triangles']:>9}  {r['seconds']:>7.1f}  {r['chamfer']:7.4f}  {100 * r['chamfer_of_diagonal']:8.2f}%"
              f"  {r['precision']:9.3f}  {r['recall']:6.3f}  {r['fscore']:.3f}  {r['fscore_normalised_tau']:6.3f}  {r['fscore_voxel']:7.3f}")

    if keep_rows:
        print(f"\n--keep-query (tau = {tau} world units, as evaluate): share of the visible ground truth within tau of the kept mesh")
        print("stage  text        object   rest   triangles")
        for r in keep_rows:
            print(f"{r['stage']:>5}  {r['text']:<10} {r['object']:7.3f} {r['rest']:6.3f}   {r['triangles']:>9}")


def keep_query_rows(data: Path, ply: Path, mesh: mesh_format.Mesh, gt: ground_truth.SurfacePoints, seen: np.ndarray, tau: float, stage: int) -> list[dict]:
    """Per category: `--keep-query`'s mesh against the visible ground truth of that category and of the rest."""
    fld = field_mod.read_field(data, ply)
    categories = json.loads((data / "gt" / "scene.json").read_text())["categories"]
    rows = []
    for k, text in enumerate(categories):
        kept = query_mesh(mesh, fld, ExportMeshConfig(text=text, keep_query=True))
        near = cKDTree(kept.vertices).query(gt.xyz[seen])[0] <= tau  # [visible points]
        mine = gt.label[seen] == k
        rows.append({"stage": stage, "text": text, "object": float(near[mine].mean()), "rest": float(near[~mine].mean()), "triangles": len(kept.triangles)})
    return rows


if __name__ == "__main__":
    main()
