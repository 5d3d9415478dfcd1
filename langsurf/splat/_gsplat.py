"""gsplat backend (CUDA only): the same outputs as `rasterize.rasterize`, from `gsplat.rasterization` (gsplat 1.5).

gsplat is imported only when CUDA is available: on a CPU machine that has nvcc, importing its CUDA path tries to
compile and fails. Mapping onto gsplat:
- Colour (SH evaluated here, 3DGS convention), the extra channels, camera z, normal and plane distance are one
  per-Gaussian feature vector [N, 3 + C + 5] rendered in one pass (`sh_degree=None`, `render_mode="RGB"`);
  gsplat's "D" mode is the same accumulated z, so depth needs no mode of its own.
- The background is gsplat's `backgrounds` on the colour channels, zero on the others.
- `means2d`: a leaf that receives gsplat's projected means' gradient through a hook, so `out.means2d.grad`
  is dL/d(means2d) as with the other backends.
Differences from the reference (gsplat's own semantics): support over whole 16x16 tiles touched by the 3-sigma
box rather than the exact alpha >= 1/255 set, alpha clamped at 0.999 rather than 0.99, compositing stops at
T <= 1e-4 rather than < 1e-4; images agree closely, not exactly.
"""

from __future__ import annotations

import importlib.util

import torch
from torch import Tensor

from langsurf.splat import _torch_impl
from langsurf.splat.constants import EPS2D, TILE
from langsurf.splat.contract import RenderCamera, RenderOutput
from langsurf.splat.gaussians import quat_to_rotmat
from langsurf.splat.sh import sh_to_color


def available() -> bool:
    """True when CUDA is available and gsplat is installed (gsplat itself is imported only on first use)."""
    return torch.cuda.is_available() and importlib.util.find_spec("gsplat") is not None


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
    """Same inputs and outputs as `rasterize.rasterize` (validated there), rendered by gsplat on CUDA."""
    import gsplat

    viewmat = camera.viewmat.to(means)
    K = camera.K.to(means)
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    if sh_degree is None:
        rgb = colors
    else:
        rgb = sh_to_color(sh_degree, colors, means, -R.T @ t)
    means_c = means @ R.T + t
    normals, plane = _torch_impl.surface_normals(means_c, quat_to_rotmat(quats), scales, R)
    n_ch = 0 if channels is None else channels.shape[1]
    parts = [rgb] + ([channels] if channels is not None else []) + [means_c[:, 2:3], normals, plane[:, None]]
    feats = torch.cat(parts, -1)  # [N, F]
    bg = torch.zeros(1, feats.shape[1], dtype=feats.dtype, device=feats.device)
    bg[0, :3] = background
    img, alphas, meta = gsplat.rasterization(
        means, quats, scales, opacities, feats, viewmat[None], K[None], int(camera.width), int(camera.height),
        near_plane=float(camera.near), far_plane=float(camera.far), eps2d=EPS2D, sh_degree=None, packed=False,
        tile_size=TILE, backgrounds=bg, render_mode="RGB", rasterize_mode="classic",
    )  # fmt: skip
    img = img[0]  # [H, W, F]
    projected = meta["means2d"]  # [1, N, 2]
    means2d = projected.detach()[0].clone().requires_grad_(projected.requires_grad)
    if projected.requires_grad:

        def to_leaf(grad: Tensor) -> None:
            g = grad[0].detach()
            means2d.grad = g.clone() if means2d.grad is None else means2d.grad + g

        projected.register_hook(to_leaf)
    radii = meta["radii"][0]
    if radii.dim() == 2:  # gsplat >= 1.5 returns per-axis radii [N, 2]
        radii = radii.max(dim=-1).values
    return RenderOutput(
        color=img[..., :3],
        channels=img[..., 3 : 3 + n_ch] if channels is not None else None,
        alpha=alphas[0, ..., 0],
        depth=img[..., 3 + n_ch],
        normal=img[..., 4 + n_ch : 7 + n_ch],
        plane_distance=img[..., 7 + n_ch],
        means2d=means2d,
        radii=radii.to(torch.int32),
    )
