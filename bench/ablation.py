"""The paper's ablation table on synthetic scenes: full / no-geo / no-sg / no-s3d / baseline-langsplat / no-HCAM.

Per seed: `langsurf synth` (24 views, 320x240, six objects, one colour used twice), the true poses imported,
`extract-hcam` (HCAM pooling, and LangSplat's crop pooling in a copy of the folder for "no-hcam"),
`fit-autoencoder`, `train --stage 1` (shared by every variant), then `train --stage 2` once per variant
(stage2_<variant>.ply) and `train --stage 3` after the full one. Each variant is scored by `langsurf evaluate`
(stages/evaluate.py, so `langsurf evaluate DATA --ply stage2_<variant>.ply --points gt/points.ply --categories
gt/scene.json --labels gt/labels --source field` prints the same figures):
- 3D: per category, the Gaussians its colour query selects (field.answer: query3d's level rule and threshold)
  against the ground-truth labelled surface points (gt/points.ply): precision and recall within tau (0.05 world
  units), F-score, and the floater share (selected Gaussians farther than tau from that category's surface =
  1 - precision); the mean over categories; and what the floaters are (floater_kinds): inside an object of
  the category, in the air, or on another surface;
- 2D: the rendered field (latents rendered at the labelled views, decoded per pixel) with LangSplat's protocol
  (smooth, best level, min-max normalise, 0.4) against the ground-truth category masks: mIoU and LERF
  localisation accuracy;
- geometry: on the test views, the median angle between the rendered normal (shortest axis, blended) and the
  true one, and the median absolute error of the unbiased depth against the true depth (where both exist);
- instances (stage 3): for the same-colour pair, the distance between the two objects' mean instance feature
  (Gaussians within tau of each object's points) against D_min, and the instance IoU of a 2-means clustering of
  the query's selected Gaussians by instance feature against the objects' points.

    PYTHONPATH=. .venv/bin/python bench/ablation.py [--seeds 1 2 3] [--work DIR] [--stage2-iterations N]
        [--stage1-iterations N] [--variants full no-geo ...] [--json]

The machine is shared; times are wall seconds of this run (say so when quoting them).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import open3d as o3d
import torch
from scipy.spatial import cKDTree

from langsurf import query3d as q3
from langsurf.field import answer, read_field
from langsurf.formats import gaussians as ply_format
from langsurf.formats import ply
from langsurf.splat import geometry
from langsurf.stages.evaluate import EvaluateConfig, EvaluatePaths, run_evaluate
from langsurf.training.common import data_to_gaussians, render_view
from langsurf.training.loop import CheckpointMismatch, TrainPaths, run_stage
from langsurf.training.stage2 import Stage2, Stage2Config
from langsurf.training.stage3 import Stage3, Stage3Config
from langsurf.scene_folder import load_views, read_scene, split_views
from langsurf.synth.layout import SynthConfig, make_layout

TAU = q3.TAU  # world units (metres in the synthetic scenes)
VARIANTS = {
    "full": {},
    "no-geo": {"geometry": False},
    "no-sg": {"grouping": False},
    "no-s3d": {"spatial": False},
    "baseline-langsplat": {"baseline": "langsplat"},
    "langsplat-lift": {"baseline": "langsplat", "latent_init": "lift"},  # LangSplat's recipe from lifted latents
    # the latents' start (training/stage2.py's table): the full recipe from zeros, lifted without training, lifted at 0.01
    "zeros-start": {"latent_init": "zeros"},
    "lift-only": {"iterations": 1},
    "lift-lr-0.01": {"lr_lang": 0.01},
    "no-hcam": {},  # the full recipe on LangSplat's crop-pooled features
}


def progress(name: str, done: int, total: int, **metrics) -> None:
    """A plain line every tenth of a run, so a long bench shows where it is."""
    if done % max(1, total // 10) == 0:
        print(f"  {name} {done}/{total} " + " ".join(f"{k}={v:.4g}" for k, v in metrics.items() if isinstance(v, float)), file=sys.stderr, flush=True)


def cli(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "langsurf.cli.main", *args, "-q"], check=True)


def prepare(seed: int, work: Path, views: int, stage1_iterations: int | None) -> Path:
    data = work / f"seed{seed}"
    if not (data / "stage1.ply").is_file():
        cli("synth", str(data), "--seed", str(seed), "--views", str(views), "--force")
        cli("colmap", str(data))
        cli("extract-hcam", str(data))
        cli("fit-autoencoder", str(data))
        cli("train", str(data), "--stage", "1", *(["--iterations", str(stage1_iterations)] if stage1_iterations else []))
    return data


def prepare_crop(data: Path) -> Path:
    """A copy of the scene folder (photos linked) whose hcam.h5 pools LangSplat-style crops."""
    crop = data.parent / (data.name + "_crop")
    if not (crop / "autoencoder.h5").is_file():
        crop.mkdir(exist_ok=True)
        for name in ("images", "gt"):
            if not (crop / name).exists():
                (crop / name).symlink_to(data / name)
        for name in ("scene.h5", "stage1.ply"):
            shutil.copy2(data / name, crop / name)
        cli("extract-hcam", str(crop), "--pooling", "crop")
        cli("fit-autoencoder", str(crop))
    return crop


def train(spec, paths: TrainPaths):
    """run_stage, continuing an interrupted run of the same options from its checkpoint (one newer than the PLY,
    as `langsurf run` does), replacing stale outputs."""
    if paths.checkpoint.is_file() and (not paths.out.is_file() or paths.checkpoint.stat().st_mtime > paths.out.stat().st_mtime):
        try:
            return run_stage(spec, paths, progress, resume=True, replace_stale=True)
        except CheckpointMismatch:
            pass
    return run_stage(spec, paths, progress, replace_stale=True)


def train_stage2(data: Path, variant: str, iterations: int | None) -> tuple[Path, dict]:
    out = data / f"stage2_{variant}.ply"
    cfg = Stage2Config(**{"iterations": iterations, **VARIANTS[variant]})
    r = train(Stage2(cfg), TrainPaths(data / "scene.h5", out, previous=data / "stage1.ply"))
    return out, {"seconds": r.seconds, "cpu_seconds": r.cpu_seconds, "iterations": r.iterations, "gaussians": r.gaussians,
                 "ms_per_iteration": {k: 1000 * v for k, v in r.timing.items()}, "up_to_date": r.up_to_date}


def train_stage3(data: Path, stage2: Path, iterations: int | None) -> tuple[Path, dict]:
    out = data / "stage3_full.ply"
    r = train(Stage3(Stage3Config(iterations=iterations)), TrainPaths(data / "scene.h5", out, previous=stage2))
    return out, {"seconds": r.seconds, "iterations": r.iterations, "ms_per_iteration": {k: 1000 * v for k, v in r.timing.items()}}


# ---------------------------------------------------------------- evaluation


def read_points(path: Path) -> np.ndarray:
    """The structured vertices of synth's gt/points.ply (x y z, label, instance)."""
    return ply.read_vertices(path, ply.read_header(path))


