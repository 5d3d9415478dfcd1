"""`langsurf query`: where a text is in the views, from hcam.h5's per-segment features (2D, before 3D training).

Per view and level s, m, l: the LERF/LangSplat relevancy of each segment's feature to the text, painted into
the level's segment map. The answer is LangSplat's 2D protocol: the level whose smoothed map has the highest
maximum (`level="auto"`, or the level asked for), its smoothed map min-max normalised, thresholded at 0.4.
The min-max normalisation always finds a region: `max_relevancy` (<= 0.5: no segment is closer to the text
than to the canonical negatives) says whether the text is there at all.

Per view, in the output folder, at the size of hcam.h5's maps (the photo downscaled as extract-hcam did):
`<view>_heatmap.png` (turbo colour map of the normalised relevancy, high = red), `<view>_mask.png` (white =
the answer), `<view>_overlay.png` (the answer tinted with its heatmap over the photo, the rest dimmed);
`query.csv` and `query.json`: view, split, level, max relevancy and mask area per view.

The 3D answer (a point cloud of the selected Gaussians) needs Gaussians with language features from
`langsurf train --stage 2`, which this version does not have yet.
"""

from __future__ import annotations

import csv
import json
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from langsurf import scene_folder
from langsurf.errors import LangsurfError, listing
from langsurf.formats.common import atomic_path, check_writable, file_digest, provenance
from langsurf.models import relevancy as rel
from langsurf.models.base import LEVELS
from langsurf.models.registry import make_encoder
from langsurf.progress import Progress, no_progress

EVAL_SPLIT = scene_folder.DEFAULT_EVAL_SPLIT  # test views: those `langsurf train` holds out by default (every 8th)
PNG_SUFFIXES = ("_heatmap.png", "_mask.png", "_overlay.png")
SUMMARY_FILES = ("query.csv", "query.json")
COLUMNS = ["view", "split", "level", "max_relevancy", "mask_area", "mask_pixels"]


@dataclass
class QueryPaths:
    scene: Path
    hcam: Path
    heatmaps: Path  # output folder of the PNGs and query.csv / query.json
    out_ply: Path | None = None  # the 3D answer; not available before stage 2


@dataclass
class QueryConfig:
    text: str
    views: str = "test"  # test | train | all | comma-separated indices or image names of scene.h5
    level: str = "auto"  # auto (highest max relevancy per view) | s | m | l
    threshold: float = rel.THRESHOLD  # on the min-max normalised smoothed relevancy
    smooth_size: int = rel.SMOOTH_SIZE  # box filter side in map pixels
    force: bool = False  # write into a folder that holds other files


@dataclass
class QueryResult:
    heatmaps: Path
    text: str
    encoder: str
    width: int  # of the maps and PNGs (first view)
    height: int
    rows: list[dict[str, Any]] = field(default_factory=list)  # COLUMNS, one per view
    seconds: float = 0.0

    @property
    def levels(self) -> dict[str, int]:
        """level -> number of views that answered with it."""
        counts = Counter(r["level"] for r in self.rows)
        return {level: counts[level] for level in LEVELS if counts[level]}

    @property
    def max_relevancy(self) -> float:
        return max(r["max_relevancy"] for r in self.rows)


