"""`langsurf query`: where a text is in the views, from hcam.h5's per-segment features (2D, before 3D training).

Per view and level s, m, l: the LERF/LangSplat relevancy of each segment's feature to the text, painted into
the level's segment map. The answer is LangSplat's 2D protocol: the level whose smoothed map has the highest
maximum (`level="max"`), or by default (`"auto"`) the coarsest level about as sure as that one
(relevancy.choose_level), or the level asked for; its smoothed map min-max normalised, thresholded at 0.4.
The min-max normalisation always finds a region: `max_relevancy` (<= 0.5: no segment is closer to the text
than to the canonical negatives) says whether the text is there at all.

Per view, in the output folder, at the size of hcam.h5's maps (the photo downscaled as extract-hcam did):
`<view>_heatmap.png` (turbo colour map of the normalised relevancy, high = red), `<view>_mask.png` (white =
the answer), `<view>_overlay.png` (the answer tinted with its heatmap over the photo, the rest dimmed);
`query.csv` and `query.json`: view, split, level, max relevancy and mask area per view.

Source of the relevancy (`source`): "field" renders the language field of the newest of stage3.ply / stage2.ply
at each view (the paper's 2D protocol, at the training views' size) and decodes every pixel's latent per level with
autoencoder.h5; "hcam" paints hcam.h5's per-segment features (works before any 3D training); "auto" takes the
field when a stage-2/3 PLY is present, else hcam.h5.


The 3D answer (`run_query_3d`, `query --out pc.ply`): the Gaussians of stage3.ply / stage2.ply that answer the
text (langsurf/query3d.py: level, threshold, instances) as a point cloud PLY (x y z, red green blue from the SH
DC colour, relevancy); `--heatmap FILE` writes every Gaussian coloured by its relevancy (turbo, high = red);
`--instance all` writes one PLY per instance (`pc_0.ply`, `pc_1.ply`, ... beside --out). A text that selects
nothing writes nothing and says so (count 0).
"""

from __future__ import annotations

import csv
import json
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from langsurf import field as field_mod
from langsurf import query3d as q3
from langsurf import relevancy_maps, scene_folder
from langsurf.errors import Interrupted, LangsurfError, listing
from langsurf.formats import pointcloud
from langsurf.formats.common import atomic_path, check_writable, provenance
from langsurf.models import relevancy as rel
from langsurf.models.base import LEVELS
from langsurf.models.registry import make_encoder
from langsurf.progress import Progress, no_progress
from langsurf.splat.sh import sh_to_rgb

EVAL_SPLIT = scene_folder.DEFAULT_EVAL_SPLIT  # test views: those `langsurf train` holds out by default (every 8th)
SOURCES = relevancy_maps.SOURCES
PNG_SUFFIXES = ("_heatmap.png", "_mask.png", "_overlay.png")
SUMMARY_FILES = ("query.csv", "query.json")
COLUMNS = ["view", "split", "level", "max_relevancy", "mask_area", "mask_pixels"]


@dataclass
class QueryPaths:
    scene: Path
    hcam: Path
    heatmaps: Path  # output folder of the PNGs and query.csv / query.json
    gaussians: Path | None = None  # the field's PLY (default: the newest of DATA/stage3.ply, stage2.ply)
    autoencoder: Path | None = None  # the field's decoder (default DATA/autoencoder.h5)


@dataclass
class QueryConfig:
    text: str
    views: str = "test"  # test | train | all | comma-separated indices or image names of scene.h5
    level: str = "auto"  # auto (per view, relevancy.choose_level's "coarsest" rule) | max (LangSplat's rule) | s | m | l
    threshold: float = rel.THRESHOLD  # on the min-max normalised smoothed relevancy
    smooth_size: int = rel.SMOOTH_SIZE  # box filter side in map pixels
    force: bool = False  # write into a folder that holds other files
    source: str = "auto"  # auto | field | hcam (module docstring)


