"""generate(): render a layout and write images, the true COLMAP model and the ground truth (layout: see the
package docstring)."""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from langsurf.formats import ply
from langsurf.formats.common import staged_folder
from langsurf.progress import Progress, no_progress
from langsurf.synth.labels import view_labels
from langsurf.synth.layout import LOOK_AT, ROOM_HALF, ROOM_HEIGHT, Instance, Layout, SynthConfig, make_layout
from langsurf.synth.render import Renderer

FORMAT = "langsurf.synth"
FORMAT_VERSION = 1
SPARSE_POINTS_PER_VIEW = 150
OBJECT_POINT_DENSITY = 6000.0  # labelled surface points per square metre on objects
ROOM_POINT_DENSITY = 150.0  # ... on the floor and walls


@dataclass
class SynthResult:
    out_dir: Path
    images: list[Path]  # OUT/images/view_*.png, in view order
    label_files: list[Path]  # OUT/gt/labels/view_*.json
    views: int
    categories: list[str]
    instances: list[Instance]
    sparse_points: int  # points in OUT/sparse/0/points3D.txt
    labelled_points: int  # points in OUT/gt/points.ply
    seconds: float


def generate(out_dir: str | os.PathLike, config: SynthConfig = SynthConfig(), progress: Progress = no_progress, force: bool = False) -> SynthResult:
    """Render the scene of `config` into out_dir (which must be absent or empty, unless `force` replaces it).

    Everything is written into a temporary folder beside out_dir and renamed at the end, so a failure leaves
    nothing half-written.
    """
    start = time.perf_counter()
    out = Path(out_dir)
    layout = make_layout(config)
    with staged_folder(out, force) as tmp:
        result = _write_all(tmp, layout, progress)
    return dataclasses.replace(
        result,
        out_dir=out,
        images=[out / p.relative_to(tmp) for p in result.images],
        label_files=[out / p.relative_to(tmp) for p in result.label_files],
        seconds=time.perf_counter() - start,
    )


def view_names(n: int) -> list[str]:
    digits = max(3, len(str(n - 1)))
    return [f"view_{k:0{digits}d}" for k in range(n)]


def _write_all(root: Path, layout: Layout, progress: Progress) -> SynthResult:
    cfg = layout.config
    renderer = Renderer(layout)
    names = view_names(cfg.views)
    for sub in ("images", "sparse/0", "gt/depth", "gt/normal", "gt/instance", "gt/category", "gt/labels"):
        (root / sub).mkdir(parents=True)
    category_of = np.array([i.category_id for i in layout.instances] + [-1], np.int16)  # index -1 -> -1
    rng = np.random.default_rng([cfg.seed, 3])
    images, label_files, sparse_xyz, sparse_rgb = [], [], [], []
    for k, ((R, t), name) in enumerate(zip(layout.poses, names)):
        view = renderer.render(R, t)
        image = root / "images" / f"{name}.png"
        cv2.imwrite(str(image), cv2.cvtColor(view.color, cv2.COLOR_RGB2BGR))
        images.append(image)
        np.save(root / "gt/depth" / f"{name}.npy", view.depth)
        np.save(root / "gt/normal" / f"{name}.npy", view.normal)
        np.save(root / "gt/instance" / f"{name}.npy", view.instance)
        np.save(root / "gt/category" / f"{name}.npy", category_of[view.instance])
        if k % cfg.label_every == 0:
            labels = view_labels(image.name, view.instance, layout.categories, [i.category_id for i in layout.instances])
            label_files.append(root / "gt/labels" / f"{name}.json")
            label_files[-1].write_text(json.dumps(labels))
        xyz, rgb = _sample_view_points(layout, R, t, view.depth, view.color, rng)
        sparse_xyz.append(xyz)
        sparse_rgb.append(rgb)
        progress("render views", k + 1, cfg.views)
    sparse = (np.concatenate(sparse_xyz), np.concatenate(sparse_rgb))
    _write_colmap_text(root / "sparse/0", layout, names, *sparse)
    labelled = _write_labelled_points(root / "gt/points.ply", layout, renderer, rng)
    (root / "gt/scene.json").write_text(json.dumps(_scene_json(layout, names), indent=1))
    return SynthResult(root, images, label_files, cfg.views, list(layout.categories), layout.instances, len(sparse[0]), labelled, 0.0)


