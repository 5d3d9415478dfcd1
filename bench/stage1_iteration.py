"""Where the time of one stage-1 training iteration goes, by phase, in wall and process-CPU milliseconds.

    .venv/bin/python bench/stage1_iteration.py SCENE.h5 [--ply stage1.ply] [--iterations 20] [--backend auto] [--json]

Renders the training views of SCENE (downscale 1) with the Gaussians of --ply (default: the initial ones from
the sparse points) and times, per iteration: render (rasterizer forward), loss (L1 + SSIM + flatten),
backward (rasterizer backward + loss backward), step (fused Adam), psnr/bookkeeping. Medians over the run.
CPU time counts all threads, so on an idle 2-core machine wall ~ CPU / 2 for the multi-threaded phases.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from langsurf.formats import gaussians as ply_format
from langsurf.formats import scene as scene_format
from langsurf.runtime import keep_freed_memory
from langsurf.splat import losses
from langsurf.splat.gaussians import init_from_points
from langsurf.scene_folder import load_views, split_views
from langsurf.training.common import data_to_gaussians, make_optimizer, render_view
from langsurf.training.stage1 import TrainConfig, learning_rates


def main() -> None:
    keep_freed_memory()  # as the langsurf command does
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene", type=Path)
    ap.add_argument("--ply", type=Path)
    ap.add_argument("--iterations", type=int, default=20)
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    scene = scene_format.read(args.scene)
    views, _ = load_views(args.scene, scene, 1)
    train, _ = split_views(views, "every8")
    g = data_to_gaussians(ply_format.read(args.ply)) if args.ply else init_from_points(scene.points_xyz, scene.points_rgb, 3)
    opt = make_optimizer(g, learning_rates(TrainConfig(), 1.0 / scene.scale))
    cfg = losses.PhotometricLossConfig()
    phases: dict[str, list[tuple[float, float]]] = {k: [] for k in ("render", "loss", "backward", "step")}
    for it in range(args.iterations + 2):
        v = train[it % len(train)]
        marks = [(time.perf_counter(), time.process_time())]
        out = render_view(g, v.camera, 3, torch.zeros(3), args.backend)
        out.means2d.retain_grad()
        marks.append((time.perf_counter(), time.process_time()))
        loss, _ = losses.photometric_loss(out.color, v.image, g.scales, scene.scale, cfg)
        marks.append((time.perf_counter(), time.process_time()))
        loss.backward()
        marks.append((time.perf_counter(), time.process_time()))
        opt.step()
        opt.zero_grad(set_to_none=True)
        marks.append((time.perf_counter(), time.process_time()))
        if it >= 2:  # warm-up
            for k, (a, b) in zip(phases, zip(marks, marks[1:])):
                phases[k].append((1000 * (b[0] - a[0]), 1000 * (b[1] - a[1])))
    table = {k: {"wall_ms": round(float(np.median([w for w, _ in v])), 1), "cpu_ms": round(float(np.median([c for _, c in v])), 1)} for k, v in phases.items()}
    table["total"] = {key: round(sum(row[key] for row in table.values()), 1) for key in ("wall_ms", "cpu_ms")}
    summary = {"gaussians": len(g), "resolution": f"{train[0].camera.width}x{train[0].camera.height}", "threads": torch.get_num_threads(), "phases": table}
    if args.json:
        print(json.dumps(summary))
        return
    print(f"{summary['gaussians']} Gaussians, {summary['resolution']}, {summary['threads']} threads")
    for k, row in table.items():
        print(f"  {k:<9} wall {row['wall_ms']:8.1f} ms   cpu {row['cpu_ms']:8.1f} ms")


if __name__ == "__main__":
    main()
