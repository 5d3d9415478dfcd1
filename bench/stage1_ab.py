"""A/B of two versions of the cpu rasterizer kernel inside whole stage-1 training iterations, in one process.

    .venv/bin/python bench/stage1_ab.py SCENE.h5 HEAD~1 HEAD [--ply stage1.ply] [--iterations 40]

bench/rasterizer_ab.py compares kernels on the benchmark's scene of small Gaussians; this compares them where
training spends its time: render, loss, backward and Adam step of SCENE's training views, with the Gaussians of
--ply (default: the initial ones from the sparse points, large and few). Each iteration runs with A and then
with B, from the same Gaussians (B's optimiser steps a copy), so the machine's drift cancels in the ratio.
Prints the median time per iteration of each and the median ratio B/A.
"""

from __future__ import annotations

import argparse
import copy
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch
from rasterizer_ab import build, source_text

from langsurf.formats import gaussians as ply_format
from langsurf.formats import scene as scene_format
from langsurf.runtime import keep_freed_memory
from langsurf.splat import _cpu, losses
from langsurf.splat.gaussians import init_from_points
from langsurf.scene_folder import load_views, split_views
from langsurf.training.common import data_to_gaussians, make_optimizer, render_view
from langsurf.training.stage1 import TrainConfig, learning_rates


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene", type=Path)
    ap.add_argument("a", help="a kernel file or a git revision")
    ap.add_argument("b", help="a kernel file or a git revision")
    ap.add_argument("--ply", type=Path)
    ap.add_argument("--iterations", type=int, default=40)
    args = ap.parse_args()
    keep_freed_memory()  # as the langsurf command does
    kernels = [build(source_text(args.a)), build(source_text(args.b))]
    scene = scene_format.read(args.scene)
    views, _ = load_views(args.scene, scene, 1)
    train, _ = split_views(views, "every8")
    g0 = data_to_gaussians(ply_format.read(args.ply)) if args.ply else init_from_points(scene.points_xyz, scene.points_rgb, 3)
    models = [g0, copy.deepcopy(g0)]
    opts = [make_optimizer(g, learning_rates(TrainConfig(), 1.0 / scene.scale)) for g in models]
    cfg = losses.PhotometricLossConfig()
    times: list[list[float]] = [[], []]
    for it in range(args.iterations + 2):
        v = train[it % len(train)]
        for k in (0, 1):
            _cpu.extension = lambda source, m=kernels[k]: m  # _cpu asks only for rasterize.cpp
            t0 = time.perf_counter()
            out = render_view(models[k], v.camera, 3, torch.zeros(3), "cpu")
            loss, _ = losses.photometric_loss(out.color, v.image, models[k].scales, scene.scale, cfg)
            loss.backward()
            opts[k].step()
            opts[k].zero_grad(set_to_none=True)
            if it >= 2:  # warm-up
                times[k].append(1000 * (time.perf_counter() - t0))
    ratio = statistics.median(b / a for a, b in zip(*times))
    print(f"{len(g0)} Gaussians, {train[0].camera.width}x{train[0].camera.height}, {args.iterations} iterations each")
    print(f"A {statistics.median(times[0]):.2f} ms  B {statistics.median(times[1]):.2f} ms  B/A {ratio:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