def _sample_view_points(
    layout: Layout, R: np.ndarray, t: np.ndarray, depth: np.ndarray, color: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Random pixels with a hit, back-projected to world points [P, 3] with the rendered colour [P, 3] uint8."""
    vs, us = np.nonzero(depth > 0)
    pick = rng.choice(len(vs), size=min(SPARSE_POINTS_PER_VIEW, len(vs)), replace=False)
    vs, us = vs[pick], us[pick]
    pix = np.stack([us + 0.5, vs + 0.5, np.ones(len(us))], axis=1)
    cam = (pix @ np.linalg.inv(layout.K).T) * depth[vs, us, None]
    return (cam - t) @ R, color[vs, us]


def quaternion_wxyz(R: np.ndarray) -> np.ndarray:
    """Rotation matrix [3, 3] -> unit quaternion [4] (w, x, y, z) with w >= 0, as COLMAP's images.txt stores."""
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    q = np.array([w, x, y, z])
    return -q if w < 0 else q


def _write_colmap_text(folder: Path, layout: Layout, names: list[str], xyz: np.ndarray, rgb: np.ndarray) -> None:
    cfg, K = layout.config, layout.K
    (folder / "cameras.txt").write_text(
        "# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
        f"1 PINHOLE {cfg.width} {cfg.height} {float(K[0, 0])!r} {float(K[1, 1])!r} {float(K[0, 2])!r} {float(K[1, 2])!r}\n"
    )
    lines = ["# Image list with two lines of data per image:", "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
             "#   POINTS2D[] as (X, Y, POINT3D_ID)"]
    for k, ((R, t), name) in enumerate(zip(layout.poses, names)):
        q = quaternion_wxyz(R)
        lines.append(" ".join([str(k + 1), *(repr(float(v)) for v in (*q, *t)), "1", f"{name}.png"]))
        lines.append("")
    (folder / "images.txt").write_text("\n".join(lines) + "\n")
    rows = ["# 3D point list with one line of data per point (tracks left empty):",
            "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)"]
    rows += [f"{k + 1} {p[0]:.6f} {p[1]:.6f} {p[2]:.6f} {c[0]} {c[1]} {c[2]} 0" for k, (p, c) in enumerate(zip(xyz, rgb))]
    (folder / "points3D.txt").write_text("\n".join(rows) + "\n")


def _write_labelled_points(path: Path, layout: Layout, renderer: Renderer, rng: np.random.Generator) -> int:
    """Uniform samples on every surface with their colour (view-independent shading), normal, category and
    instance, as a binary PLY."""
    pts, nrm, surf = [], [], []
    inside = np.array([0.0, 0.0, ROOM_HEIGHT / 2])
    for s, surface in enumerate(layout.surfaces):
        v = np.asarray(surface.mesh.vertices)
        tri = v[np.asarray(surface.mesh.triangles)]  # [T, 3, 3]
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        area = 0.5 * np.linalg.norm(cross, axis=1)
        density = OBJECT_POINT_DENSITY if surface.instance >= 0 else ROOM_POINT_DENSITY
        n = int(round(area.sum() * density))
        which = rng.choice(len(tri), size=n, p=area / area.sum())
        a, b = rng.random((2, n))
        flip = a + b > 1
        a, b = np.where(flip, 1 - a, a), np.where(flip, 1 - b, b)
        t = tri[which]
        p = t[:, 0] + a[:, None] * (t[:, 1] - t[:, 0]) + b[:, None] * (t[:, 2] - t[:, 0])
        face = cross[which] / (2 * area[which, None])
        toward = p - layout.instances[surface.instance].center if surface.instance >= 0 else inside - p
        face = np.where((np.sum(face * toward, axis=1) < 0)[:, None], -face, face)
        pts.append(p)
        nrm.append(renderer.surface_normals(p, np.full(n, s), face))
        surf.append(np.full(n, s))
    points, normals, surface_ids = np.concatenate(pts), np.concatenate(nrm), np.concatenate(surf)
    rgb = np.round(255 * renderer.shade_points(points, normals, surface_ids)).astype(np.uint8)
    instance = np.array([s.instance for s in layout.surfaces])[surface_ids]
    category = np.array([layout.instances[i].category_id if i >= 0 else -1 for i in instance])
    vertex = np.empty(
        len(points),
        dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"),
               ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("label", "<i4"), ("instance", "<i4")],
    )
    for k, axis in enumerate("xyz"):
        vertex[axis] = points[:, k]
        vertex[f"n{axis}"] = normals[:, k]
    for k, channel in enumerate(("red", "green", "blue")):
        vertex[channel] = rgb[:, k]
    vertex["label"], vertex["instance"] = category, instance
    ply.write(path, vertex, comments=["label: index into gt/scene.json categories, -1 for the room; instance: index into instances, -1 for the room"])
    return len(points)


def _scene_json(layout: Layout, names: list[str]) -> dict:
    cfg, K = layout.config, layout.K
    instances = []
    for inst in layout.instances:
        d = dataclasses.asdict(inst)
        d["bounds"] = inst.bounds.tolist()
        instances.append(d)
    views = []
    for k, ((R, t), name) in enumerate(zip(layout.poses, names)):
        views.append({"name": f"{name}.png", "R": R.tolist(), "t": t.tolist(), "center": (-R.T @ t).tolist(),
                      "labelled": k % cfg.label_every == 0})
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": dataclasses.asdict(cfg),
        "categories": list(layout.categories),
        "instances": instances,
        "room": {"extent": [[-ROOM_HALF, -ROOM_HALF, 0.0], [ROOM_HALF, ROOM_HALF, ROOM_HEIGHT]], "walls": 4, "ceiling": False},
        "scene_center": LOOK_AT.tolist(),
        "light": {"direction": layout.light.tolist(), "ambient": cfg.ambient, "sun": cfg.sun, "specular": cfg.specular},
        "camera": {"model": "PINHOLE", "width": cfg.width, "height": cfg.height,
                   "fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2])},
        "views": views,
    }