@dataclass
class QueryResult:
    heatmaps: Path
    text: str
    encoder: str
    width: int  # of the maps and PNGs (first view)
    height: int
    source: str = "hcam"  # where the maps came from: "field" (a stage-2/3 PLY rendered) or "hcam" (hcam.h5)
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
    if not config.text.strip():
        raise LangsurfError('--text is empty; give what to look for, e.g. --text "red"')
    if config.level not in ("auto", "max", *LEVELS):
        raise LangsurfError(f"--level {config.level!r}: must be auto, max, {', '.join(LEVELS)}")
    if not 0.0 < config.threshold < 1.0:
        raise LangsurfError(f"--threshold {config.threshold}: must be between 0 and 1 (of the normalised relevancy)")
    scene = scene_folder.read_scene(paths.scene)
    selected = scene_folder.select_views(scene.images, [], config.views, EVAL_SPLIT)
    if not selected:
        raise LangsurfError(f"--views {config.views!r}: selects no view of {paths.scene} (use --views all)")
    source = relevancy_maps.open_maps(config.source, paths.scene, scene, {img.name for _, img in selected}, paths.hcam, paths.gaussians, paths.autoencoder)
    try:
        encoder = make_encoder(source.encoder)
    except LangsurfError as e:
        raise LangsurfError(f"{source.path} was made with the encoder {source.encoder!r}, which cannot be loaded here: {e}") from e
    if encoder.dim != source.dim:
        raise LangsurfError(f"{source.path}: features have {source.dim} dimensions but the encoder {source.encoder!r} now gives {encoder.dim}; rerun `langsurf extract-hcam --force`")
    query = encoder.encode_text(config.text)  # [D]; raises for text the encoder cannot embed
    negatives = rel.negative_embeddings(encoder)  # [4, D]
    own_folder = _check_folder(paths.heatmaps, config.force)
    check_writable(paths.heatmaps)

    result = QueryResult(paths.heatmaps, config.text, source.encoder, 0, 0, source.name)
    written: list[str] = []
    try:
        for k, (split, view) in enumerate(selected):
            maps, photo_rgb = source.maps(view.name, query, negatives)  # level -> [H, W]; [H, W, 3] in [0, 1]
            chosen = maps if config.level in ("auto", "max") else {config.level: maps[config.level]}
            level, heat = rel.best_level(chosen, config.smooth_size, "max" if config.level == "max" else "coarsest")
            mask = heat > config.threshold  # [H, W] bool
            if k == 0:
                result.height, result.width = heat.shape
            stem = scene_folder.flat_name(view.name)
            heat_rgb = scene_folder.turbo(heat)
            overlay = np.where(mask[..., None], 0.4 * photo_rgb + 0.6 * heat_rgb, 0.45 * photo_rgb)
            for suffix, rgb in zip(PNG_SUFFIXES, (heat_rgb, np.repeat(mask[..., None], 3, axis=2).astype(np.float64), overlay)):
                scene_folder.write_png(paths.heatmaps / f"{stem}{suffix}", rgb)
                written.append(f"{stem}{suffix}")
            result.rows.append({
                "view": view.name, "split": split, "level": level, "max_relevancy": round(float(maps[level].max()), 4),
                "mask_area": round(float(mask.mean()), 4), "mask_pixels": int(mask.sum()),
            })
            progress("query", k + 1, len(selected), view=view.name)
    except KeyboardInterrupt:
        raise Interrupted(
            f"query stopped after {len(result.rows)} of {len(selected)} views; their PNGs are in {paths.heatmaps}, "
            "query.json and query.csv were not updated; run the same command again"
        ) from None

    with atomic_path(paths.heatmaps / "query.csv") as tmp, open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows(result.rows)
    options = {"text": config.text, "views": config.views, "level": config.level, "threshold": config.threshold, "smooth_size": config.smooth_size}
    summary = {
        "text": config.text, "encoder": source.encoder, "source": result.source, "from": str(source.path), "scene": str(paths.scene),
        "size": [result.width, result.height], "views": result.rows, "files": sorted(written),
        "provenance": provenance(source.inputs, options),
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


@dataclass
class Query3DPaths:
    data: Path  # the scene folder: stage3.ply / stage2.ply and autoencoder.h5 by default
    out: Path | None  # point cloud PLY of the answer
    heatmap: Path | None = None  # every Gaussian coloured by relevancy
    ply: Path | None = None  # Gaussians to query instead of the newest stage PLY
    autoencoder: Path | None = None


@dataclass
class Query3DConfig:
    text: str
    level: str = "auto"
    threshold: float = q3.DEFAULT_THRESHOLD  # on the raw relevancy (query3d's docstring says why)
    instance: str | None = None  # None | best | all | index
    exact: bool = False  # decode every Gaussian instead of the tabulated relevancy


@dataclass
class Query3DResult:
    text: str
    ply: Path  # the Gaussians queried
    level: str
    threshold: float
    count: int
    gaussians: int
    bbox: list[list[float]] | None  # [[min xyz], [max xyz]] of the answer, None when empty
    files: list[Path] = field(default_factory=list)
    instance: int | None = None
    instance_sizes: list[int] | None = None
    max_relevancy: float = 0.0
    seconds: float = 0.0


def dc_colour(data: field_mod.ply_format.GaussianData) -> np.ndarray:
    """[N, 3] RGB in [0, 1] of the SH DC term (the colour seen from every direction at degree 0)."""
    return np.clip(sh_to_rgb(data.sh_dc), 0.0, 1.0)


def run_query_3d(paths: Query3DPaths, config: Query3DConfig) -> Query3DResult:
    """The Gaussians answering `config.text`, written as point cloud PLY(s) and optionally a heatmap PLY."""
    start = time.perf_counter()
    if paths.out is None and paths.heatmap is None:
        raise LangsurfError("give --out PLY (the answer) and/or --heatmap PLY (the scene coloured by relevancy)")
    if config.instance == "all" and paths.out is None:
        raise LangsurfError("--instance all writes one PLY per instance beside --out; give --out")
    fld = field_mod.read_field(paths.data, paths.ply, paths.autoencoder)
    ans = field_mod.answer(fld, config.text, config.threshold, config.level, config.instance, config.exact)
    g, sel = fld.gaussians, ans.selection
    count = int(ans.mask.sum())
    result = Query3DResult(
        config.text, fld.ply, sel.level, config.threshold, count, len(g), None,
        instance=ans.instance, instance_sizes=ans.sizes, max_relevancy=float(sel.relevancy.max(initial=0.0)),
    )
    if count:
        colour = dc_colour(g)
        pts = g.means[ans.mask]
        result.bbox = [pts.min(axis=0).round(5).tolist(), pts.max(axis=0).round(5).tolist()]
        if paths.out is not None and config.instance == "all":
            for i in range(len(ans.sizes or [])):
                keep = ans.instances == i
                out = paths.out.with_name(f"{paths.out.stem}_{i}{paths.out.suffix}")
                pointcloud.write(out, g.means[keep], colour[keep], sel.relevancy[keep])
                result.files.append(out)
        elif paths.out is not None:
            pointcloud.write(paths.out, pts, colour[ans.mask], sel.relevancy[ans.mask])
            result.files.append(paths.out)
        if paths.heatmap is not None:
            pointcloud.write(paths.heatmap, g.means, scene_folder.turbo(sel.relevancy[None])[0], sel.relevancy)
            result.files.append(paths.heatmap)
    result.seconds = time.perf_counter() - start
    return result
