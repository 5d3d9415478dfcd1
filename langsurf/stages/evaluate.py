"""`langsurf evaluate`: the paper's protocols on the standard label formats, one row per query and an overall row.

3D (ScanNet protocol): a labelled point cloud (PLY with x y z and an integer `label`, as synth's
gt/points.ply or ScanNet's *.labels.ply) and its category list: a JSON list of names, an object with a
"categories" list (synth's gt/scene.json) or {"id": name}, or a ScanNet label TSV (a header with `id` and
`category` columns). Each category name is the query; the Gaussians it selects (query3d, field.answer) are
scored against the points of that label: precision, recall, F-score at tau, floater share (query3d).

2D (LERF-OVS protocol): a folder of per-view label JSON (`info.name` = the image name, `objects` with
`category`, `segmentation` polygon [[x, y], ...] and `bbox` [x0, y0, x1, y1]). The relevancy maps come from
`--source` (relevancy_maps, as `query --heatmaps`): the field's latents rendered at each labelled view and decoded
(`field`, the paper's protocol; `auto` takes it when a stage-2/3 PLY is present), or hcam.h5's per-segment
features painted into the segment maps (`hcam`); both resized to the label's size. Per view
and category: LangSplat's mask (smoothed, best level by the highest maximum, min-max normalised, > 0.4)
against the union of the category's polygons (IoU), and LERF's localisation (box filter 20, argmax inside a
box of the category). mIoU and localisation accuracy average over (view, category) pairs.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from langsurf import field as field_mod
from langsurf import query3d as q3
from langsurf import relevancy_maps, scene_folder
from langsurf.errors import LangsurfError
from langsurf.formats import pointcloud
from langsurf.formats.common import atomic_path
from langsurf.models import relevancy as rel
from langsurf.models.registry import make_encoder

LOCALISATION_BOX = 20  # LERF's box filter, pixels


@dataclass
class EvaluatePaths:
    data: Path
    points: Path | None = None  # labelled PLY (3D)
    categories: Path | None = None  # JSON or TSV (3D)
    labels: Path | None = None  # LERF-OVS label folder (2D)
    scene: Path | None = None
    hcam: Path | None = None
    ply: Path | None = None
    autoencoder: Path | None = None
    csv: Path | None = None


@dataclass
class EvaluateConfig:
    tau: float = q3.TAU
    threshold: float = q3.DEFAULT_THRESHOLD
    smooth_size: int = rel.SMOOTH_SIZE
    source: str = "auto"  # 2D maps: field (the stage-2/3 PLY rendered), hcam (hcam.h5), auto (field if present)


@dataclass
class EvaluateResult:
    rows: list[dict[str, Any]] = field(default_factory=list)  # one per query: query, then the metrics measured
    overall: dict[str, Any] = field(default_factory=dict)

    def markdown(self) -> str:
        """The table as GitHub markdown."""
        cols = list(dict.fromkeys(k for r in [*self.rows, self.overall] for k in r))
        lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        for r in [*self.rows, self.overall]:
            lines.append("| " + " | ".join(_cell(r.get(c, "")) for c in cols) + " |")
        return "\n".join(lines)


def _cell(v: Any) -> str:
    return f"{v:.4f}" if isinstance(v, float) else str(v)


def read_categories(path: Path) -> dict[int, str]:
    """label id -> category name from a JSON (list, {"categories": [...]}, {"id": name}) or a ScanNet TSV."""
    if not path.is_file():
        raise LangsurfError(f"--categories {path}: file not found")
    text = path.read_text(errors="replace")
    if path.suffix.lower() == ".tsv":
        rows = list(csv.DictReader(text.splitlines(), delimiter="\t"))
        if not rows or "id" not in rows[0] or "category" not in rows[0]:
            raise LangsurfError(f"--categories {path}: a label TSV needs a header with id and category columns (ScanNet's scannetv2-labels.combined.tsv)")
        return {int(r["id"]): r["category"] for r in rows}
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        raise LangsurfError(f"--categories {path}: neither JSON nor a .tsv label table; give a JSON list of names or ScanNet's label TSV") from None
    if isinstance(value, dict) and isinstance(value.get("categories"), list):
        value = value["categories"]
    if isinstance(value, list) and all(isinstance(v, str) for v in value):
        return dict(enumerate(value))
    if isinstance(value, dict) and all(isinstance(v, str) for v in value.values()):
        try:
            return {int(k): v for k, v in value.items()}
        except ValueError:
            pass
    raise LangsurfError(f'--categories {path}: expected a list of names, {{"categories": [...]}} or {{"id": "name"}}')


def evaluate_3d(fld: field_mod.Field, points: np.ndarray, labels: np.ndarray, categories: dict[int, str], config: EvaluateConfig) -> list[dict[str, Any]]:
    """One row per category present in `labels`: its selection's 3D scores."""
    rows = []
    for cid in sorted(set(np.unique(labels).tolist()) & set(categories)):
        name = categories[cid]
        ans = field_mod.answer(fld, name, config.threshold)
        s = q3.fscore(fld.gaussians.means[ans.mask], points[labels == cid], config.tau)
        rows.append({"query": name, "level": ans.selection.level, "selected": s.predicted, "gt_points": s.ground_truth,
                     "precision": s.precision, "recall": s.recall, "fscore": s.fscore, "floater_share": s.floater_share})
    return rows


