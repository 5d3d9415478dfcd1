"""The contract every rasterizer backend keeps: `RenderCamera` in, `RenderOutput` out, and the input checks.

`rasterize.py` (the dispatcher) checks the inputs here before it calls a backend; the backends (`_torch_impl.py`,
`_cpu.py`, `_gsplat.py`) import their types from here, never from the dispatcher.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from langsurf.errors import LangsurfError
from langsurf.splat.constants import FAR, NEAR


@dataclass(frozen=True)
class RenderCamera:
    """A pinhole view to render.

    viewmat: [4, 4] world-to-camera, OpenCV axes (x right, y down, z forward): x_cam = R @ x_world + t.
    K: [3, 3] intrinsics (fx, fy, cx, cy in pixels).
    """

    viewmat: Tensor  # [4, 4]
    K: Tensor  # [3, 3]
    width: int
    height: int
    near: float = NEAR
    far: float = FAR


@dataclass
class RenderOutput:
    """What `rasterize` returns; every image is alpha-blended and NOT divided by alpha."""

    color: Tensor  # [H, W, 3] RGB, background added with weight (1 - alpha)
    channels: Tensor | None  # [H, W, C] extra channels (no background), None if none were given
    alpha: Tensor  # [H, W] accumulated opacity, 1 - final transmittance
    depth: Tensor  # [H, W] blended camera z
    normal: Tensor  # [H, W, 3] blended camera-space normal (shortest axis, flipped toward the camera)
    plane_distance: Tensor  # [H, W] blended |n · μ_cam|
    # [N, 2] projected means in pixels (meaningful where radii > 0); after backward, .grad = dL/d(means2d), the
    # screen-space gradient for densification. Read it, don't build losses on it: with the cpu and gsplat
    # backends it is a leaf that receives that gradient, so a loss on it would not reach `means`.
    means2d: Tensor
    radii: Tensor  # [N] int32 3-sigma radius in pixels, 0 = culled



def validate(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    colors: Tensor,
    camera: RenderCamera,
    channels: Tensor | None,
    background: Tensor | None,
    sh_degree: int | None,
) -> None:
    """Shapes, dtypes, devices and the camera; the Gaussians' values are `value_problems`' business."""
    n = means.shape[0] if means.dim() == 2 else -1
    expected = {"means": (means, (n, 3)), "quats": (quats, (n, 4)), "scales": (scales, (n, 3)), "opacities": (opacities, (n,))}
    if sh_degree is None:
        expected["colors"] = (colors, (n, 3))
    else:
        expected["colors"] = (colors, None)
        if sh_degree not in (0, 1, 2, 3):
            raise LangsurfError(f"sh_degree must be 0, 1, 2 or 3 (or None for RGB colours), got {sh_degree}")
        k = (sh_degree + 1) ** 2
        if colors.dim() != 3 or colors.shape[0] != n or colors.shape[1] < k or colors.shape[2] != 3:
            raise LangsurfError(
                f"colors must be SH coefficients [N, K>={k}, 3] for sh_degree {sh_degree}, got {list(colors.shape)}"
            )
    if channels is not None:
        if channels.dim() != 2:
            raise LangsurfError(f"channels must be [N, C], got {list(channels.shape)}")
        expected["channels"] = (channels, (n, channels.shape[1]))
    if background is not None:
        expected["background"] = (background, (3,))
    if n < 0:
        raise LangsurfError(f"means must be [N, 3], got {list(means.shape)}")
    for name, (t, shape) in expected.items():
        if shape is not None and tuple(t.shape) != shape:
            raise LangsurfError(f"{name} must have shape {list(shape)} (N={n} Gaussians), got {list(t.shape)}")
        if not t.is_floating_point():
            raise LangsurfError(f"{name} must be a floating-point tensor, got {t.dtype}")
        if t.dtype != means.dtype or t.device != means.device:
            raise LangsurfError(f"{name} is {t.dtype} on {t.device}, but means is {means.dtype} on {means.device}")
    viewmat, K = camera.viewmat, camera.K
    if tuple(viewmat.shape) != (4, 4) or tuple(K.shape) != (3, 3):
        raise LangsurfError(f"camera.viewmat must be [4, 4] and camera.K [3, 3], got {list(viewmat.shape)}, {list(K.shape)}")
    k = K.tolist()  # 25 numbers: checked in Python, cheaper than a torch op each
    if not all(math.isfinite(v) for row in viewmat.tolist() + k for v in row):
        raise LangsurfError("camera.viewmat or camera.K contains NaN or infinite values")
    if not (k[0][0] > 0 and k[1][1] > 0):
        raise LangsurfError(f"camera focal lengths must be positive, got fx={k[0][0]}, fy={k[1][1]}")
    if int(camera.width) <= 0 or int(camera.height) <= 0:
        raise LangsurfError(f"camera image size must be positive, got {camera.width}x{camera.height}")
    if not (0 < camera.near < camera.far) or math.isnan(camera.far):
        raise LangsurfError(f"camera clipping planes need 0 < near < far, got near={camera.near}, far={camera.far}")


# Problems with the input values, as the bits the cpu kernel returns (csrc/rasterize.cpp, ValueProblem); the
# first one set is reported.
_INPUTS = ("means", "quats", "scales", "opacities", "colors", "channels", "background")
_VALUE_ERRORS = [
    *(f"{name} contains NaN or infinite values: check the optimisation (learning rate)" for name in _INPUTS),
    "scales must be activated (>= 0): pass exp(log_scales)",
    "opacities must be activated (in [0, 1]): pass sigmoid(logits)",
    "quats contains a zero quaternion: rotations need a non-zero wxyz quaternion",
]


def value_problems(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    colors: Tensor,
    channels: Tensor | None,
    background: Tensor,
) -> int:
    """The problem bits of `_VALUE_ERRORS` for these inputs, from one reduction each and a single device sync."""
    tensors = [means, quats, scales, opacities, colors, channels if channels is not None else means[:0], background]
    with torch.no_grad():
        stats = [(t * 0).sum() for t in tensors]  # 0 unless t holds a NaN or inf (a plain sum can overflow)
        if means.shape[0] > 0:
            stats += [scales.min(), *torch.aminmax(opacities), (quats * quats).matmul(quats.new_ones(4)).min()]
        values = torch.stack([v.to(torch.float64) for v in stats]).tolist()
    bits = sum(1 << k for k, total in enumerate(values[: len(tensors)]) if not math.isfinite(total))
    if means.shape[0] > 0:
        smin, omin, omax, qmin = values[len(tensors) :]
        k = len(_INPUTS)  # the bits after the non-finite ones, in _VALUE_ERRORS' order
        bits |= (smin < 0) << k | (omin < 0 or omax > 1) << (k + 1) | (qmin == 0) << (k + 2)
    return bits


def check_values(bits: int) -> None:
    """Raise LangsurfError for the first problem set in `bits` (from `value_problems` or the cpu kernel)."""
    for k, message in enumerate(_VALUE_ERRORS):
        if bits >> k & 1:
            raise LangsurfError(message)
