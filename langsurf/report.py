"""The report of `langsurf run`: DATA/report/index.html, one self-contained page (no script, no network), with
its images beside it in DATA/report/ so that the folder opens from the file system or a copy of it.

Sections: the time of each step; the scene and its SfM figures with a few photos; stage-1 renders against
the photos (PSNR/SSIM), depth and normal; per query the 2D heatmaps and masks over the test views, and renders of
the 3D answer and of the scene after `remove`; the evaluation table; the mesh (a ray-cast preview from the first
photo's camera).
"""

from __future__ import annotations

import html
import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from langsurf import scene_folder
from langsurf.formats import mesh as mesh_format
from langsurf.formats.common import atomic_path

REPORT_VERSION = 2
FOLDER = "report"  # DATA/report
PHOTOS_SHOWN = 4

_STYLE = """
body { font-family: sans-serif; margin: 2em; max-width: 1200px; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; }
td, th { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: left; vertical-align: top; }
img { max-width: 100%; image-rendering: pixelated; }
figure { display: inline-block; margin: 0.3em; text-align: center; font-size: 0.85em; }
.note { color: #777; }
"""


def _num(value: Any) -> str:
    if isinstance(value, float):
        return "n/a" if not math.isfinite(value) else f"{value:.4g}"
    return html.escape(str(value))