def run_query(paths: QueryPaths, config: QueryConfig, progress: Progress = no_progress) -> QueryResult:
    """Answer `config.text` in the selected views of the scene with heatmaps, masks and overlays."""
    start = time.perf_counter()
    data = paths.scene.parent
    if paths.out_ply is not None:
        raise LangsurfError(
            f"--out {paths.out_ply}: a 3D answer needs Gaussians with language features from `langsurf train --stage 2`, "
            "which this version does not have yet; use --heatmaps DIR for the 2D answer (heatmaps and masks per view)"
        )
    if not config.text.strip():
        raise LangsurfError('--text is empty; give what to look for, e.g. --text "red"')
    if config.level not in ("auto", *LEVELS):
        raise LangsurfError(f"--level {config.level!r}: must be auto, {', '.join(LEVELS)}")
    if not 0.0 < config.threshold < 1.0:
        raise LangsurfError(f"--threshold {config.threshold}: must be between 0 and 1 (of the normalised relevancy)")
    scene_folder.require(paths.hcam, f"`langsurf extract-hcam {data}`")
    scene = scene_folder.read_scene(paths.scene)
    selected = scene_folder.select_views(scene.images, [], config.views, EVAL_SPLIT)
    if not selected:
        raise LangsurfError(f"--views {config.views!r}: selects no view of {paths.scene} (use --views all)")
    hcam, _ = scene_folder.read_hcam(scene, paths.scene, paths.hcam, maps={img.name for _, img in selected})
    try:
        encoder = make_encoder(hcam.encoder)
    except LangsurfError as e:
        raise LangsurfError(f"{paths.hcam} was made with the encoder {hcam.encoder!r}, which cannot be loaded here: {e}") from e
    if encoder.dim != hcam.dim:
        raise LangsurfError(f"{paths.hcam}: features have {hcam.dim} dimensions but the encoder {hcam.encoder!r} now gives {encoder.dim}; rerun `langsurf extract-hcam --force`")
    query = encoder.encode_text(config.text)  # [D]; raises for text the encoder cannot embed
    negatives = rel.negative_embeddings(encoder)  # [4, D]
    own_folder = _check_folder(paths.heatmaps, config.force)
    check_writable(paths.heatmaps)

    index = {img.name: i for i, img in enumerate(scene.images)}
    max_image_size = int(hcam.options.get("max_image_size", 0))
    first = hcam.image(selected[0][1].name)
    result = QueryResult(paths.heatmaps, config.text, hcam.encoder, first.width, first.height)
    written: list[str] = []
    for k, (split, view) in enumerate(selected):
        img = hcam.image(view.name)
        maps = rel.level_maps(img.seg, img.features, query, negatives)  # level -> [H, W]
        level, heat = rel.best_level(maps if config.level == "auto" else {config.level: maps[config.level]}, config.smooth_size)
        mask = heat > config.threshold  # [H, W] bool
        photo = scene_folder.read_image(scene.image_path(data, index[view.name]), max_image_size)
        if photo.shape[:2] != heat.shape:
            photo = cv2.resize(photo, heat.shape[::-1], interpolation=cv2.INTER_AREA)
        stem = scene_folder.flat_name(view.name)
        heat_rgb = scene_folder.turbo(heat)
        photo_rgb = photo / 255.0
        overlay = np.where(mask[..., None], 0.4 * photo_rgb + 0.6 * heat_rgb, 0.45 * photo_rgb)
        for suffix, rgb in zip(PNG_SUFFIXES, (heat_rgb, np.repeat(mask[..., None], 3, axis=2).astype(np.float64), overlay)):
            scene_folder.write_png(paths.heatmaps / f"{stem}{suffix}", rgb)
            written.append(f"{stem}{suffix}")
        result.rows.append({
            "view": view.name, "split": split, "level": level, "max_relevancy": round(float(maps[level].max()), 4),
            "mask_area": round(float(mask.mean()), 4), "mask_pixels": int(mask.sum()),
        })
        progress("query", k + 1, len(selected), view=view.name)

    with atomic_path(paths.heatmaps / "query.csv") as tmp, open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows(result.rows)
    options = {"text": config.text, "views": config.views, "level": config.level, "threshold": config.threshold, "smooth_size": config.smooth_size}
    summary = {
        "text": config.text, "encoder": hcam.encoder, "hcam": str(paths.hcam), "scene": str(paths.scene),
        "size": [result.width, result.height], "views": result.rows, "files": sorted(written),
        "provenance": provenance({"hcam": file_digest(paths.hcam)}, options),
    }
    with atomic_path(paths.heatmaps / "query.json") as tmp:
        tmp.write_text(json.dumps(summary, indent=1))
    if own_folder:  # a rerun into the folder of an earlier query: its outputs for other views go
        keep = set(written) | set(SUMMARY_FILES)
        for p in paths.heatmaps.iterdir():
            if _is_query_output(p.name) and p.name not in keep:
                p.unlink()
    result.seconds = time.perf_counter() - start
    return result


def _is_query_output(name: str) -> bool:
    """A file this stage writes (or the temporary file of one, left by a killed run)."""
    return name in SUMMARY_FILES or name.endswith(PNG_SUFFIXES) or (name.startswith(".") and name.endswith(".tmp"))


def _check_folder(folder: Path, force: bool) -> bool:
    """Refuse a folder holding files other than query outputs unless `force`; True if it holds only those."""
    if folder.exists() and not folder.is_dir():
        raise LangsurfError(f"--heatmaps {folder}: exists and is not a folder; choose another output folder")
    if not folder.is_dir():
        return True
    foreign = sorted(p.name for p in folder.iterdir() if not (p.is_file() and _is_query_output(p.name)))
    if foreign and not force:
        raise LangsurfError(
            f"--heatmaps {folder}: folder holds files that are not query outputs ({listing(foreign)}); "
            "choose another folder or pass --force to write into it"
        )
    return not foreign
