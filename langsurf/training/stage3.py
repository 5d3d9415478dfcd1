"""Stage 3: instance features (LangSurf's step 3), from stage2.ply and hcam.h5's instance (l-level) masks.

Each Gaussian gets an instance feature params["ins"] [N, width], initialised from its language latents (the
paper: "well-trained language features initialise the instance features"): the l, m and s latents in that order,
cut to `width` (default 3: the l-level latent, the paper's f_ins in R³); widths above 9 are padded with zeros.
Only the instance features train. Per iteration, on one training view: the rendered instance map's mean over
each l-level mask (z_ins, paper eq.) and L_icd = (1/M) Σ_{j != k} ReLU(D_min - ||z_j - z_k||), M the masks seen
(splat/semantic.py). Masks smaller than `min_mask_pixels` are left out (a sliver's mean is mostly its border).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
import torch
from torch import Tensor

from langsurf import scene_folder
from langsurf.errors import LangsurfError, check_range
from langsurf.scene_folder import View
from langsurf.splat import semantic
from langsurf.splat.gaussians import Gaussians
from langsurf.splat.rasterize import RenderOutput
from langsurf.training.common import background_tensor, load_training_views, render_view
from langsurf.training.loop import Setup, TrainPaths
from langsurf.training.segments import LATENT, check_latent_source, previous_ply, read_language_inputs, read_previous_stage

INSTANCE_LEVEL = "l"


@dataclass
class Stage3Config:
    """Options of `langsurf train --stage 3`. None means "scale to the scene"."""

    stage: int = 3
    iterations: int | None = None  # auto: 20 per training view, within 300-1000 (paper, GPU: 10000)
    downscale: int | None = None
    eval_split: str = scene_folder.DEFAULT_EVAL_SPLIT
    seed: int = 0
    width: int = 3  # instance feature channels (paper: 3)
    dmin: float = 1.0  # L_icd's margin D_min between the mean features of two masks
    lr_ins: float = 0.01
    min_mask_pixels: int = 50
    background: str = "black"
    save_every: int = 500
    eval_every: int = 0
    backend: str = "auto"

    def __post_init__(self) -> None:
        """Every option in its range before any work (the CLI's typer ranges, for Python callers too)."""
        for option, value, low in (("--iterations", self.iterations, 1), ("--downscale", self.downscale, 1), ("--seed", self.seed, 0),
                                   ("--ins-width", self.width, 1), ("min_mask_pixels", self.min_mask_pixels, 1),
                                   ("--save-every", self.save_every, 0), ("--eval-every", self.eval_every, 0)):
            check_range(option, value, low)
        check_range("--dmin", self.dmin, 0, above=True)
        check_range("--lr-ins", self.lr_ins, 0, above=True)


def initial_instances(lang: Tensor, width: int) -> Tensor:  # [N, 9] -> [N, width]
    """The l, m, s latents in that order, cut to `width`, zero-padded past 9 channels."""
    levels = lang.reshape(lang.shape[0], -1, LATENT).flip(1).reshape(lang.shape[0], -1)
    if width <= levels.shape[1]:
        return levels[:, :width].clone()
    return torch.cat([levels, levels.new_zeros(lang.shape[0], width - levels.shape[1])], dim=1)


class Stage3:
    """The stage-3 spec for `training.loop.run_stage`."""

    number = 3
    densify = None

    def __init__(self, config: Stage3Config) -> None:
        self.config = config
        self.last_terms: dict[str, float] = {}

    def setup(self, paths: TrainPaths) -> Setup:
        self.previous, prev_provenance, prev_digest = read_previous_stage(paths, self.number, needs=("lang",))
        scene = scene_folder.read_scene(paths.scene)
        downscale = scene_folder.scene_downscale(scene, self.config.downscale)
        train_views, test_views, inputs = load_training_views(paths.scene, scene, paths.test_scene, downscale, self.config.eval_split)
        self.language = read_language_inputs(paths, scene, train_views)
        check_latent_source(previous_ply(paths, self.number), prev_provenance, self.language)
        if self.config.width < 1:
            raise LangsurfError(f"--ins-width must be >= 1, got {self.config.width}")
        it = self.config.iterations or int(min(1000, max(300, 20 * len(train_views))))
        cfg = dataclasses.replace(self.config, iterations=it, downscale=downscale)
        self.config = cfg
        self.background = background_tensor(cfg.background)
        self.frozen = tuple(name for name in self.previous.params if name != "ins")
        inputs.update(stage2=prev_digest, **self.language.digests)
        provenance = {k: prev_provenance[k] for k in ("frame", "normalization", "encoder", "autoencoder", "lang_levels") if k in prev_provenance}
        return Setup(
            train_views, test_views, inputs, dataclasses.asdict(cfg), it, cfg.seed, 1.0 / scene.scale,
            self.background, cfg.backend, cfg.save_every, cfg.eval_every, provenance=provenance,
        )

    def init_gaussians(self) -> Gaussians:
        g = self.previous
        g.add_feature("ins", initial_instances(g.params["lang"].detach(), self.config.width))
        return g

    def learning_rates(self) -> dict[str, float]:
        return {"ins": self.config.lr_ins}

    def before_iteration(self, optimizer: torch.optim.Optimizer, iteration: int) -> None:
        pass

    def sh_degree(self, iteration: int) -> int:
        return self.previous.sh_degree

    def render(self, g: Gaussians, view: View, iteration: int) -> RenderOutput:
        return render_view(g, view.camera, g.sh_degree, self.background, self.config.backend, channels=g.params["ins"])

    def loss(self, g: Gaussians, view: View, out: RenderOutput, iteration: int) -> Tensor:
        seg = self.language.segments[view.name]
        z, counts = semantic.mask_means(out.channels, seg.seg[INSTANCE_LEVEL], seg.count(INSTANCE_LEVEL))
        icd = semantic.contrastive_loss(z[counts >= self.config.min_mask_pixels], self.config.dmin)
        self.last_terms = {"icd": float(icd.detach())}
        return icd
