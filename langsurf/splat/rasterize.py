"""One entry point for rendering Gaussians: `rasterize(...)`, with three backends behind it.

Backends (chosen by `backend=`):
- "torch": `_torch_impl.py`, the readable pure-PyTorch reference; exact, slow, autograd for gradients.
- "cpu": `_cpu.py` + `csrc/rasterize.cpp`, a multi-threaded C++ kernel with a hand-written backward, JIT-built
  on first use.
- "gsplat": `_gsplat.py`, gsplat's CUDA rasterizer (only when CUDA is available).
- "auto": gsplat for CUDA tensors, else cpu, else torch (if no C++ compiler is found).

Semantics shared by "torch" and "cpu" (they match to float32 rounding):
- Projection as in 3DGS/gsplat: camera-space covariance R Σ Rᵀ, EWA Jacobian with the x/y clamp at 1.3 x the
  field of view, 0.3 px² low-pass dilation; a Gaussian is culled (radius 0) when its camera z is outside
  (near, far), its 2D covariance is degenerate, or its 3-sigma square misses the image.
- Pixel (row i, column j) has its centre at (j + 0.5, i + 0.5) in the pixel coordinates of K.
- At a pixel, a Gaussian's alpha is min(0.99, opacity * exp(-½ dᵀ Σ₂ᴰ⁻¹ d)); it contributes where alpha >= 1/255.
  Gaussians are composited front to back in order of camera z (ties by index); compositing stops before the
  Gaussian that would bring the transmittance T below 1e-4.
- Per-Gaussian blended quantities: colour (SH + 0.5 clamped at 0, or RGB as given), extra channels, camera z,
  camera-space normal of the shortest scale axis flipped toward the camera, and plane distance |n · μ_cam|.
  Nothing is divided by alpha; the background is added to colour only, weighted by the final T.
The numbers above (and the 16x16 tiles) are defined once in `constants.py`; the types and input checks every
backend shares are in `contract.py` (re-exported here: `from langsurf.splat.rasterize import RenderCamera`).
"""

from __future__ import annotations

import torch
from torch import Tensor

from langsurf.errors import LangsurfError
from langsurf.splat import kernels
from langsurf.splat.contract import RenderCamera, RenderOutput, check_values, validate, value_problems

BACKENDS = ("auto", "cpu", "torch", "gsplat")


def rasterize(
    means: Tensor,  # [N, 3] world
    quats: Tensor,  # [N, 4] wxyz, normalised inside
    scales: Tensor,  # [N, 3] activated (>= 0)
    opacities: Tensor,  # [N] activated, in [0, 1]
    colors: Tensor,  # [N, 3] RGB, or [N, K, 3] SH coefficients with K >= (sh_degree + 1)^2
    camera: RenderCamera,
    channels: Tensor | None = None,  # [N, C]
    background: Tensor | None = None,  # [3], default black
    sh_degree: int | None = None,  # None: `colors` are RGB; 0..3: `colors` are SH coefficients
    backend: str = "auto",
) -> RenderOutput:
    """Render Gaussians into one view. All outputs are differentiable w.r.t. every Gaussian input.

    Raises LangsurfError on bad input: wrong shapes or dtypes, NaN/inf parameters, negative scales, opacities
    outside [0, 1], a zero quaternion, non-positive focal length or image size, an unknown backend.
    An empty Gaussian set renders the background.
    """
    validate(means, quats, scales, opacities, colors, camera, channels, background, sh_degree)
    if background is None:
        background = means.new_zeros(3)
    name = _choose_backend(backend, means.device)
    if name != "cpu" or means.shape[0] == 0:  # the cpu kernel checks the values in its projection pass
        check_values(value_problems(means, quats, scales, opacities, colors, channels, background))
    if means.shape[0] == 0:
        return _empty(means, quats, scales, opacities, colors, camera, channels, background)
    if name == "torch":
        from langsurf.splat import _torch_impl

        return _torch_impl.rasterize(means, quats, scales, opacities, colors, camera, channels, background, sh_degree)
    if name == "cpu":
        from langsurf.splat import _cpu

        return _cpu.rasterize(means, quats, scales, opacities, colors, camera, channels, background, sh_degree)
    from langsurf.splat import _gsplat

    return _gsplat.rasterize(means, quats, scales, opacities, colors, camera, channels, background, sh_degree)


def _choose_backend(backend: str, device: torch.device) -> str:
    if backend not in BACKENDS:
        raise LangsurfError(f"unknown rasterizer backend {backend!r}: use one of {', '.join(BACKENDS)}")
    if backend == "gsplat":
        if not (torch.cuda.is_available() and device.type == "cuda"):
            raise LangsurfError("--backend gsplat needs CUDA tensors on a machine with CUDA: use --backend cpu")
        from langsurf.splat import _gsplat

        if not _gsplat.available():
            raise LangsurfError("--backend gsplat needs the gsplat package: pip install gsplat, or use --backend auto")
        return "gsplat"
    if backend == "cpu" and device.type != "cpu":
        raise LangsurfError(f"--backend cpu renders CPU tensors, these are on {device}: use --backend auto")
    if backend != "auto":
        return backend
    if device.type == "cuda":
        from langsurf.splat import _gsplat

        return "gsplat" if _gsplat.available() else "torch"
    return "cpu" if device.type == "cpu" and kernels.available("rasterize.cpp") else "torch"


def _empty(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    colors: Tensor,
    camera: RenderCamera,
    channels: Tensor | None,
    background: Tensor,
) -> RenderOutput:
    """No Gaussians: the background, zero alpha/depth/normal; still connected to the (empty) inputs' graph."""
    h, w = int(camera.height), int(camera.width)
    inputs = [means, quats, scales, opacities, colors] + ([channels] if channels is not None else [])
    zero = sum(t.sum() for t in inputs) * 0.0
    img = means.new_zeros(h, w)
    return RenderOutput(
        color=background.expand(h, w, 3) + zero,
        channels=None if channels is None else means.new_zeros(h, w, channels.shape[1]) + zero,
        alpha=img + zero,
        depth=img + zero,
        normal=means.new_zeros(h, w, 3) + zero,
        plane_distance=img + zero,
        means2d=means.new_zeros(0, 2, requires_grad=means.requires_grad),
        radii=torch.zeros(0, dtype=torch.int32, device=means.device),
    )
