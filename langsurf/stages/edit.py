"""`langsurf remove`, `extract`, `insert`: cut a queried object out of the Gaussians, keep only it, or place one.

remove (the paper's removal): the Gaussians answering the text (field.answer, `--instance` as in query) ->
their convex hull -> every Gaussian inside the hull is deleted. One hull per spatial cluster of the answer
(query3d.inside_object_hulls): on stage2's scene s1 one hull around both blue objects and the stray selected
Gaussians kept only 61% of the Gaussians near other objects; the rest is written as a standard 3DGS PLY with
its language and instance properties, so it can be queried again.

The hull is grown by MARGIN_SIGMAS = 2 of the object's Gaussians' median largest standard deviation (about
0.05 on the synthetic scenes). Why: the hull of the selected centres leaves a rim of the object's own
Gaussians just outside it, where the field's latents mix the object with the floor it stands on: object-
coloured and contact-shadow Gaussians whose relevancy (about 0.01, the floor's) no threshold would take. On
the trained synthetic scenes (bench/removal.py: stage2-losses' s1 and the ablation's seed1, stage 3) they were
the 5-11% of each object's near-surface Gaussians that survived (on s1 80-100% of them within 0.03 of the
floor, all within 0.07 of the hull). A selected Gaussian's splat reaches that far itself (2 sigma), so the grown hull
is the region the object's splats cover: 95.7-99.3% of each object's near-surface Gaussians go (88.8-94.5%
without the margin), the floor keeps 99.96-100%, the walls and every other object 100%. A margin from the
Gaussians' own scale keeps the rule free of the scene's units; adding unselected Gaussians by relevancy
cannot work (the rim's relevancy is the floor's). Clusters under MIN_PART of the largest get no hull (s1's
11 blue-selected Gaussians on the cyan box cut 1.2% out of it).

extract writes the Gaussians inside the grown hull instead. insert places the Gaussians of one PLY (an
extracted object) into another scene: the object is scaled by s and rotated by R about its centre c (the mean
of its Gaussians), then moved to c + t, with its covariances and SH colours rotated (splat/transform.py). Features present in both PLYs with the same width are
kept; others are dropped (and listed in the result). `--render DIR` writes each selected view rendered before
(left) and after (right) the edit.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from langsurf import field as field_mod
from langsurf import query3d as q3
from langsurf import scene_folder
from langsurf.errors import LangsurfError
from langsurf.formats import gaussians as ply_format
from langsurf.splat.transform import transform
from langsurf.training.common import background_tensor, data_to_gaussians, render_view


@dataclass
class EditPaths:
    data: Path
    out: Path
    ply: Path | None = None
    autoencoder: Path | None = None
    render: Path | None = None  # folder for <view>_before_after.png (needs DATA/scene.h5 and its images)


@dataclass
class EditConfig:
    text: str
    keep_inside: bool = False  # False: remove (write the outside), True: extract (write the inside)
    level: str = "auto"
    threshold: float = q3.DEFAULT_THRESHOLD
    instance: str | None = None  # None | best | index
    views: str = "test"  # of the before/after renders: test | train | all | indices or names
    backend: str = "auto"  # rasterizer of the renders


@dataclass
class EditResult:
    ply: Path
    out: Path | None  # None when the text selected nothing
    selected: int
    inside: int  # Gaussians inside the hull
    written: int
    gaussians: int
    level: str
    instance: int | None = None
    instance_sizes: list[int] | None = None
    renders: list[Path] = field(default_factory=list)
    seconds: float = 0.0


def run_edit(paths: EditPaths, config: EditConfig) -> EditResult:
    """remove (keep_inside False) or extract (True) the hull of the text's Gaussians."""
    start = time.perf_counter()
    if config.instance == "all":
        raise LangsurfError("--instance all: remove/extract take one instance; give best or an index (query --instance all lists them)")
    fld = field_mod.read_field(paths.data, paths.ply, paths.autoencoder)
    ans = field_mod.answer(fld, config.text, config.threshold, config.level, config.instance)
    g = fld.gaussians
    result = EditResult(fld.ply, None, int(ans.mask.sum()), 0, 0, len(g), ans.selection.level, ans.instance, ans.sizes)
    if result.selected:
        inside = q3.inside_object_hulls(g.means, g.log_scales, ans.mask)
        keep = inside if config.keep_inside else ~inside
        out = field_mod.subset(g, keep)
        out.provenance = {**g.provenance, "edit": {"text": config.text, "extract" if config.keep_inside else "remove": int(inside.sum()), "from": str(fld.ply)}}
        ply_format.write(paths.out, out)
        result.out, result.inside, result.written = paths.out, int(inside.sum()), int(keep.sum())
        if paths.render is not None:
            result.renders = render_before_after(paths.data, paths.render, g, out, config)
    result.seconds = time.perf_counter() - start
    return result