def polygon_mask(polygon: list[list[float]], width: int, height: int) -> np.ndarray:
    """[H, W] bool: the polygon [[x, y], ...] of pixel indices filled, its boundary pixels included (cv2.fillPoly,
    as the contour that synth's labels and cv2.findContours give)."""
    mask = np.zeros((height, width), np.uint8)
    pts = np.round(np.asarray(polygon, dtype=np.float64).reshape(-1, 2)).astype(np.int32)
    if len(pts) >= 3:
        cv2.fillPoly(mask, [pts], 1)
    return mask.astype(bool)


def read_label_file(path: Path) -> tuple[str, int, int, dict[str, tuple[np.ndarray, np.ndarray]]]:
    """(image name, width, height, {category: (mask [H, W] bool, boxes [B, 4])}) of a LERF-OVS label JSON."""
    try:
        value = json.loads(path.read_text())
        info, objects = value["info"], value["objects"]
        name, width, height = str(info["name"]), int(info["width"]), int(info["height"])
        per_cat: dict[str, tuple[np.ndarray, list]] = {}
        for obj in objects:
            mask, boxes = per_cat.setdefault(str(obj["category"]), (np.zeros((height, width), bool), []))
            mask |= polygon_mask(obj["segmentation"], width, height)
            boxes.append([float(v) for v in obj["bbox"]])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise LangsurfError(f"{path}: not a LERF-OVS label JSON (info.name/width/height, objects with category, segmentation, bbox): {e}") from None
    return name, width, height, {c: (m, np.asarray(b).reshape(-1, 4)) for c, (m, b) in per_cat.items()}


def evaluate_2d(paths: EvaluatePaths, config: EvaluateConfig) -> list[dict[str, Any]]:
    """One row per category: mIoU and localisation accuracy over the labelled views (`config.source`'s maps)."""
    files = sorted(paths.labels.glob("*.json")) if paths.labels.is_dir() else []
    if not files:
        raise LangsurfError(f"--labels {paths.labels}: no label JSON files there; give a LERF-OVS label folder")
    scene_path = paths.scene or paths.data / scene_folder.SCENE
    scene = scene_folder.read_scene(scene_path)
    labelled = [read_label_file(f) for f in files]
    known = {img.name for img in scene.images}
    for (name, *_), path in zip(labelled, files):
        if name not in known:
            raise LangsurfError(f"{path}: info.name {name!r} is not an image of {scene_path}")
    source = relevancy_maps.open_maps(config.source, scene_path, scene, {n for n, *_ in labelled}, paths.hcam, paths.ply, paths.autoencoder)
    encoder = make_encoder(source.encoder)
    negatives = rel.negative_embeddings(encoder)
    scores: dict[str, list[tuple[float, bool]]] = {}
    for name, width, height, cats in labelled:
        for cat, (gt, boxes) in cats.items():
            maps, _ = source.maps(name, encoder.encode_text(cat), negatives)
            map_width = next(iter(maps.values())).shape[1]
            maps = {lv: m if m.shape == (height, width) else cv2.resize(m, (width, height), interpolation=source.interpolation) for lv, m in maps.items()}
            pred, level = rel.predict_mask(maps, max(1, round(config.smooth_size * width / map_width)))
            hit = rel.localisation_hit(maps[level], boxes, LOCALISATION_BOX)
            scores.setdefault(cat, []).append((rel.iou(pred, gt), hit))
    return [{"query": c, "views": len(v), "miou": float(np.mean([i for i, _ in v])), "loc_acc": float(np.mean([h for _, h in v]))} for c, v in sorted(scores.items())]


def run_evaluate(paths: EvaluatePaths, config: EvaluateConfig) -> EvaluateResult:
    """The 3D rows (with --points) and the 2D rows (with --labels), merged per query, and the overall means."""
    if paths.points is None and paths.labels is None:
        raise LangsurfError("nothing to evaluate: give --points PLY (with --categories) for 3D and/or --labels DIR for 2D")
    rows: dict[str, dict[str, Any]] = {}
    if paths.points is not None:
        if paths.categories is None:
            raise LangsurfError("--points needs --categories (a JSON list of names or ScanNet's label TSV)")
        points, labels = pointcloud.read_labelled(paths.points)
        categories = read_categories(paths.categories)
        fld = field_mod.read_field(paths.data, paths.ply, paths.autoencoder)
        for r in evaluate_3d(fld, points, labels, categories, config):
            rows.setdefault(r["query"], {}).update(r)
    if paths.labels is not None:
        for r in evaluate_2d(paths, config):
            rows.setdefault(r["query"], {}).update(r)
    result = EvaluateResult(list(rows.values()))
    metrics = ("precision", "recall", "fscore", "floater_share", "miou", "loc_acc")
    result.overall = {"query": "overall"} | {m: float(np.mean([r[m] for r in result.rows if m in r])) for m in metrics if any(m in r for r in result.rows)}
    if paths.csv is not None:
        cols = list(dict.fromkeys(k for r in [*result.rows, result.overall] for k in r))
        with atomic_path(paths.csv) as tmp, open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=cols)
            writer.writeheader()
            writer.writerows([*result.rows, result.overall])
    return result
