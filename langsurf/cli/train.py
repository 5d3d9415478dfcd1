"""`langsurf train DATA --stage 1`: Gaussians from scene.h5 and its photos -> DATA/stage1.ply."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from langsurf import scene_folder
from langsurf.cli.common import (
    BackendOpt, BackgroundOpt, DataArg, DownscaleOpt, EvalSplit, EvalSplitOpt, ForceOpt, JsonOpt, QuietOpt, SceneOpt, SeedOpt, TestSceneOpt,
    optional_value, print_summary, progress_display,
)
from langsurf.stages.train import TrainConfig, TrainPaths, run_train

_D = TrainConfig()


def train(
    data: DataArg = Path("."),
    stage: Annotated[int, typer.Option("--stage", min=1, max=3, help="1: RGB + flatten loss (3DGS/PGSR). 2, 3: not implemented yet.")] = 1,
    scene: SceneOpt = None,
    out: Annotated[Optional[Path], typer.Option("--out", help="PLY to write (default DATA/stage1.ply); the checkpoint goes beside it (.ckpt).")] = None,
    test_scene: TestSceneOpt = None,
    iterations: Annotated[Optional[int], typer.Option("--iterations", min=1, help="Training iterations. Default scales to the scene for a CPU: 180 per training view, within 2000-7000. The paper's stage 1 (GPU): 7000.")] = None,
    downscale: DownscaleOpt = None,
    eval_split: EvalSplitOpt = EvalSplit(_D.eval_split),
    seed: SeedOpt = _D.seed,
    sh_degree: Annotated[int, typer.Option("--sh-degree", min=0, max=3, help="Final spherical-harmonics degree (0-3), raised one step every --sh-every iterations.")] = _D.sh_degree,
    sh_every: Annotated[Optional[int], typer.Option("--sh-every", min=1, help="Iterations per SH degree step. Default: iterations/7 (3DGS: 1000).")] = None,
    max_gaussians: Annotated[Optional[int], typer.Option("--max-gaussians", min=1, help="Cap on the number of Gaussians (densification stops growing there). Default: one per pixel of a training image (CPU); 3DGS has no cap.")] = None,
    densify_from: Annotated[Optional[int], typer.Option("--densify-from", min=0, help="First densification iteration. Default: iterations/14 (3DGS: 500).")] = None,
    densify_until: Annotated[Optional[int], typer.Option("--densify-until", min=0, help="Last densification iteration. Default: iterations/2 (3DGS: 15000 of 30000).")] = None,
    densify_every: Annotated[Optional[int], typer.Option("--densify-every", min=1, help="Densify every N iterations. Default: iterations/70, >= 20 (3DGS: 100).")] = None,
    opacity_reset_every: Annotated[Optional[int], typer.Option("--opacity-reset-every", min=0, help="Reset opacities every N iterations while densifying, 0 = never. Default: 3/7 of the iterations (3DGS: 3000).")] = None,
    grad_threshold: Annotated[float, typer.Option("--grad-threshold", min=0.0, help="Clone/split Gaussians whose mean screen-space gradient (NDC) exceeds this (3DGS: 0.0002).")] = _D.grad_threshold,
    l1_weight: Annotated[float, typer.Option("--l1-weight", min=0.0, help="Weight of L1 (0 = off).")] = _D.l1_weight,
    ssim_weight: Annotated[float, typer.Option("--ssim-weight", min=0.0, help="Weight of 1 - SSIM (0 = off).")] = _D.ssim_weight,
    flatten_weight: Annotated[float, typer.Option("--flatten-weight", min=0.0, help="Weight of PGSR's flatten loss mean(min scale), scales in normalised scene units (0 = off).")] = _D.flatten_weight,
    background: BackgroundOpt = None,
    save_every: Annotated[int, typer.Option("--save-every", min=0, help="Write the checkpoint every N iterations (0: only at the end and on Ctrl-C).")] = _D.save_every,
    eval_every: Annotated[int, typer.Option("--eval-every", min=0, help="Evaluate the test views every N iterations (0: only at the end); not counted as training time.")] = _D.eval_every,
    resume: Annotated[bool, typer.Option("--resume", help="Continue from the checkpoint beside the output PLY (same inputs and options).")] = False,
    backend: BackendOpt = _D.backend,
    force: ForceOpt = False,
    quiet: QuietOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Optimise Gaussians against the posed photos of scene.h5 and write a standard 3DGS PLY.

    Defaults fit a 2-core CPU and scale to the scene (iterations, downscale, densification schedule); the
    paper's GPU schedule is --iterations 7000 --downscale 1 --densify-from 500 --densify-until 15000
    --densify-every 100 --opacity-reset-every 3000 --sh-every 1000. Ctrl-C saves a checkpoint; --resume continues.
    """
    config = TrainConfig(
        stage=stage, iterations=iterations, downscale=downscale, eval_split=eval_split.value, seed=seed, sh_degree=sh_degree,
        sh_every=sh_every, max_gaussians=max_gaussians, densify_from=densify_from, densify_until=densify_until,
        densify_every=densify_every, opacity_reset_every=opacity_reset_every, grad_threshold=grad_threshold,
        l1_weight=l1_weight, ssim_weight=ssim_weight, flatten_weight=flatten_weight, background=optional_value(background) or _D.background,
        save_every=save_every, eval_every=eval_every, backend=backend,
    )
    paths = TrainPaths(scene=scene or data / scene_folder.SCENE, out=out or data / scene_folder.stage_ply(stage), test_scene=test_scene)
    with progress_display(quiet) as progress:
        result = run_train(paths, config, progress, resume=resume, force=force)
    if result.up_to_date and not as_json:
        print(f"{result.ply} is up to date (same inputs and options); use --force to train again")
    summary = {
        "ply": result.ply, "checkpoint": result.checkpoint, "up_to_date": result.up_to_date,
        "iterations": result.iterations, "seconds": round(result.seconds, 2), "cpu_seconds": round(result.cpu_seconds, 2), "gaussians": result.gaussians,
        "train_psnr": result.train_psnr, "test_psnr": result.test_psnr, "test_ssim": result.test_ssim,
        "train_views": result.train_views, "test_views": result.test_views, "resolution": f"{result.width}x{result.height}",
        "ms_per_iteration": {k: round(1000 * v, 2) for k, v in result.timing.items()},
    }
    print_summary(f"stage {stage} training", summary, as_json)