def render_before_after(data: Path, folder: Path, before: ply_format.GaussianData, after: ply_format.GaussianData, config: EditConfig) -> list[Path]:
    """Render both Gaussian sets at the selected views of DATA/scene.h5, side by side, one PNG per view."""
    scene_path = data / scene_folder.SCENE
    scene = scene_folder.read_scene(scene_path)
    options = before.provenance.get("options", {})
    views, _ = scene_folder.load_views(scene_path, scene, scene_folder.scene_downscale(scene, options.get("downscale")))
    selected = scene_folder.select_views(views, [], config.views, options.get("eval_split", scene_folder.DEFAULT_EVAL_SPLIT))
    if not selected:
        raise LangsurfError(f"--views {config.views!r}: selects no view of {scene_path} (use --views all)")
    background = background_tensor(options.get("background", "black"))
    pair = [data_to_gaussians(before), data_to_gaussians(after)]
    written = []
    folder.mkdir(parents=True, exist_ok=True)
    with torch.no_grad():
        for _, view in selected:
            images = [render_view(g, view.camera, before.sh_degree, background, config.backend).color.clamp(0, 1).numpy() for g in pair]
            written.append(folder / f"{scene_folder.flat_name(view.name)}_before_after.png")
            scene_folder.write_png(written[-1], np.concatenate(images, axis=1))
    return written


@dataclass
class InsertConfig:
    translate: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotate: tuple[float, float, float] = (0.0, 0.0, 0.0)  # degrees about x, then y, then z (extrinsic)
    scale: float = 1.0


@dataclass
class InsertResult:
    out: Path
    scene: int
    inserted: int
    centre: list[float]  # where the object's centre now is
    dropped_features: list[str] = field(default_factory=list)


def run_insert(scene_ply: Path, object_ply: Path, out: Path, config: InsertConfig) -> InsertResult:
    """Write `scene_ply` with the Gaussians of `object_ply` added, placed as `config` says."""
    if not config.scale > 0:
        raise LangsurfError(f"--scale {config.scale}: must be positive")
    scene, obj = ply_format.read(scene_ply), ply_format.read(object_ply)
    if len(obj) == 0:
        raise LangsurfError(f"--object {object_ply}: holds no Gaussians")
    r = Rotation.from_euler("xyz", config.rotate, degrees=True).as_matrix()
    centre = obj.means.astype(np.float64).mean(axis=0)
    t = centre + np.asarray(config.translate) - config.scale * r @ centre  # x' = c + t + s R (x - c)
    k = max(scene.sh_rest.shape[1], obj.sh_rest.shape[1])
    sh = np.concatenate([obj.sh_dc[:, None], _pad(obj.sh_rest, k)], axis=1)
    means, quats, log_scales, sh = transform(obj.means, obj.quats, obj.log_scales, sh, r, t, config.scale)
    shared = [f for f in scene.features if f in obj.features and scene.features[f].shape[1] == obj.features[f].shape[1]]
    dropped = sorted(set(scene.features) ^ set(obj.features) | (set(scene.features) & set(obj.features)) - set(shared))
    merged = ply_format.GaussianData(
        means=np.concatenate([scene.means, means]), sh_dc=np.concatenate([scene.sh_dc, sh[:, 0]]),
        sh_rest=np.concatenate([_pad(scene.sh_rest, k), sh[:, 1:]]), opacity_logits=np.concatenate([scene.opacity_logits, obj.opacity_logits]),
        log_scales=np.concatenate([scene.log_scales, log_scales]), quats=np.concatenate([scene.quats, quats]),
        features={f: np.concatenate([scene.features[f], obj.features[f]]) for f in shared},
        provenance={**scene.provenance, "insert": {"object": str(object_ply), "translate": list(config.translate), "rotate": list(config.rotate), "scale": config.scale}},
    )
    ply_format.write(out, merged)
    return InsertResult(out, len(scene), len(obj), (centre + np.asarray(config.translate)).round(6).tolist(), dropped)


def _pad(sh_rest: np.ndarray, k: int) -> np.ndarray:
    """[N, K', 3] higher SH coefficients padded with zeros to [N, k, 3] (a lower degree is the same colour)."""
    return np.concatenate([sh_rest, np.zeros((len(sh_rest), k - sh_rest.shape[1], 3), sh_rest.dtype)], axis=1)