def evaluate(ply_path: Path, data: Path, autoencoder: Path, threshold: float) -> dict:
    """`langsurf evaluate` on the variant's PLY: 3D against gt/points.ply, 2D from the rendered field at gt/labels."""
    paths = EvaluatePaths(data, points=data / "gt" / "points.ply", categories=data / "gt" / "scene.json", labels=data / "gt" / "labels",
                          ply=ply_path, autoencoder=autoencoder)  # fmt: skip
    result = run_evaluate(paths, EvaluateConfig(threshold=threshold, source="field"))
    o = result.overall
    return {"3d": {"f": o["fscore"], "precision": o["precision"], "recall": o["recall"], "floaters": o["floater_share"],
                   "per_category": {r["query"]: r for r in result.rows}},
            "2d": {"miou": o["miou"], "loc_acc": o["loc_acc"]}}  # fmt: skip


def floater_kinds(ply_path: Path, data: Path, autoencoder: Path, threshold: float) -> dict:
    """What each category's floaters are (means over the categories of shares of its selected Gaussians):
    - "floaters": farther than tau from the category's own surface (the issue's floater share);
    - "inside": of those, inside one of the category's objects by more than tau (signed distance to the solids of
      synth's layout, Open3D); stage-1 Gaussians behind a silhouette, which both recipes share;
    - "off_every_surface": the rest that are farther than tau from every ground-truth surface (in the air);
    - "other_surface": the rest that sit within tau of another object or the room: a wrong label."""
    meta = json.loads((data / "gt" / "scene.json").read_text())
    layout = make_layout(SynthConfig(**meta["config"]))
    pts = read_points(data / "gt" / "points.ply")
    xyz = np.stack([pts["x"], pts["y"], pts["z"]], 1)
    everywhere = cKDTree(xyz)
    fld = read_field(data, ply_path, autoencoder)
    shares: dict[str, list[float]] = {"floaters": [], "inside": [], "off_every_surface": [], "other_surface": []}
    for k, cat in enumerate(meta["categories"]):
        means = fld.gaussians.means[answer(fld, cat, threshold).mask]
        if len(means) == 0:
            continue
        solids = o3d.t.geometry.RaycastingScene()
        for surface in layout.surfaces:
            if surface.instance >= 0 and layout.instances[surface.instance].category_id == k:
                solids.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(surface.mesh))
        floater = cKDTree(xyz[pts["label"] == k]).query(means)[0] > TAU
        inside = floater & (solids.compute_signed_distance(o3d.core.Tensor(means, dtype=o3d.core.float32)).numpy() < -TAU)
        air = floater & ~inside & (everywhere.query(means)[0] > TAU)
        for name, mask in (("floaters", floater), ("inside", inside), ("off_every_surface", air), ("other_surface", floater & ~inside & ~air)):
            shares[name].append(float(mask.mean()))
    return {name: float(np.mean(v)) for name, v in shares.items()}


