"""Stage 2: the language-embedded surface field (LangSurf's step 2), from stage1.ply, hcam.h5 and autoencoder.h5.

Each Gaussian gets a language latent per level s, m, l (params["lang"] [N, 9], the levels side by side), rendered
with the colour, depth and normals. Per iteration, on one training view:

    L = 0.8 L1 + 0.2 (1 - SSIM) + 100 L_flat                      stage 1's terms, so the geometry keeps improving
      + w_lat  Σ_levels mean_{v with a segment} ||F(v) - H(v)||²  the HCAM latent of the segment under each pixel
      + w_sg   Σ_levels L_sg                                      semantic grouping (splat/semantic.py)
      + w_s3d  L_s3d                                              KL to the k nearest Gaussians
      + 0.015 L_normal + 0.03 L_mv_geo + 0.15 L_mv_ncc            PGSR (splat/geometry.py), one neighbour view

The semantic terms train the latents only: the latents are rendered in a second pass over the detached
geometry (`language_moves_geometry=False`, the default), and the geometry follows the RGB and PGSR terms.
Measured on the demo scene (`langsurf synth`, 24 views, 200 iterations): with one shared pass the semantic
gradients reshaped the geometry to fit the latents and the test PSNR fell from stage 1's 30.6 dB to 27.4 dB
(F-score 0.940, floater share 0.075, 2D mIoU 0.968); with the detached pass it stays at 30.9 dB with the same
semantics (F-score 0.945, floaters 0.064, mIoU 0.968). The second pass costs one forward/backward of the
rasterizer (~10% of an iteration).

The neighbour view of an iteration is drawn from the view's PGSR neighbours (up to 8 training views within 30°
and a distance band) by a generator seeded with (seed, iteration), so a resumed run draws the same. Stage 2
does not densify: the Gaussian set of stage 1 is kept (PGSR densifies on; on a CPU the extra Gaussians cost
time per iteration for little).

Initial latents (`latent_init`). "lift": each Gaussian starts at the blend-weighted mean of the HCAM latents of
the pixels it renders onto over the training views (`lift_latents`: one render per view; 1.3 s at 77k Gaussians and
21 views), the minimiser of sum_p w_i(p) ||f_i - H(p)||^2 per Gaussian. "zeros": LangSplat's start. From zeros,
the rendered-latent loss also teaches Gaussians that contribute little to a pixel a latent that corrects the blend
of those in front (a "compensation" latent, often of another category: Adam moves a Gaussian with tiny gradients
as far as any), and such Gaussians answer that category's query in 3D. Measured on bench/ablation.py's seed-1 scene
(840 iterations; "wrong surface" = share of a query's selection within tau of another object or the room;
variants zeros-start, lift-only, lift-lr-0.01, full):

    start, lr_lang          3D F   floaters  wrong surface  2D mIoU
    zeros, 0.01             0.944  0.063     0.029          0.947
    lift, no training       0.970  0.033     0.001          0.948
    lift, 0.01              0.935  0.081     0.044          0.946
    lift, 0.001 (default)   0.964  0.037     0.003          0.948

So from the lift the latents train at lr 0.001. The paper does not say how the latents start; the langsplat
baseline keeps zeros and 0.01.

Ablations (the paper's table) are options of the same code: `geometry=False` (w/o L_geo), `grouping=False`
(w/o L_sg), `spatial=False` (w/o L_s3d), `baseline="langsplat"`: LangSplat's recipe, the stage-1 geometry and
colours frozen, only the latents train, L1 on the rendered latents, no geometry, grouping or 3D terms.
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
from langsurf.models.base import LEVELS
from langsurf.scene_folder import View
from langsurf.splat import geometry, losses, semantic
from langsurf.splat.gaussians import Gaussians
from langsurf.splat.rasterize import RenderCamera, RenderOutput, rasterize
from langsurf.training.common import background_tensor, load_training_views, render_view
from langsurf.training.loop import Setup, TrainPaths
from langsurf.training.segments import LANG_WIDTH, LATENT, Segments, read_language_inputs, read_previous_stage

BASELINES = ("langsurf", "langsplat")
LATENT_INITS = ("lift", "zeros")
LR_LANG_FROM_ZEROS, LR_LANG_FROM_LIFT = 0.01, 0.001
GEOMETRY_PARAMS = ("means", "log_scales", "quats", "opacity_logits", "sh_dc", "sh_rest")


@dataclass
class Stage2Config:
    """Options of `langsurf train --stage 2`. None means "scale to the scene" (see `resolve`)."""

    stage: int = 2
    # auto: 40 per training view, within 600-2000 (paper, GPU: 23000). An iteration renders two views (the second
    # for the multi-view terms) and costs ~0.8 s of CPU at 77k Gaussians, 320x240 (~10x a stage-1 iteration).
    iterations: int | None = None
    downscale: int | None = None  # auto: as stage 1 (the longer side <= 320 px)
    eval_split: str = scene_folder.DEFAULT_EVAL_SPLIT
    seed: int = 0
    baseline: str = "langsurf"  # "langsplat": LangSplat's recipe (module docstring)
    geometry: bool = True  # L_geo (PGSR's three terms); False: the paper's "w/o L_geo"
    grouping: bool = True  # L_sg; False: "w/o L_sg"
    spatial: bool = True  # L_s3d; False: "w/o L_s3d"
    # The position's learning rate continues 3DGS's decay where the paper's step 1 leaves it (7k of 30k steps:
    # 5.5e-5 x extent) down to its end (1.6e-6) over the stage.
    lr_means: float = 5.5e-5
    lr_means_final: float = 1.6e-6
    lr_scales: float = 0.005
    lr_quats: float = 0.001
    lr_opacity: float = 0.05
    lr_sh: float = 0.0025  # DC; the higher coefficients get lr_sh / 20
    latent_init: str | None = None  # lift | zeros; None: lift, and zeros for the langsplat baseline (module docstring)
    language_moves_geometry: bool = False  # True: the semantic losses' gradients also reach the geometry (one pass)
    # None: 0.01 from zeros (LangSplat: 0.0025 over 30k GPU iterations; 4x for the CPU's ~1500), 0.001 from the lift,
    # which starts near the optimum (module docstring)
    lr_lang: float | None = None
    l1_weight: float = 0.8
    ssim_weight: float = 0.2
    flatten_weight: float = 100.0
    latent_weight: float = 1.0  # L2 of the rendered latents against HCAM's, per level
    grouping_weight: float = 0.5  # L_sg, per level
    spatial_weight: float = 0.1  # L_s3d
    knn: int = 8  # L_s3d's k nearest Gaussians
    knn_every: int = 200  # rebuild the kNN graph every this many iterations
    knn_sample: int = 8192  # L_s3d over this many random Gaussians per iteration (0: all)
    temperature: float = 0.1  # L_s3d's softmax temperature on the unit latents
    normal_weight: float = 0.015  # PGSR's single-view normal-depth consistency
    geo_weight: float = 0.03  # PGSR's multi-view geometric consistency
    ncc_weight: float = 0.15  # PGSR's multi-view photometric consistency (7x7 NCC)
    neighbours: int = 8  # PGSR: up to 8 neighbour views ...
    neighbour_angle: float = 30.0  # ... within 30 degrees ...
    neighbour_min_distance: float = 0.01  # ... and this distance band, in normalised scene units
    neighbour_max_distance: float = 1.5
    ncc_pixels: int = 2048  # patches per iteration for the NCC (PGSR on a GPU: 102400)
    background: str = "black"
    save_every: int = 500
    eval_every: int = 0
    backend: str = "auto"

    def __post_init__(self) -> None:
        """Every option in its range before any work (the CLI's typer ranges, for Python callers too)."""
        for option, value, low in (
            ("--iterations", self.iterations, 1), ("--downscale", self.downscale, 1), ("--seed", self.seed, 0),
            ("--knn", self.knn, 1), ("--knn-every", self.knn_every, 1), ("knn_sample", self.knn_sample, 0), ("neighbours", self.neighbours, 1),
            ("ncc_pixels", self.ncc_pixels, 1), ("--save-every", self.save_every, 0), ("--eval-every", self.eval_every, 0),
            ("--l1-weight", self.l1_weight, 0), ("--ssim-weight", self.ssim_weight, 0), ("--flatten-weight", self.flatten_weight, 0),
            ("--latent-weight", self.latent_weight, 0), ("--sg-weight", self.grouping_weight, 0), ("--s3d-weight", self.spatial_weight, 0),
            ("--normal-weight", self.normal_weight, 0), ("--geo-weight", self.geo_weight, 0), ("--ncc-weight", self.ncc_weight, 0),
        ):
            check_range(option, value, low)
        for option, value in (("--temperature", self.temperature), ("--lr-lang", self.lr_lang), ("lr_means", self.lr_means),
                              ("lr_means_final", self.lr_means_final), ("lr_scales", self.lr_scales), ("lr_quats", self.lr_quats),
                              ("lr_opacity", self.lr_opacity), ("lr_sh", self.lr_sh)):
            check_range(option, value, 0, above=True)
        if self.latent_init not in (None, *LATENT_INITS):
            raise LangsurfError(f"--latent-init must be one of {', '.join(LATENT_INITS)}, got {self.latent_init!r}")

    def resolve(self, n_train: int) -> "Stage2Config":
        if self.baseline not in BASELINES:
            raise LangsurfError(f"--baseline must be one of {', '.join(BASELINES)}, got {self.baseline!r}")
        init = self.latent_init or ("zeros" if self.langsplat else "lift")
        return dataclasses.replace(
            self, iterations=self.iterations or int(min(2000, max(600, 40 * n_train))),
            latent_init=init, lr_lang=self.lr_lang or (LR_LANG_FROM_LIFT if init == "lift" else LR_LANG_FROM_ZEROS),
        )

    @property
    def langsplat(self) -> bool:
        return self.baseline == "langsplat"


class Stage2:
    """The stage-2 spec for `training.loop.run_stage`."""

    number = 2
    densify = None

    def __init__(self, config: Stage2Config) -> None:
        self.config = config
        self.frozen: tuple[str, ...] = GEOMETRY_PARAMS if config.langsplat else ()
        self.last_terms: dict[str, float] = {}

    def setup(self, paths: TrainPaths) -> Setup:
        self.previous, prev_provenance, prev_digest = read_previous_stage(paths, self.number)
        scene = scene_folder.read_scene(paths.scene)
        downscale = scene_folder.scene_downscale(scene, self.config.downscale)
        train_views, test_views, inputs = load_training_views(paths.scene, scene, paths.test_scene, downscale, self.config.eval_split)
        self.language = read_language_inputs(paths, scene, train_views)
        cfg = dataclasses.replace(self.config.resolve(len(train_views)), downscale=downscale)
        assert cfg.iterations is not None
        self.config, self.scene, self.extent = cfg, scene, 1.0 / scene.scale
        self.train_views = train_views
        self.index = {v.name: i for i, v in enumerate(train_views)}
        self.background = background_tensor(cfg.background)
        self.photo_config = losses.PhotometricLossConfig(cfg.l1_weight, cfg.ssim_weight, cfg.flatten_weight)
        self.graph = semantic.NeighbourGraph(cfg.knn, cfg.knn_every)
        self.rays = {v.name: geometry.pixel_rays(v.camera.K, v.camera.height, v.camera.width) for v in train_views}
        self.edge = {v.name: geometry.edge_weight(v.image) for v in train_views}
        self.grey = {v.name: geometry.grey(v.image) for v in train_views}
        viewmats = torch.stack([v.camera.viewmat for v in train_views])
        self.neighbours = geometry.select_neighbours(
            viewmats, cfg.neighbours, cfg.neighbour_angle, cfg.neighbour_min_distance * self.extent,
            cfg.neighbour_max_distance * self.extent,
        )
        inputs.update(stage1=prev_digest, **self.language.digests)
        return Setup(
            train_views, test_views, inputs, dataclasses.asdict(cfg), cfg.iterations, cfg.seed, self.extent,
            self.background, cfg.backend, cfg.save_every, cfg.eval_every,
            provenance={
                "frame": prev_provenance.get("frame", "world frame and units of the input poses of scene.h5"),
                "normalization": {"center": [float(c) for c in scene.center], "scale": float(scene.scale)},
                "encoder": self.language.encoder, "autoencoder": self.language.digests["autoencoder"],
                "lang_levels": ",".join(LEVELS),
            },
        )

    def init_gaussians(self) -> Gaussians:
        g = self.previous
        if self.config.latent_init == "lift":
            lang = lift_latents(g, self.train_views, self.language.segments, self.background, self.config.backend)
        else:
            lang = torch.zeros(len(g), LANG_WIDTH)
        g.add_feature("lang", lang)
        return g

    def learning_rates(self) -> dict[str, float]:
        c = self.config
        assert c.lr_lang is not None  # resolved in setup
        lrs = {"lang": c.lr_lang}
        if not c.langsplat:
            lrs.update(means=c.lr_means * self.extent, log_scales=c.lr_scales, quats=c.lr_quats,
                       opacity_logits=c.lr_opacity, sh_dc=c.lr_sh, sh_rest=c.lr_sh / 20)
        return lrs

    def before_iteration(self, optimizer: torch.optim.Optimizer, iteration: int) -> None:
        c = self.config
        t = min(iteration / max(c.iterations or 1, 1), 1.0)
        for group in optimizer.param_groups:
            if group["name"] == "means":
                group["lr"] = self.extent * math.exp((1 - t) * math.log(c.lr_means) + t * math.log(c.lr_means_final))

    def sh_degree(self, iteration: int) -> int:
        return self.previous.sh_degree

    def render(self, g: Gaussians, view: View, iteration: int) -> RenderOutput:
        c = self.config
        if c.langsplat or c.language_moves_geometry:  # one pass: colour and latents share the geometry's gradient
            return render_view(g, view.camera, g.sh_degree, self.background, c.backend, channels=g.params["lang"])
        out = render_view(g, view.camera, g.sh_degree, self.background, c.backend)
        # The latents' own pass over the detached geometry: the semantic losses train the latents only, and the
        # geometry follows RGB and PGSR (module docstring).
        lang = channels_over_detached_geometry(g, view.camera, g.params["lang"], self.background, c.backend)
        return dataclasses.replace(out, channels=lang)

    def loss(self, g: Gaussians, view: View, out: RenderOutput, iteration: int) -> Tensor:
        c = self.config
        terms: dict[str, Tensor] = {}
        if not c.langsplat:
            photo, _ = losses.photometric_loss(out.color, view.image, g.scales, self.scene.scale, self.photo_config)
            terms["rgb"] = photo
        lat, sg = self._semantic(out.channels, view)
        terms["lat"] = c.latent_weight * lat
        if c.grouping and not c.langsplat and c.grouping_weight:
            terms["sg"] = c.grouping_weight * sg
        if c.spatial and not c.langsplat and c.spatial_weight:
            terms["s3d"] = c.spatial_weight * self._spatial(g, iteration)
        if c.geometry and not c.langsplat:
            terms.update(self._geometry(g, view, out, iteration))
        self.last_terms = {k: float(v.detach()) for k, v in terms.items()}
        return sum(terms.values())

    def _semantic(self, rendered: Tensor, view: View) -> tuple[Tensor, Tensor]:
        """(Σ_levels latent loss, Σ_levels L_sg) of the rendered latents [H, W, 9] of `view`."""
        seg = self.language.segments[view.name]
        power = 1 if self.config.langsplat else 2
        lat, sg = rendered.new_zeros(()), rendered.new_zeros(())
        for i, level in enumerate(LEVELS):
            f = rendered[..., i * LATENT : (i + 1) * LATENT]
            lat = lat + semantic.latent_loss(f, seg.seg[level], seg.latents[level], power)
            if self.config.grouping and not self.config.langsplat:
                sg = sg + semantic.grouping_loss(f, seg.seg[level], seg.count(level))
        return lat, sg

    def _spatial(self, g: Gaussians, iteration: int) -> Tensor:
        n, c = len(g), self.config
        anchors = None
        if c.knn_sample and c.knn_sample < n:
            gen = torch.Generator().manual_seed(int(np.random.default_rng([c.seed, iteration, 3]).integers(2**31)))
            anchors = torch.randint(n, (c.knn_sample,), generator=gen)
        return semantic.spatial_loss(g.params["lang"], self.graph.get(g.means, iteration), c.temperature, anchors)

    def _geometry(self, g: Gaussians, view: View, out: RenderOutput, iteration: int) -> dict[str, Tensor]:
        """PGSR's single-view term and, against one neighbour view, its two multi-view terms."""
        c, cam = self.config, view.camera
        rays = self.rays[view.name]
        covered = out.alpha.detach() > 0.5  # where something was rendered: the normal and depth mean something
        depth = geometry.unbiased_depth(out.normal, out.plane_distance, rays)
        terms = {}
        if c.normal_weight:
            nd = geometry.depth_normals(geometry.depth_points(depth, rays))
            terms["normal"] = c.normal_weight * geometry.normal_depth_loss(out.normal, nd, self.edge[view.name] * covered)
        candidates = self.neighbours[self.index[view.name]]
        if not candidates or not (c.geo_weight or c.ncc_weight):
            return terms
        rng = np.random.default_rng([c.seed, iteration, 2])
        nb = self.train_views[candidates[int(rng.integers(len(candidates)))]]
        out_nb = render_view(g, nb.camera, g.sh_degree, self.background, c.backend)
        depth_nb = geometry.unbiased_depth(out_nb.normal, out_nb.plane_distance, self.rays[nb.name])
        phi, valid = geometry.reprojection_error(depth, depth_nb, cam.K, nb.camera.K, cam.viewmat, nb.camera.viewmat)
        geo, mask = geometry.geometric_loss(phi, valid & covered)
        if c.geo_weight:
            terms["mv_geo"] = c.geo_weight * geo
        if c.ncc_weight:
            gen = torch.Generator().manual_seed(int(rng.integers(2**31)))
            ncc = geometry.photometric_loss(
                self.grey[view.name], self.grey[nb.name], out.normal, out.plane_distance, mask, torch.exp(-phi.detach()),
                cam.K, nb.camera.K, cam.viewmat, nb.camera.viewmat, max_pixels=c.ncc_pixels, generator=gen,
            )
            terms["mv_ncc"] = c.ncc_weight * ncc
        return terms


def channels_over_detached_geometry(g: Gaussians, camera: RenderCamera, channels: Tensor, background: Tensor, backend: str) -> Tensor:
    """[H, W, C] per-Gaussian `channels` [N, C] rendered with `g`'s geometry held fixed: gradients reach only them."""
    return rasterize(g.means.detach(), g.quats.detach(), g.scales.detach(), g.opacities.detach(), g.sh[:, :1].detach(), camera,
                     channels=channels, background=background, sh_degree=0, backend=backend).channels  # fmt: skip


def lift_latents(
    g: Gaussians, views: list[View], segments: dict[str, Segments], background: Tensor, backend: str
) -> Tensor:  # [N, 9]
    """Per Gaussian and level, the mean of the HCAM latents under the pixels it renders onto, weighted by its blend
    weight there, over `views` (zeros for a Gaussian no segment pixel sees). Both sums come from the gradient of
    one render per view: d/dc_i sum_p F(p) T(p) = sum_p w_i(p) T(p) for rendered channels F = sum_i w_i (c_i + 1)."""
    n = len(g)
    sums = torch.zeros(n, 2 * LANG_WIDTH)  # [sum w * latent | sum w] per level and channel
    for view in views:
        seg = segments[view.name]
        probes = torch.zeros(view.camera.height, view.camera.width, 2 * LANG_WIDTH)  # [latent under the pixel | 1 where a segment]
        for i, level in enumerate(LEVELS):
            ids = seg.seg[level]
            covered = ids >= 0
            probes[..., i * LATENT : (i + 1) * LATENT][covered] = seg.latents[level][ids[covered]]
            probes[..., LANG_WIDTH + i * LATENT : LANG_WIDTH + (i + 1) * LATENT][covered] = 1.0
        c = torch.zeros(n, 2 * LANG_WIDTH, requires_grad=True)
        with torch.enable_grad():
            rendered = channels_over_detached_geometry(g, view.camera, c + 1.0, background, backend)
            sums += torch.autograd.grad((rendered * probes).sum(), c)[0]
    weighted, weight = sums[:, :LANG_WIDTH], sums[:, LANG_WIDTH:]
    return torch.where(weight > 1e-6, weighted / weight.clamp_min(1e-6), torch.zeros_like(weighted))