def _table(header: list[str], rows: list[list[Any]]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{_num(v)}</td>" for v in row) + "</tr>" for row in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _figure(src: str, caption: str, width: int = 320) -> str:
    return f'<figure><img src="{html.escape(src)}" width="{width}" alt="{html.escape(caption)}"><figcaption>{html.escape(caption)}</figcaption></figure>'


def query_folder(out: Path, text: str) -> Path:
    """out/query/<text as a file name>: where `run` writes the 2D answer of a query."""
    return out / "query" / (re.sub(r"[^A-Za-z0-9]+", "_", text).strip("_") or "query")


def mesh_preview(mesh: mesh_format.Mesh, camera_from_world: np.ndarray, K: np.ndarray, width: int, height: int) -> np.ndarray:
    """[H, W, 3] in [0, 1]: the mesh ray cast from a pinhole camera, vertex colour x (0.3 + 0.7 |cos|) to the ray."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices), o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
    rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
        o3d.core.Tensor(K, o3d.core.float64), o3d.core.Tensor(camera_from_world, o3d.core.float64), width, height
    )
    hit = scene.cast_rays(rays)
    ids = hit["primitive_ids"].numpy()
    found = ids != o3d.t.geometry.RaycastingScene.INVALID_ID
    normals = hit["primitive_normals"].numpy()
    directions = rays.numpy()[..., 3:]
    directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
    shade = 0.3 + 0.7 * np.abs((normals * directions).sum(-1))
    colour = mesh.colors[mesh.triangles[np.where(found, ids, 0).astype(np.int64), 0]] / 255.0
    return np.where(found[..., None], colour * shade[..., None], 1.0)


def write_report(data: Path, out: Path, steps: dict[str, dict[str, Any]], texts: list[str]) -> Path:
    """Write out/index.html (and its images into out/) from the steps' results; returns the page's path."""
    out.mkdir(parents=True, exist_ok=True)
    scene = scene_folder.read_scene(data / scene_folder.SCENE)
    parts = [f"<h1>langsurf report: {html.escape(data.resolve().name)}</h1>"]

    parts.append("<h2>Steps</h2>" + _table(["step", "status", "seconds"], [[s["name"], s["status"], round(s["seconds"], 1)] for s in steps.values()]))

    sfm = steps.get("colmap", {}).get("summary", {})
    parts.append("<h2>Scene</h2>" + _table(["source", "images", "registered", "sparse points", "mean reprojection error (px)"],
                                          [[sfm.get("source"), sfm.get("images"), sfm.get("registered"), sfm.get("points"), sfm.get("reprojection_error")]]))  # fmt: skip
    photos = []
    for i in np.linspace(0, len(scene.images) - 1, min(PHOTOS_SHOWN, len(scene.images))).round().astype(int):
        name = f"photo_{scene_folder.flat_name(scene.images[i].name)}.png"
        scene_folder.write_png(out / name, scene_folder.read_image(scene.image_path(data, int(i)), 320) / 255.0)
        photos.append(_figure(name, scene.images[i].name, 240))
    parts.append("".join(photos))

    render = steps.get("render", {}).get("summary", {})
    if render:
        parts.append(f"<h2>Stage 1: renders of the test views</h2><p>mean PSNR {_num(render['psnr'])} dB, SSIM {_num(render['ssim'])}</p>")
        for row in render["views"]:
            stem = f"render/{scene_folder.flat_name(row['view'])}"
            parts.append(f"<h3>{html.escape(row['view'])}: PSNR {_num(row['psnr'])} dB, SSIM {_num(row['ssim'])}</h3>")
            parts.append(_figure(f"{stem}_compare.png", "photo | render", 480) + _figure(f"{stem}_depth.png", "depth") + _figure(f"{stem}_normal.png", "normal"))

    answers = steps.get("query", {}).get("summary", {}).get("texts", {})
    sources = {a.get("source", "hcam") for a in answers.values()}
    parts.append(f"<h2>Queries (2D, from {'the language field rendered at the views' if sources == {'field'} else 'hcam.h5'})</h2>")
    if not answers:
        parts.append('<p class="note">No query: pass --text to `langsurf run`.</p>')
    for text, answer in answers.items():
        folder = query_folder(out, text).relative_to(out).as_posix()
        parts.append(f"<h3>&ldquo;{html.escape(text)}&rdquo;: max relevancy {_num(answer['max_relevancy'])}</h3>")
        for row in answer["views"]:
            stem = f"{folder}/{scene_folder.flat_name(row['view'])}"
            parts.append(_figure(f"{stem}_overlay.png", f"{row['view']} ({row['level']}, {100 * row['mask_area']:.1f}% of the view)")
                         + _figure(f"{stem}_heatmap.png", "relevancy"))  # fmt: skip

    answers_3d = steps.get("query 3D / remove", {}).get("summary", {}).get("texts", {})
    if answers_3d:
        parts.append("<h2>Queries (3D, from the language field)</h2>")
    for text, answer in answers_3d.items():
        parts.append(f"<h3>&ldquo;{html.escape(text)}&rdquo;: {answer['selected']} of {answer['gaussians']} Gaussians selected "
                     f"({html.escape(answer['level'])}), {answer['removed']} removed</h3>")  # fmt: skip
        for kind, caption in (("answer", "scene | the answer (inside its hull)"), ("removed", "scene | after remove")):
            parts.append("".join(_figure(Path(p).relative_to(out).as_posix(), f"{Path(p).name.split('_before_after')[0]}: {caption}", 480)
                                 for p in answer["renders"][kind]))  # fmt: skip

    evaluation = steps.get("evaluate", {}).get("summary", {})
    if "rows" in evaluation:
        rows = [*evaluation["rows"], evaluation["overall"]]
        cols = list(dict.fromkeys(k for r in rows for k in r))
        parts.append("<h2>Evaluation (against DATA/gt)</h2>" + _table(cols, [[r.get(k, "") for k in cols] for r in rows]))

    mesh_step = steps.get("export-mesh", {}).get("summary", {})
    if mesh_step:
        mesh = mesh_format.read(data / Path(mesh_step["out"]).name)
        img = scene.images[0]
        cam = scene.cameras[img.camera]
        scale = 320 / max(cam.width, cam.height)
        w, h = round(cam.width * scale), round(cam.height * scale)
        K = np.array([[cam.fx * scale, 0, cam.cx * scale], [0, cam.fy * scale, cam.cy * scale], [0, 0, 1]])
        scene_folder.write_png(out / "mesh.png", mesh_preview(mesh, img.world_to_camera, K, w, h))
        parts.append(f"<h2>Mesh</h2><p>{html.escape(str(mesh_step['out']))} from {html.escape(Path(str(mesh_step['ply'])).name)}: "
                     f"{mesh_step['vertices']} vertices, {mesh_step['triangles']} triangles</p>" + _figure("mesh.png", f"mesh from {img.name}'s camera", 480))  # fmt: skip

    page = f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>langsurf report</title><style>{_STYLE}</style></head>\n<body>\n' + "\n".join(parts) + "\n</body></html>\n"
    index = out / "index.html"
    with atomic_path(index) as tmp:
        tmp.write_text(page)
    with atomic_path(out / "report.json") as tmp:
        tmp.write_text(json.dumps({"version": REPORT_VERSION, "steps": steps, "texts": texts}, indent=1, default=str))
    return index