def evaluate_geometry(ply: Path, data: Path) -> dict:
    scene = read_scene(data / "scene.h5")
    views, _ = load_views(data / "scene.h5", scene, 1)
    _, test = split_views(views, "every8")
    g = data_to_gaussians(ply_format.read(ply))
    angles, errors = [], []
    for v in test:
        stem = Path(v.name).stem
        gt_depth = np.load(data / "gt" / "depth" / f"{stem}.npy")
        gt_normal = np.load(data / "gt" / "normal" / f"{stem}.npy")
        with torch.no_grad():
            out = render_view(g, v.camera, g.sh_degree, torch.zeros(3), "auto")
            depth = geometry.unbiased_depth(out.normal, out.plane_distance, geometry.pixel_rays(v.camera.K, v.camera.height, v.camera.width))
        ok = (gt_depth > 0) & (out.alpha.numpy() > 0.5) & (depth.numpy() > 0)
        angles.append(geometry.normal_angle_deg(out.normal, torch.from_numpy(gt_normal)).numpy()[ok])
        errors.append(np.abs(depth.numpy() - gt_depth)[ok])
    return {"normal_deg": float(np.median(np.concatenate(angles))), "depth_err": float(np.median(np.concatenate(errors)))}


def evaluate_instances(ply3: Path, data: Path, autoencoder: Path, threshold: float, dmin: float) -> list[dict]:
    meta = json.loads((data / "gt" / "scene.json").read_text())
    pts = read_points(data / "gt" / "points.ply")
    xyz = np.stack([pts["x"], pts["y"], pts["z"]], 1)
    fld = read_field(data, ply3, autoencoder)
    ins = fld.gaussians.features["ins"]
    rows = []
    for k, cat in enumerate(meta["categories"]):
        objects = [o["id"] for o in meta["instances"] if o["category_id"] == k]
        if len(objects) != 2:
            continue
        owner = _nearest_instance(fld.gaussians.means, xyz, pts["instance"], objects)
        means = [ins[owner == o].mean(0) for o in objects]
        sel = answer(fld, cat, threshold).mask
        labels = _two_means(ins[sel])
        ious = []
        for o in objects:  # best matching cluster for each object, over the selected Gaussians
            truth = owner[sel] == o
            ious.append(max(_iou(labels == c, truth) for c in (0, 1)))
        rows.append({"category": cat, "feature_distance": float(np.linalg.norm(means[0] - means[1])), "dmin": dmin,
                     "instance_iou": ious, "selected": int(sel.sum())})
    return rows


def _nearest_instance(means: np.ndarray, xyz: np.ndarray, instance: np.ndarray, objects: list[int]) -> np.ndarray:
    """[N] the object (of `objects`) whose surface points lie within TAU of each Gaussian, else -1."""
    d, i = cKDTree(xyz).query(means)
    owner = np.where(d <= TAU, instance[i], -1)
    return np.where(np.isin(owner, objects), owner, -1)


