"""What the training loop, the stage specs and `render` share: rendering a view, evaluating, the optimiser,
Gaussians to and from their PLY data."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from langsurf.errors import LangsurfError
from langsurf import scene_folder
from langsurf.formats import gaussians as ply_format
from langsurf.formats import scene as scene_format
from langsurf.formats.common import file_digest
from langsurf.scene_folder import View
from langsurf.splat import losses
from langsurf.splat.gaussians import Gaussians
from langsurf.splat.rasterize import RenderCamera, RenderOutput, rasterize

BACKGROUNDS = ("black", "white")


def background_tensor(name: str) -> Tensor:  # [3]
    if name not in BACKGROUNDS:
        raise LangsurfError(f"--background must be {' or '.join(BACKGROUNDS)}, got {name!r}")
    return torch.ones(3) if name == "white" else torch.zeros(3)


def render_view(
    g: Gaussians, camera: RenderCamera, sh_degree: int, background: Tensor, backend: str, channels: Tensor | None = None
) -> RenderOutput:
    """Render `g` (SH colour up to `sh_degree`, plus optional per-Gaussian `channels` [N, C]) into `camera`."""
    return rasterize(
        g.means, g.quats, g.scales, g.opacities, g.sh, camera, channels=channels, background=background, sh_degree=sh_degree, backend=backend
    )


def evaluate(g: Gaussians, views: list[View], sh_degree: int, background: Tensor, backend: str) -> tuple[float, float]:
    """Mean PSNR and SSIM of the rendered colour over `views` (NaN when there are none)."""
    if not views:
        return math.nan, math.nan
    psnrs, ssims = [], []
    with torch.no_grad():
        for v in views:
            color = render_view(g, v.camera, sh_degree, background, backend).color.clamp(0, 1)
            psnrs.append(losses.psnr(color, v.image))
            ssims.append(float(losses.ssim(color, v.image)))
    return float(np.mean(psnrs)), float(np.mean(ssims))


def load_training_views(
    scene_path: Path, scene: scene_format.Scene, test_scene_path: Path | None, downscale: int, eval_split: str
) -> tuple[list[View], list[View], dict[str, Any]]:
    """(train views, test views, input digests): the views of scene.h5 split by `eval_split`, plus every view of
    the optional test scene as a test view. Every stage that trains against the photos loads them so."""
    views, digests = scene_folder.load_views(scene_path, scene, downscale)
    train_views, test_views = scene_folder.split_views(views, eval_split)
    if not train_views:
        raise LangsurfError(f"{scene_path}: no training views left after the hold-out split; use --eval-split none")
    inputs: dict[str, Any] = {"scene": file_digest(scene_path), "images": digests}
    if test_scene_path is not None:
        test_scene = scene_folder.read_scene(test_scene_path)
        extra, extra_digests = scene_folder.load_views(test_scene_path, test_scene, downscale)
        test_views += extra
        inputs.update(test_scene=file_digest(test_scene_path), test_images=extra_digests)
    return train_views, test_views, inputs


def make_optimizer(g: Gaussians, lrs: dict[str, float], frozen: tuple[str, ...] = ()) -> torch.optim.Adam:
    """Adam with one param group per parameter, named after it, at its learning rate `lrs[name]`.

    Every parameter of `g` is either trained (it has a learning rate) or `frozen` (its gradient is switched off);
    one that is neither is a bug in the stage spec, not a silent omission.
    """
    missing = [name for name in g.params if name not in lrs and name not in frozen]
    unknown = [name for name in lrs if name not in g.params]
    if missing or unknown:
        raise ValueError(f"learning rates do not match the parameters: none for {missing}, no parameter for {unknown}")
    for name in frozen:
        if name in g.params:
            g.params[name].requires_grad_(False)
    # Groups sorted by name: a checkpoint's optimiser state is matched to the groups by position, and the order of
    # g.params differs between a set that grew a feature (appended) and the same set read back (sorted).
    groups = [{"params": [g.params[name]], "lr": lrs[name], "name": name} for name in sorted(lrs)]
    return torch.optim.Adam(groups, eps=1e-15, fused=True)  # fused: ~4x faster than the per-tensor loop on CPU


def view_order(seed: int, iteration: int, n: int) -> int:
    """Index of the training view of (0-based) `iteration`: a fresh permutation per epoch, a pure function of
    seed and iteration, so a resumed run sees the same views as an uninterrupted one."""
    epoch, k = divmod(iteration, n)
    return int(np.random.default_rng([seed, epoch]).permutation(n)[k])


def gaussians_to_data(g: Gaussians, provenance: dict[str, Any]) -> ply_format.GaussianData:
    p = {name: t.detach().cpu().numpy() for name, t in g.params.items()}
    return ply_format.GaussianData(
        means=p["means"], sh_dc=p["sh_dc"][:, 0, :], sh_rest=p["sh_rest"], opacity_logits=p["opacity_logits"],
        log_scales=p["log_scales"], quats=p["quats"], features={f: p[f] for f in g.features()}, provenance=provenance,
    )


def data_to_gaussians(data: ply_format.GaussianData) -> Gaussians:
    tensors = {
        "means": data.means, "log_scales": data.log_scales, "quats": data.quats, "opacity_logits": data.opacity_logits,
        "sh_dc": data.sh_dc[:, None, :], "sh_rest": data.sh_rest, **data.features,
    }
    return Gaussians.from_tensors({k: torch.from_numpy(np.ascontiguousarray(v)).float() for k, v in tensors.items()}, data.sh_degree)
