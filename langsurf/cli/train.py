"""`langsurf train DATA --stage N`: Gaussians from scene.h5 and its photos -> DATA/stage1.ply; the language field
(stage 2, from stage1.ply, hcam.h5, autoencoder.h5) -> DATA/stage2.ply; instance features (stage 3) -> DATA/stage3.ply."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from langsurf import scene_folder
from langsurf.cli.common import (
    BackendOpt, BackgroundOpt, DataArg, DownscaleOpt, EvalSplit, EvalSplitOpt, ForceOpt, JsonOpt, QuietOpt, SceneOpt, SeedOpt, TestSceneOpt,
    optional_value, print_summary, progress_display,
)
from langsurf.stages.train import Stage2Config, Stage3Config, TrainConfig, TrainPaths, run_train
from langsurf.training.stage2 import BASELINES

_D, _D2, _D3 = TrainConfig(), Stage2Config(), Stage3Config()


def train(
    data: DataArg = Path("."),
    stage: Annotated[int, typer.Option("--stage", min=1, max=3, help="1: RGB + flatten loss (3DGS/PGSR). 2: language latents per level + PGSR geometry (L_geo, L2, L_sg, L_s3d), from stage1.ply, hcam.h5, autoencoder.h5. 3: instance features (L_icd), from stage2.ply.")] = 1,
    scene: SceneOpt = None,
    out: Annotated[Optional[Path], typer.Option("--out", help="PLY to write (default DATA/stageN.ply); the checkpoint goes beside it (.ckpt).")] = None,
    test_scene: TestSceneOpt = None,
    init: Annotated[Optional[Path], typer.Option("--init", help="Start from this 3DGS PLY instead of scene.h5's sparse points: graphdeco's point_cloud.ply, gsplat's or a langsurf stage PLY (SH degree 0-3, the world frame of scene.h5).")] = None,
    iterations: Annotated[Optional[int], typer.Option("--iterations", min=1, help="Training iterations. Defaults scale to the scene for a 2-core CPU. Stage 1: 180 per training view, within 2000-7000 (paper, GPU: 7000). Stage 2: 40 per training view, within 600-2000 (paper: 23000; an iteration renders two views and costs ~10 stage-1 iterations). Stage 3: 20 per training view, within 300-1000 (paper: 10000; only the instance features train).")] = None,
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
    hcam: Annotated[Optional[Path], typer.Option("--hcam", help="Stages 2, 3: hcam.h5 with latents (default DATA/hcam.h5).")] = None,
    autoencoder: Annotated[Optional[Path], typer.Option("--autoencoder", help="Stages 2, 3: the autoencoder.h5 that made hcam.h5's latents (default DATA/autoencoder.h5).")] = None,
    start: Annotated[Optional[Path], typer.Option("--from", help="Stages 2, 3: the PLY to start from (default stage1.ply / stage2.ply beside --out).")] = None,
    baseline: Annotated[str, typer.Option("--baseline", help=f"Stage 2: langsurf (the paper), or langsplat: LangSplat's recipe, stage-1 geometry frozen, only the latents train with L1, no geometry, grouping or 3D terms. One of {', '.join(BASELINES)}.")] = _D2.baseline,
    no_geo: Annotated[bool, typer.Option("--no-geo", help="Stage 2 ablation: without L_geo (PGSR's normal-depth, multi-view geometric and photometric terms).")] = False,
    no_sg: Annotated[bool, typer.Option("--no-sg", help="Stage 2 ablation: without L_sg (semantic grouping).")] = False,
    no_s3d: Annotated[bool, typer.Option("--no-s3d", help="Stage 2 ablation: without L_s3d (KL to the nearest Gaussians).")] = False,
    latent_init: Annotated[Optional[str], typer.Option("--latent-init", help="Stage 2: how the latents start. lift: each Gaussian at the blend-weighted mean of the HCAM latents of the pixels it renders onto (fewer wrong labels in 3D); zeros: LangSplat's start. Default: lift, zeros with --baseline langsplat.")] = None,
    lr_lang: Annotated[Optional[float], typer.Option("--lr-lang", help="Stage 2: learning rate of the language latents. Default: 0.001 from the lift; 0.01 from zeros (LangSplat: 0.0025 over 30k GPU iterations; higher for the CPU's shorter run).")] = None,
    latent_weight: Annotated[float, typer.Option("--latent-weight", min=0.0, help="Stage 2: weight of the L2 between rendered and HCAM latents, per level.")] = _D2.latent_weight,
    sg_weight: Annotated[float, typer.Option("--sg-weight", min=0.0, help="Stage 2: weight of L_sg = mean over masks of 2 Var(mask) (the pairwise squared distances through the mask means).")] = _D2.grouping_weight,
    s3d_weight: Annotated[float, typer.Option("--s3d-weight", min=0.0, help="Stage 2: weight of L_s3d.")] = _D2.spatial_weight,
    knn: Annotated[int, typer.Option("--knn", min=1, help="Stage 2: L_s3d's k nearest Gaussians (scipy cKDTree).")] = _D2.knn,
    knn_every: Annotated[int, typer.Option("--knn-every", min=1, help="Stage 2: rebuild the kNN graph every N iterations (and whenever the Gaussian count changes).")] = _D2.knn_every,
    temperature: Annotated[float, typer.Option("--temperature", help="Stage 2: L_s3d's softmax temperature T, p = softmax(latent / T) per level (latents are unit vectors).")] = _D2.temperature,
    normal_weight: Annotated[float, typer.Option("--normal-weight", min=0.0, help="Stage 2: PGSR's single-view normal-depth weight.")] = _D2.normal_weight,
    geo_weight: Annotated[float, typer.Option("--geo-weight", min=0.0, help="Stage 2: PGSR's multi-view geometric weight.")] = _D2.geo_weight,
    ncc_weight: Annotated[float, typer.Option("--ncc-weight", min=0.0, help="Stage 2: PGSR's multi-view photometric (7x7 NCC) weight.")] = _D2.ncc_weight,
    ins_width: Annotated[int, typer.Option("--ins-width", min=1, help="Stage 3: instance feature channels (paper: 3), initialised from the l, m, s latents in that order.")] = _D3.width,
    dmin: Annotated[float, typer.Option("--dmin", help="Stage 3: L_icd's margin D_min between the mean instance features of two masks.")] = _D3.dmin,
    lr_ins: Annotated[float, typer.Option("--lr-ins", help="Stage 3: learning rate of the instance features.")] = _D3.lr_ins,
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
    common = dict(
        iterations=iterations, downscale=downscale, eval_split=eval_split.value, seed=seed,
        background=optional_value(background) or _D.background, save_every=save_every, eval_every=eval_every, backend=backend,
    )
    config: TrainConfig | Stage2Config | Stage3Config
    if stage == 2:
        config = Stage2Config(
            **common, baseline=baseline, geometry=not no_geo, grouping=not no_sg, spatial=not no_s3d, latent_init=latent_init, lr_lang=lr_lang,
            latent_weight=latent_weight, grouping_weight=sg_weight, spatial_weight=s3d_weight, knn=knn, knn_every=knn_every,
            temperature=temperature, normal_weight=normal_weight, geo_weight=geo_weight, ncc_weight=ncc_weight,
        )
    elif stage == 3:
        config = Stage3Config(**common, width=ins_width, dmin=dmin, lr_ins=lr_ins)
    else:
        config = TrainConfig(
            stage=stage, **common, sh_degree=sh_degree, sh_every=sh_every, max_gaussians=max_gaussians, densify_from=densify_from,
            densify_until=densify_until, densify_every=densify_every, opacity_reset_every=opacity_reset_every,
            grad_threshold=grad_threshold, l1_weight=l1_weight, ssim_weight=ssim_weight, flatten_weight=flatten_weight,
        )
    paths = TrainPaths(scene=scene or data / scene_folder.SCENE, out=out or data / scene_folder.stage_ply(stage), test_scene=test_scene,
                       init=init, hcam=hcam, autoencoder=autoencoder, previous=start)
    with progress_display(quiet) as progress:
        result = run_train(paths, config, progress, resume=resume, force=force)
    summary = {
        "ply": result.ply, "checkpoint": result.checkpoint, "up_to_date": result.up_to_date,
        "iterations": result.iterations, "seconds": round(result.seconds, 2), "cpu_seconds": round(result.cpu_seconds, 2), "gaussians": result.gaussians,
        "train_psnr": result.train_psnr, "test_psnr": result.test_psnr, "test_ssim": result.test_ssim,
        "train_views": result.train_views, "test_views": result.test_views, "image_size": f"{result.width}x{result.height}",
        "ms_per_iteration": {k: round(1000 * v, 2) for k, v in result.timing.items()},
    }
    print_summary(f"stage {stage} training", summary, as_json)
