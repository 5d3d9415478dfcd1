"""Stage 1: 3DGS photometric training (0.8 L1 + 0.2 D-SSIM) with PGSR's flatten loss, 3DGS learning-rate
schedules, SH degree ramp and densification, from the sparse points of scene.h5 (random points without them).

Training runs in the world frame of the input poses, so `stage1.ply` overlays the user's COLMAP model; the
scene's normalisation scale only sets the size-dependent thresholds and the position learning rate.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
import numpy as np
import torch
from torch import Tensor

from langsurf import scene_folder
from langsurf.errors import LangsurfError, check_range
from langsurf.formats import gaussians as ply_format
from langsurf.formats.common import file_digest
from langsurf.scene_folder import View
from langsurf.splat import losses
from langsurf.splat.densify import DensifyStrategy
from langsurf.splat.gaussians import Gaussians, init_from_points
from langsurf.splat.rasterize import RenderOutput
from langsurf.training.common import background_tensor, data_to_gaussians, load_training_views, render_view
from langsurf.training.loop import Setup, TrainPaths


@dataclass
class TrainConfig:
    """Options of `langsurf train --stage 1`. None means "scale to the scene" (see `resolve`)."""

    stage: int = 1
    iterations: int | None = None  # auto: 180 per training view, between 2000 and 7000 (paper: 7000)
    downscale: int | None = None  # auto: power of two bringing the longer image side to <= 320 px
    eval_split: str = scene_folder.DEFAULT_EVAL_SPLIT  # "every8": every 8th image is a test view; "none": train on all
    seed: int = 0
    sh_degree: int = 3
    sh_every: int | None = None  # raise the SH degree every this many iterations; auto: iterations / 7
    max_gaussians: int | None = None  # auto: one per pixel of a (downscaled) training image
    densify_from: int | None = None  # auto: iterations / 14 (3DGS at 7k: 500)
    densify_until: int | None = None  # auto: iterations / 2 (3DGS: 15k of 30k)
    densify_every: int | None = None  # auto: iterations / 70, at least 20 (3DGS at 7k: 100)
    opacity_reset_every: int | None = None  # auto: 3/7 of the iterations (3DGS at 7k: 3000)
    grad_threshold: float = 0.0002
    init_opacity: float = 0.1
    random_points: int = 5000  # initial points when scene.h5 has no sparse points
    lr_means: float = 1.6e-4  # x scene extent, decays exponentially to lr_means_final at lr_means_steps
    lr_means_final: float = 1.6e-6
    # auto: iterations x 30/7. 3DGS decays over 30k steps and its 7k-iteration result (the paper's stage 1) stops
    # at 7/30 of the decay; decaying fully within a short run froze the positions too early (synthetic scene,
    # 2000 its: 29.5 dB held out with a full decay, 30.1 dB at 7/30 of a longer one).
    lr_means_steps: int | None = None
    lr_scales: float = 0.005
    lr_quats: float = 0.001
    lr_opacity: float = 0.05
    lr_sh: float = 0.0025  # DC; the higher coefficients get lr_sh / 20
    l1_weight: float = 0.8
    ssim_weight: float = 0.2
    flatten_weight: float = 100.0
    background: str = "black"  # "black" or "white"
    save_every: int = 1000  # checkpoint every this many iterations (0: only at the end and on Ctrl-C)
    eval_every: int = 0  # evaluate the test views every this many iterations (0: only at the end)
    backend: str = "auto"

    def __post_init__(self) -> None:
        """Every option in its range before any work (the CLI's typer ranges, for Python callers too)."""
        for option, value, low in (
            ("--iterations", self.iterations, 1), ("--downscale", self.downscale, 1), ("--seed", self.seed, 0),
            ("--sh-every", self.sh_every, 1), ("--max-gaussians", self.max_gaussians, 1), ("--densify-from", self.densify_from, 0),
            ("--densify-until", self.densify_until, 0), ("--densify-every", self.densify_every, 1),
            ("--opacity-reset-every", self.opacity_reset_every, 0), ("--save-every", self.save_every, 0), ("--eval-every", self.eval_every, 0),
            ("--l1-weight", self.l1_weight, 0), ("--ssim-weight", self.ssim_weight, 0), ("--flatten-weight", self.flatten_weight, 0),
            ("random_points", self.random_points, 1), ("lr_means_steps", self.lr_means_steps, 1),
        ):
            check_range(option, value, low)
        check_range("--sh-degree", self.sh_degree, 0, 3)
        for option, value in (("--grad-threshold", self.grad_threshold), ("lr_means", self.lr_means), ("lr_means_final", self.lr_means_final),
                              ("lr_scales", self.lr_scales), ("lr_quats", self.lr_quats), ("lr_opacity", self.lr_opacity), ("lr_sh", self.lr_sh)):
            check_range(option, value, 0, above=True)
        check_range("init_opacity", self.init_opacity, 0, 1, above=True)

    def resolve(self, n_train: int, width: int, height: int) -> "TrainConfig":
        """A copy with every automatic field filled in from the scene (training views, image size)."""
        it = self.iterations if self.iterations is not None else int(min(7000, max(2000, 180 * n_train)))
        return dataclasses.replace(
            self,
            iterations=it,
            max_gaussians=self.max_gaussians or width * height,
            sh_every=self.sh_every or max(1, it // 7),
            lr_means_steps=self.lr_means_steps or (30 * it) // 7,
            densify_from=self.densify_from if self.densify_from is not None else it // 14,
            densify_until=self.densify_until if self.densify_until is not None else it // 2,
            densify_every=self.densify_every or max(20, it // 70),
            opacity_reset_every=self.opacity_reset_every if self.opacity_reset_every is not None else (3 * it) // 7,
        )


def position_lr(config: TrainConfig, extent: float, iteration: int) -> float:
    """3DGS's exponential decay from lr_means to lr_means_final over lr_means_steps, scaled by the scene extent."""
    t = min(iteration / max(config.lr_means_steps or config.iterations or 1, 1), 1.0)
    return extent * math.exp((1 - t) * math.log(config.lr_means) + t * math.log(config.lr_means_final))


def learning_rates(config: TrainConfig, extent: float) -> dict[str, float]:
    """The initial learning rate of each stage-1 parameter (the position's decays, see `position_lr`)."""
    return {
        "means": config.lr_means * extent, "log_scales": config.lr_scales, "quats": config.lr_quats,
        "opacity_logits": config.lr_opacity, "sh_dc": config.lr_sh, "sh_rest": config.lr_sh / 20,
    }


class Stage1:
    """The stage-1 spec for `training.loop.run_stage`."""

    number = 1
    frozen: tuple[str, ...] = ()

    def __init__(self, config: TrainConfig) -> None:
        self.config = config
        self.densify: DensifyStrategy | None = None
        self.init: ply_format.GaussianData | None = None  # the --init PLY
        self.last_terms: dict[str, float] = {}

    def setup(self, paths: TrainPaths) -> Setup:
        scene = scene_folder.read_scene(paths.scene)
        downscale = scene_folder.scene_downscale(scene, self.config.downscale)
        train_views, test_views, inputs = load_training_views(paths.scene, scene, paths.test_scene, downscale, self.config.eval_split)
        if paths.init is not None:
            if paths.init.resolve() == paths.out.resolve():
                raise LangsurfError(f"--init {paths.init} is the PLY this run writes; pass another --out (or copy the file first)")
            self.init = ply_format.read(paths.init)
            inputs = {**inputs, "init": file_digest(paths.init)}
        w, h = train_views[0].camera.width, train_views[0].camera.height
        cfg = dataclasses.replace(self.config.resolve(len(train_views), w, h), downscale=downscale)
        assert cfg.iterations is not None  # filled by resolve()
        self.config, self.scene, self.extent = cfg, scene, 1.0 / scene.scale
        self.loss_config = losses.PhotometricLossConfig(cfg.l1_weight, cfg.ssim_weight, cfg.flatten_weight)
        self.background = background_tensor(cfg.background)
        self.densify = DensifyStrategy(
            grow_grad2d=cfg.grad_threshold, start_iter=cfg.densify_from, stop_iter=cfg.densify_until,
            every=cfg.densify_every, reset_every=cfg.opacity_reset_every, max_gaussians=cfg.max_gaussians,
        )
        return Setup(
            train_views, test_views, inputs, dataclasses.asdict(cfg), cfg.iterations, cfg.seed, self.extent,
            self.background, cfg.backend, cfg.save_every, cfg.eval_every,
            provenance={
                "frame": "world frame and units of the input poses of scene.h5",
                "normalization": {"center": [float(c) for c in scene.center], "scale": float(scene.scale)},
            },
        )

    def init_gaussians(self) -> Gaussians:
        cfg, center, radius = self.config, self.scene.center, self.extent
        if self.init is not None:
            return data_to_gaussians(with_sh_degree(self.init, cfg.sh_degree))
        return init_from_points(self.scene.points_xyz, self.scene.points_rgb, cfg.sh_degree, cfg.init_opacity,
                                bounds=(center - radius, center + radius), random_points=cfg.random_points, seed=cfg.seed,
                                orient=cfg.flatten_weight > 0)

    def learning_rates(self) -> dict[str, float]:
        return learning_rates(self.config, self.extent)

    def before_iteration(self, optimizer: torch.optim.Optimizer, iteration: int) -> None:
        for group in optimizer.param_groups:
            if group["name"] == "means":
                group["lr"] = position_lr(self.config, self.extent, iteration)

    def sh_degree(self, iteration: int) -> int:
        """The ramp 0, 1, ... every sh_every iterations; from an --init PLY it starts at that PLY's degree."""
        assert self.config.sh_every is not None
        start = self.init.sh_degree if self.init is not None else 0
        return min(max(start, iteration // self.config.sh_every), self.config.sh_degree)

    def render(self, g: Gaussians, view: View, iteration: int) -> RenderOutput:
        return render_view(g, view.camera, self.sh_degree(iteration), self.background, self.config.backend)

    def loss(self, g: Gaussians, view: View, out: RenderOutput, iteration: int) -> Tensor:
        loss, self.last_terms = losses.photometric_loss(out.color, view.image, g.scales, self.scene.scale, self.loss_config)
        return loss


def with_sh_degree(data: ply_format.GaussianData, degree: int) -> ply_format.GaussianData:
    """The RGB Gaussians of `data` with `degree` SH bands: higher coefficients cut, missing ones zero; stage 1
    trains no language features, so they are dropped."""
    k = (degree + 1) ** 2 - 1
    rest = data.sh_rest[:, :k]
    rest = np.concatenate([rest, np.zeros((len(data), k - rest.shape[1], 3), rest.dtype)], axis=1)
    return dataclasses.replace(data, sh_rest=rest, features={})
