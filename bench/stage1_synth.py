"""Stage-1 acceptance on a synthetic scene: held-out PSNR, time per iteration, normals vs ground truth.

    .venv/bin/python bench/stage1_synth.py [--work /tmp/langsurf_stage1_synth] [--iterations N] [--json]

Makes the scene with `langsurf.synth.generate` (24 views, 320x240, seed 0) and imports its true poses
(sparse/0) with `run_colmap(source="colmap")`, then trains stage 1 twice: with the flatten loss (weight 100)
and without it. Per run: iterations, training seconds, Gaussians, train/test PSNR and SSIM (test: every
8th view), ms per iteration by phase, and the angle between rendered normals (shortest Gaussian axis,
alpha-blended, camera space) and the true normals of gt/normal/*.npy, over pixels where both exist
(median and mean over the test views and over all views).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from langsurf.formats import gaussians as ply_format
from langsurf.formats import scene as scene_format
from langsurf.runtime import keep_freed_memory
from langsurf.stages.colmap import ColmapConfig, run_colmap
from langsurf.scene_folder import load_views, split_views
from langsurf.stages.train import TrainConfig, TrainPaths, run_train
from langsurf.training.common import data_to_gaussians, render_view
from langsurf.synth import SynthConfig, generate


def normal_angles(ply: Path, scene_path: Path, gt_dir: Path, backend: str) -> dict[str, float]:
    """Median / mean angle (degrees) between rendered and true camera-space normals."""
    data = ply_format.read(ply)
    g = data_to_gaussians(data)
    scene = scene_format.read(scene_path)
    views, _ = load_views(scene_path, scene, 1)
    _, test = split_views(views, "every8")
    test_names = {v.name for v in test}
    per_split: dict[str, list[np.ndarray]] = {"test": [], "all": []}
    with torch.no_grad():
        for v in views:
            out = render_view(g, v.camera, data.sh_degree, torch.zeros(3), backend)
            n = out.normal.numpy()
            gt = np.load(gt_dir / "normal" / (Path(v.name).stem + ".npy"))
            valid = (np.linalg.norm(gt, axis=-1) > 0.5) & (out.alpha.numpy() > 0.5) & (np.linalg.norm(n, axis=-1) > 1e-6)
            n = n[valid] / np.linalg.norm(n[valid], axis=-1, keepdims=True)
            gt_v = gt[valid] / np.linalg.norm(gt[valid], axis=-1, keepdims=True)
            angle = np.degrees(np.arccos(np.clip((n * gt_v).sum(-1), -1, 1)))
            per_split["all"].append(angle)
            if v.name in test_names:
                per_split["test"].append(angle)
    out_stats = {}
    for split, angles in per_split.items():
        a = np.concatenate(angles)
        out_stats[f"normal_median_{split}"] = float(np.median(a))
        out_stats[f"normal_mean_{split}"] = float(np.mean(a))
    return out_stats


def main() -> None:
    keep_freed_memory()  # as the langsurf command does
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("/tmp/langsurf_stage1_synth"))
    ap.add_argument("--iterations", type=int, default=None, help="default: the automatic CPU schedule")
    ap.add_argument("--variants", default="flatten,no-flatten")
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--eval-every", type=int, default=0, help="also print test PSNR against training time every N iterations")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    data = args.work / "synth"
    if not (data / "images").is_dir():
        generate(data, SynthConfig(seed=0, views=24, width=320, height=240))
    run_colmap(data, ColmapConfig(source="colmap"))
    rows = []
    for variant in args.variants.split(","):
        config = TrainConfig(iterations=args.iterations, backend=args.backend, flatten_weight=100.0 if variant == "flatten" else 0.0, eval_every=args.eval_every)
        paths = TrainPaths(data / "scene.h5", args.work / f"stage1_{variant}.ply")
        curve = []

        def progress(task: str, done: int, total: int | None = None, **m: object) -> None:
            if "test_psnr" in m:
                curve.append({"iteration": done, "seconds": round(float(m["seconds"]), 1), "cpu_seconds": round(float(m["cpu_seconds"]), 1), "test_psnr": round(float(m["test_psnr"]), 2), "gaussians": m["gaussians"]})
                print(json.dumps({"variant": variant, **curve[-1]}), flush=True)

        r = run_train(paths, config, progress, force=True)
        row = {
            "variant": variant, "iterations": r.iterations, "seconds": round(r.seconds, 1), "cpu_seconds": round(r.cpu_seconds, 1), "gaussians": r.gaussians,
            "train_psnr": round(r.train_psnr, 2), "test_psnr": round(r.test_psnr, 2), "test_ssim": round(r.test_ssim, 4),
            "ms_per_it": {k: round(1000 * v, 1) for k, v in r.timing.items()}, "curve": curve,
            **{k: round(v, 2) for k, v in normal_angles(paths.out, data / "scene.h5", data / "gt", args.backend).items()},
        }
        rows.append(row)
        print(json.dumps(row), flush=True)
    if args.json:
        print(json.dumps({"rows": rows}))
        return
    keys = [k for k in rows[0] if k not in ("ms_per_it", "curve")]
    print(" | ".join(keys))
    for row in rows:
        print(" | ".join(str(row[k]) for k in keys))
    for row in rows:
        print(row["variant"], "ms per iteration:", row["ms_per_it"], "total", round(sum(row["ms_per_it"].values()), 1))
        for p in row["curve"]:
            print(f"   {row['variant']} at {p['seconds'] / 60:.2f} min (it {p['iteration']}): test PSNR {p['test_psnr']}")


if __name__ == "__main__":
    main()
