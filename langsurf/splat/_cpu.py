"""The compiled CPU backend: `csrc/rasterize.cpp` (built by `kernels.py`) behind an autograd Function."""

from __future__ import annotations

import torch
from torch import Tensor

from langsurf.splat.contract import RenderCamera, RenderOutput, check_values
from langsurf.splat.kernels import extension


class _Rasterize(torch.autograd.Function):
    """Forward and backward both in C++; the anchor input receives the projected means (written by the kernel) and,
    in backward, dL/d(means2d).

    Images come out planar (color [3, H, W], channels [C, H, W], normal [3, H, W]); `rasterize` permutes them to
    [H, W, C] views, so a loss that works channel-first (SSIM) reads them without a copy.
    """

    @staticmethod
    def forward(ctx, means, quats, scales, opacities, colors, channels, anchor, background, camera, sh_degree):
        ext = extension("rasterize.cpp")
        args = (camera.viewmat, camera.K, int(camera.width), int(camera.height), float(camera.near), float(camera.far))
        problems, out = ext.forward(
            means, quats, scales, opacities, colors, channels, background, *args, sh_degree, anchor.detach()
        )  # the projected means are written into the anchor
        check_values(problems)
        color, chan, alpha, depth, normal, plane, _means2d, radii, *state = out  # state: what the backward reads
        ctx.save_for_backward(means, quats, scales, opacities, colors, channels, background, *state)
        ctx.args = args
        ctx.sh_degree = sh_degree
        ctx.mark_non_differentiable(radii)
        ctx.set_materialize_grads(False)
        return color, chan, alpha, depth, normal, plane, radii

    @staticmethod
    def backward(ctx, g_color, g_chan, g_alpha, g_depth, g_normal, g_plane, _g_radii):
        means, quats, scales, opacities, colors, channels, background, *state = ctx.saved_tensors
        grads = [g_color, g_chan, g_alpha, g_depth, g_normal, g_plane]  # any strides: the kernel reads them
        dmeans, dquats, dscales, dopac, dcolors, dchan, dmeans2d = extension("rasterize.cpp").backward(
            means, quats, scales, opacities, colors, channels, background, *ctx.args, ctx.sh_degree, *state, grads
        )
        return dmeans, dquats, dscales, dopac, dcolors, dchan, dmeans2d, None, None, None


def rasterize(
    means: Tensor,  # [N, 3]
    quats: Tensor,  # [N, 4]
    scales: Tensor,  # [N, 3]
    opacities: Tensor,  # [N]
    colors: Tensor,  # [N, 3] or [N, K, 3]
    camera: RenderCamera,
    channels: Tensor | None,  # [N, C]
    background: Tensor,  # [3]
    sh_degree: int | None,
) -> RenderOutput:
    """Same inputs and outputs as `rasterize.rasterize` (validated there), computed by the C++ kernel."""
    n = means.shape[0]
    given_channels = channels is not None
    if channels is None:
        channels = means.new_zeros(n, 0)
    tensors = [t.contiguous() for t in (means, quats, scales, opacities, colors, channels)]
    needs_grad = torch.is_grad_enabled() and any(t.requires_grad for t in tensors)
    # A leaf that receives dL/d(means2d) in backward; the kernel writes the projected means into it.
    anchor = means.new_empty(n, 2).requires_grad_(needs_grad)
    color, chan, alpha, depth, normal, plane, radii = _Rasterize.apply(
        *tensors, anchor, background.detach().contiguous(), camera, -1 if sh_degree is None else sh_degree
    )
    return RenderOutput(
        color=color.permute(1, 2, 0),
        channels=chan.permute(1, 2, 0) if given_channels else None,
        alpha=alpha,
        depth=depth,
        normal=normal.permute(1, 2, 0),
        plane_distance=plane,
        means2d=anchor,
        radii=radii,
    )