def _two_means(x: np.ndarray, iterations: int = 20) -> np.ndarray:
    if len(x) < 2:
        return np.zeros(len(x), int)
    c = x[[0, int(np.argmax(np.linalg.norm(x - x[0], axis=1)))]]
    for _ in range(iterations):
        labels = np.argmin(np.linalg.norm(x[:, None] - c[None], axis=2), axis=1)
        c = np.stack([x[labels == j].mean(0) if (labels == j).any() else c[j] for j in (0, 1)])
    return labels


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    union = (a | b).sum()
    return 1.0 if union == 0 else float((a & b).sum() / union)


def run_seed(seed: int, args: argparse.Namespace) -> dict:
    data = prepare(seed, args.work, args.views, args.stage1_iterations)
    result: dict = {"seed": seed, "stage1": evaluate_geometry(data / "stage1.ply", data), "variants": {}}
    for variant in args.variants:
        where = prepare_crop(data) if variant == "no-hcam" else data
        ply_path, timing = train_stage2(where, variant, args.stage2_iterations)
        row = {"train": timing, **evaluate(ply_path, data, where / "autoencoder.h5", args.threshold)}
        kinds = floater_kinds(ply_path, data, where / "autoencoder.h5", args.threshold)
        row["3d"].update({k: v for k, v in kinds.items() if k != "floaters"})
        if variant in ("full", "no-geo"):
            row["geometry"] = evaluate_geometry(ply_path, data)
        if variant == "full" and not args.no_stage3:
            ply3, t3 = train_stage3(data, ply_path, args.stage3_iterations)
            row["stage3"] = {"train": t3, "instances": evaluate_instances(ply3, data, data / "autoencoder.h5", args.threshold, Stage3Config.dmin)}
        result["variants"][variant] = row
        print(json.dumps({"seed": seed, "variant": variant, **{k: row[k] for k in row if k != "train"}}, default=float), flush=True)
    return result


def print_table(results: list[dict]) -> None:
    print(f"\n{'seed':>4} {'variant':<20} {'F3D':>6} {'prec':>6} {'rec':>6} {'float':>6} {'inside':>6} {'air':>6} {'other':>6} {'mIoU':>6} {'loc':>6} {'s2 s':>7}")
    for r in results:
        for name, row in r["variants"].items():
            d3, d2 = row["3d"], row["2d"]
            print(f"{r['seed']:>4} {name:<20} {d3['f']:6.3f} {d3['precision']:6.3f} {d3['recall']:6.3f} {d3['floaters']:6.3f} {d3['inside']:6.3f} {d3['off_every_surface']:6.3f} {d3['other_surface']:6.3f} "
                  f"{d2['miou']:6.3f} {d2['loc_acc']:6.3f} {row['train']['seconds']:7.1f}")
    print(f"\n{'seed':>4} {'model':<20} {'normal deg':>10} {'depth err':>10}")
    for r in results:
        print(f"{r['seed']:>4} {'stage 1':<20} {r['stage1']['normal_deg']:10.2f} {r['stage1']['depth_err']:10.4f}")
        for name in ("full", "no-geo"):
            if name in r["variants"]:
                g = r["variants"][name]["geometry"]
                print(f"{r['seed']:>4} {'stage 2 ' + name:<20} {g['normal_deg']:10.2f} {g['depth_err']:10.4f}")
    for r in results:
        for inst in r["variants"].get("full", {}).get("stage3", {}).get("instances", []):
            print(f"seed {r['seed']} {inst['category']}: instance feature distance {inst['feature_distance']:.3f} "
                  f"(D_min {inst['dmin']}), instance IoU {', '.join(f'{x:.3f}' for x in inst['instance_iou'])}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--views", type=int, default=24)
    ap.add_argument("--work", type=Path, default=Path("bench_ablation"))
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--stage1-iterations", type=int, default=None)
    ap.add_argument("--stage2-iterations", type=int, default=None)
    ap.add_argument("--stage3-iterations", type=int, default=None)
    ap.add_argument("--no-stage3", action="store_true")
    ap.add_argument("--threshold", type=float, default=q3.DEFAULT_THRESHOLD)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    results = [run_seed(seed, args) for seed in args.seeds]
    print_table(results)
    if args.json:
        print(json.dumps(results, default=float))


if __name__ == "__main__":
    main()
