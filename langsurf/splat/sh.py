"""Real spherical harmonics of degree 0-3, in the convention of graphdeco-inria/gaussian-splatting.

A Gaussian's colour seen from direction d (unit vector from the camera centre to the Gaussian's mean) is
`max(0, sum_k SH_k(d) * coeffs[k] + 0.5)`; coefficient 0 is the DC term (`f_dc_*` in a 3DGS PLY), 1..15 are
`f_rest_*` regrouped per coefficient. The C++ kernel (`csrc/rasterize.cpp`, `sh_eval`/`sh_eval_backward`)
mirrors `eval_sh` term by term.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

C0 = 0.28209479177387814
C1 = 0.4886025119029199
C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
C3 = (
    -0.5900435899266435,
    2.890611442640554,
    -0.4570457994644658,
    0.3731763325901154,
    -0.4570457994644658,
    1.445305721320277,
    -0.5900435899266435,
)


def eval_sh(degree: int, coeffs: Tensor, dirs: Tensor) -> Tensor:
    """Raw SH value (without the +0.5 offset) per Gaussian and colour channel.

    degree: 0..3; only the first (degree + 1)^2 coefficients are read.
    coeffs: [N, K, 3] with K >= (degree + 1)^2.
    dirs: [N, 3] unit viewing directions.
    Returns [N, 3].
    """
    c = coeffs
    result = C0 * c[:, 0]
    if degree < 1:
        return result
    x, y, z = (dirs[:, i : i + 1] for i in range(3))
    result = result - C1 * y * c[:, 1] + C1 * z * c[:, 2] - C1 * x * c[:, 3]
    if degree < 2:
        return result
    xx, yy, zz = x * x, y * y, z * z
    xy, yz, xz = x * y, y * z, x * z
    result = (
        result
        + C2[0] * xy * c[:, 4]
        + C2[1] * yz * c[:, 5]
        + C2[2] * (2.0 * zz - xx - yy) * c[:, 6]
        + C2[3] * xz * c[:, 7]
        + C2[4] * (xx - yy) * c[:, 8]
    )
    if degree < 3:
        return result
    return (
        result
        + C3[0] * y * (3.0 * xx - yy) * c[:, 9]
        + C3[1] * xy * z * c[:, 10]
        + C3[2] * y * (4.0 * zz - xx - yy) * c[:, 11]
        + C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy) * c[:, 12]
        + C3[4] * x * (4.0 * zz - xx - yy) * c[:, 13]
        + C3[5] * z * (xx - yy) * c[:, 14]
        + C3[6] * x * (xx - 3.0 * yy) * c[:, 15]
    )


def sh_to_color(degree: int, coeffs: Tensor, means: Tensor, campos: Tensor) -> Tensor:
    """View-dependent RGB: SH evaluated toward each mean from the camera centre, + 0.5, clamped at 0.

    coeffs: [N, K, 3]; means: [N, 3] world; campos: [3] world camera centre. Returns [N, 3].
    """
    d = means - campos
    dirs = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return torch.clamp_min(eval_sh(degree, coeffs, dirs) + 0.5, 0.0)


def rgb_to_sh(rgb: Tensor) -> Tensor:
    """DC coefficient giving colour `rgb` from every direction (inverse of degree-0 `sh_to_color`)."""
    return (rgb - 0.5) / C0


def sh_to_rgb(sh_dc: Tensor | np.ndarray) -> Tensor | np.ndarray:
    """The colour of DC coefficients `sh_dc` (inverse of `rgb_to_sh`; tensors or arrays), unclamped."""
    return sh_dc * C0 + 0.5
