"""Adaptive density control of 3DGS as a strategy object (the shape of gsplat's `DefaultStrategy`).

The trainer owns the parameters (`nn.ParameterDict`) and one Adam optimiser whose param groups are named
after the parameters (`group["name"]`). Per iteration it calls `step_pre_backward` before `loss.backward()`
(so the screen-space means keep their gradient) and `step_post_backward` after the optimiser step.
Every change of the parameter set (clone, split, prune, opacity reset) goes through `update_parameters`,
which rewrites a parameter and its Adam moments together, so they never disagree in length.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn

from langsurf.splat.gaussians import quat_to_rotmat

if TYPE_CHECKING:
    from langsurf.splat.contract import RenderOutput


@dataclass
class DensifyStrategy:
    """3DGS densification; sizes are relative to the scene extent (world radius of the cameras)."""

    prune_opacity: float = 0.005  # prune Gaussians whose opacity falls below this
    grow_grad2d: float = 0.0002  # clone/split when the mean screen-space gradient (NDC units) exceeds this
    grow_scale3d: float = 0.01  # clone if max scale <= this x extent, else split
    prune_scale3d: float = 0.1  # after the first opacity reset, prune Gaussians larger than this x extent
    prune_scale2d: float = 0.15  # ... and those whose screen radius exceeds this fraction of the image
    start_iter: int = 500  # first densification step
    stop_iter: int = 15_000  # no densification from here on
    every: int = 100  # densify every this many iterations
    reset_every: int = 3000  # reset opacities every this many iterations (0: never)
    max_gaussians: int = 1_000_000  # never grow past this many Gaussians
    split_factor: float = 1.6  # a split Gaussian's children are this much smaller

    def initialize_state(self) -> dict[str, Any]:
        """Running statistics; saved in checkpoints so that a resumed run densifies identically."""
        return {"grad2d": None, "count": None, "max_radius": None}

    def step_pre_backward(self, info: RenderOutput) -> None:
        info.means2d.retain_grad()

    def step_post_backward(
        self,
        params: nn.ParameterDict,
        optimizer: torch.optim.Optimizer,
        state: dict[str, Any],
        step: int,
        info: RenderOutput,
        width: int,
        height: int,
        extent: float,
    ) -> dict[str, int]:
        """Accumulate the gradient statistics, then densify / prune / reset when the schedule says so.

        `step` is the 1-based number of the iteration just done. Returns counts of what changed.
        """
        changes = {"cloned": 0, "split": 0, "pruned": 0}
        if step >= self.stop_iter:
            return changes
        self._accumulate(state, info, width, height, len(params["means"]))
        if step > self.start_iter and step % self.every == 0:
            changes.update(self._grow(params, optimizer, state, extent))
            changes["pruned"] = self._prune(params, optimizer, state, step, extent, max(width, height))
            n = len(params["means"])
            state.update(grad2d=torch.zeros(n), count=torch.zeros(n), max_radius=torch.zeros(n))
        if self.reset_every and step % self.reset_every == 0:
            self._reset_opacity(params, optimizer)
        return changes

    def _accumulate(self, state: dict[str, Any], info: RenderOutput, width: int, height: int, n: int) -> None:
        if state["grad2d"] is None or len(state["grad2d"]) != n:
            state.update(grad2d=torch.zeros(n), count=torch.zeros(n), max_radius=torch.zeros(n))
        grad = info.means2d.grad
        if grad is None:
            return
        # Pixel gradients -> NDC gradients, the units of 3DGS's threshold.
        g = grad.detach() * torch.tensor([width / 2.0, height / 2.0])
        visible = info.radii > 0
        state["grad2d"][visible] += g[visible].norm(dim=-1)
        state["count"][visible] += 1
        state["max_radius"][visible] = torch.maximum(state["max_radius"][visible], info.radii[visible].float())

    def _grow(self, params: nn.ParameterDict, optimizer: torch.optim.Optimizer, state: dict[str, Any], extent: float) -> dict[str, int]:
        n = len(params["means"])
        mean_grad = state["grad2d"] / state["count"].clamp_min(1)
        candidates = mean_grad > self.grow_grad2d
        budget = max(self.max_gaussians - n, 0)
        if int(candidates.sum()) > budget:
            # Keep the candidates with the largest gradients.
            order = torch.argsort(torch.where(candidates, mean_grad, torch.full_like(mean_grad, -1.0)), descending=True)
            candidates = torch.zeros_like(candidates)
            candidates[order[:budget]] = True
        small = torch.exp(params["log_scales"]).max(dim=-1).values <= self.grow_scale3d * extent
        clone_mask = candidates & small
        split_mask = candidates & ~small
        n_clone, n_split = int(clone_mask.sum()), int(split_mask.sum())
        radius = state["max_radius"]  # kept aligned with the Gaussians; newborns have none yet
        if n_clone:
            duplicate(params, optimizer, clone_mask)
            split_mask = torch.cat([split_mask, torch.zeros(n_clone, dtype=torch.bool)])
            radius = torch.cat([radius, torch.zeros(n_clone)])
        if n_split:
            split(params, optimizer, split_mask, self.split_factor)
            radius = torch.cat([radius[~split_mask], torch.zeros(2 * n_split)])
        state["max_radius"] = radius
        return {"cloned": n_clone, "split": n_split}

    def _prune(self, params: nn.ParameterDict, optimizer: torch.optim.Optimizer, state: dict[str, Any], step: int, extent: float, image_size: int) -> int:
        prune = torch.sigmoid(params["opacity_logits"]).detach() < self.prune_opacity
        if self.reset_every and step > self.reset_every:
            prune |= torch.exp(params["log_scales"]).detach().max(dim=-1).values > self.prune_scale3d * extent
            prune |= state["max_radius"] > self.prune_scale2d * image_size
        if bool(prune.all()):  # never empty the scene
            prune[torch.argmax(params["opacity_logits"])] = False
        count = int(prune.sum())
        if count:
            remove(params, optimizer, prune)
        return count

    def _reset_opacity(self, params: nn.ParameterDict, optimizer: torch.optim.Optimizer) -> None:
        ceiling = _logit(2 * self.prune_opacity)

        def reset(name: str, p: Tensor) -> Tensor:
            return p.clamp_max(ceiling)

        update_parameters(params, optimizer, reset, lambda name, key, v: torch.zeros_like(v), names=["opacity_logits"])


def _logit(p: float) -> float:
    return math.log(p / (1 - p))


def update_parameters(
    params: nn.ParameterDict,
    optimizer: torch.optim.Optimizer,
    param_fn: Callable[[str, Tensor], Tensor],
    state_fn: Callable[[str, str, Tensor], Tensor],
    names: list[str] | None = None,
) -> None:
    """Replace each parameter p (of `names`, default all) by param_fn(name, p) and each of its optimiser
    state tensors v (Adam's exp_avg, exp_avg_sq; not the scalar step) by state_fn(name, key, v).

    The one place that changes the parameter set: params, optimiser param groups and state stay aligned.
    A parameter that the optimiser does not train (no param group: a frozen one) is carried along all the same,
    so every per-Gaussian tensor keeps the length of the others.
    """
    groups = {group["name"]: group for group in optimizer.param_groups}
    for name in names if names is not None else list(params.keys()):
        old = params[name]
        new = nn.Parameter(param_fn(name, old.detach()), requires_grad=old.requires_grad)
        params[name] = new
        if name not in groups:
            continue
        old_state = optimizer.state.pop(old, {})
        new_state = {k: (state_fn(name, k, v) if k != "step" and isinstance(v, Tensor) and v.dim() > 0 else v) for k, v in old_state.items()}
        groups[name]["params"] = [new]
        if new_state:
            optimizer.state[new] = new_state


def duplicate(params: nn.ParameterDict, optimizer: torch.optim.Optimizer, mask: Tensor) -> None:
    """Append a copy of the Gaussians selected by `mask` [N] bool; new Adam moments are zero."""
    idx = torch.nonzero(mask).squeeze(1)
    update_parameters(
        params,
        optimizer,
        lambda name, p: torch.cat([p, p[idx]]),
        lambda name, key, v: torch.cat([v, torch.zeros_like(v[idx])]),
    )


def split(params: nn.ParameterDict, optimizer: torch.optim.Optimizer, mask: Tensor, factor: float = 1.6) -> None:
    """Replace each Gaussian selected by `mask` [N] by two, sampled from it, `factor` times smaller.

    The children are appended at the end (the parents removed), with zero Adam moments.
    """
    idx = torch.nonzero(mask).squeeze(1)
    keep = ~mask
    scales = torch.exp(params["log_scales"].detach()[idx])  # [S, 3]
    rot = quat_to_rotmat(params["quats"].detach()[idx])  # [S, 3, 3]
    offsets = torch.einsum("sij,ksj->ksi", rot, torch.randn(2, len(idx), 3) * scales)  # [2, S, 3]

    def new_param(name: str, p: Tensor) -> Tensor:
        if name == "means":
            children = (p[idx][None] + offsets).reshape(-1, 3)
        elif name == "log_scales":
            children = (p[idx] - math.log(factor)).repeat(2, 1)
        else:
            children = p[idx].repeat(2, *([1] * (p.dim() - 1)))
        return torch.cat([p[keep], children])

    update_parameters(
        params,
        optimizer,
        new_param,
        lambda name, key, v: torch.cat([v[keep], torch.zeros_like(v[idx]).repeat(2, *([1] * (v.dim() - 1)))]),
    )


def remove(params: nn.ParameterDict, optimizer: torch.optim.Optimizer, mask: Tensor) -> None:
    """Delete the Gaussians selected by `mask` [N] bool."""
    keep = ~mask
    update_parameters(params, optimizer, lambda name, p: p[keep], lambda name, key, v: v[keep])
