"""Pure-PyTorch reference rasterizer: same inputs and outputs as `rasterize.rasterize`, gradients by autograd.

Readable and exact (no top-K cut): every Gaussian that reaches a pixel with alpha >= 1/255 is composited there.
It mirrors the C++ kernel `csrc/rasterize.cpp` (`project_forward`, `render_tile_forward`) and is what the tests
check the other backends against. It works tile by tile (16x16 pixels), each tile densely over the Gaussians
whose alpha >= 1/255 ellipse can touch it, so memory is O(Gaussian-tile pairs x 256) while autograd holds it:
fine for tests and for timing, too slow for training.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from langsurf.splat.constants import ALPHA_MAX, ALPHA_MIN, CLIP_MARGIN, EPS2D, T_MIN, TILE
from langsurf.splat.contract import RenderCamera, RenderOutput
from langsurf.splat.gaussians import quat_to_rotmat
from langsurf.splat.sh import sh_to_color


@dataclass
class Projected:
    """Per-Gaussian screen-space quantities; rows of culled Gaussians are finite but unused."""

    means2d: Tensor  # [N, 2] pixels
    conics: Tensor  # [N, 3] inverse 2D covariance (a, b, c) of [[a, b], [b, c]]
    depths: Tensor  # [N] camera z
    radii: Tensor  # [N] int32, 0 = culled
    extents: Tensor  # [N, 2] half-size in px of the box holding alpha >= 1/255 (no grad)
    normals: Tensor  # [N, 3] camera space, facing the camera
    plane_distances: Tensor  # [N]


def project(
    means: Tensor,  # [N, 3]
    quats: Tensor,  # [N, 4]
    scales: Tensor,  # [N, 3]
    opacities: Tensor,  # [N]
    camera: RenderCamera,
) -> Projected:
    """EWA projection as in 3DGS / gsplat's `fully_fused_projection` (pinhole), plus per-Gaussian geometry."""
    R, t = camera.viewmat[:3, :3], camera.viewmat[:3, 3]
    fx, fy, cx, cy = camera.K[0, 0], camera.K[1, 1], camera.K[0, 2], camera.K[1, 2]
    width, height = float(camera.width), float(camera.height)
    means_c = means @ R.T + t
    x, y, z = means_c.unbind(-1)
    valid = (z > camera.near) & (z < camera.far)
    z = torch.where(valid, z, torch.ones_like(z))  # keeps culled rows finite so their zero gradients stay zero

    rot = quat_to_rotmat(quats)
    M = R @ rot * scales[:, None, :]  # camera-space R S
    cov_c = M @ M.transpose(1, 2)
    lim_x_pos = (width - cx) / fx + CLIP_MARGIN * (0.5 * width / fx)
    lim_x_neg = cx / fx + CLIP_MARGIN * (0.5 * width / fx)
    lim_y_pos = (height - cy) / fy + CLIP_MARGIN * (0.5 * height / fy)
    lim_y_neg = cy / fy + CLIP_MARGIN * (0.5 * height / fy)
    tx = z * torch.clamp(x / z, min=-lim_x_neg, max=lim_x_pos)
    ty = z * torch.clamp(y / z, min=-lim_y_neg, max=lim_y_pos)
    zeros = torch.zeros_like(z)
    J = torch.stack([fx / z, zeros, -fx * tx / (z * z), zeros, fy / z, -fy * ty / (z * z)], -1).reshape(-1, 2, 3)
    cov2d = J @ cov_c @ J.transpose(1, 2)
    a = cov2d[:, 0, 0] + EPS2D
    b = cov2d[:, 0, 1]
    c = cov2d[:, 1, 1] + EPS2D
    det = a * c - b * b
    valid = valid & (det > 0)
    det = torch.where(valid, det, torch.ones_like(det))
    conics = torch.stack([c / det, -b / det, a / det], -1)
    means2d = torch.stack([fx * x / z + cx, fy * y / z + cy], -1)

    with torch.no_grad():
        mid = 0.5 * (a + c)
        lam = mid + torch.sqrt(torch.clamp_min(mid * mid - det, 0.1))
        radius = torch.ceil(3.0 * torch.sqrt(lam))
        u, v = means2d.unbind(-1)
        on_image = (u + radius > 0) & (u - radius < width) & (v + radius > 0) & (v - radius < height)
        radii = torch.where(valid & on_image, radius, torch.zeros_like(radius)).to(torch.int32)
        # alpha >= 1/255 <=> dᵀ conic d <= 2 ln(255 opacity): an ellipse whose box has half-sizes sqrt(k a), sqrt(k c)
        k = 2.0 * torch.log(torch.clamp_min(opacities * 255.0, 1.0))
        extents = torch.stack([torch.sqrt(k * a), torch.sqrt(k * c)], -1)

    n, plane = surface_normals(means_c, rot, scales, R)
    return Projected(means2d, conics, means_c[:, 2], radii, extents, n, plane)


def surface_normals(
    means_c: Tensor,  # [N, 3] camera space
    rot: Tensor,  # [N, 3, 3] world rotations of the Gaussians
    scales: Tensor,  # [N, 3]
    R: Tensor,  # [3, 3] world-to-camera rotation
) -> tuple[Tensor, Tensor]:
    """PGSR geometry: camera-space normal of the shortest axis facing the camera [N, 3], and |n · μ_cam| [N]."""
    shortest = scales.argmin(dim=-1)
    axis = torch.gather(rot, 2, shortest[:, None, None].expand(-1, 3, 1))[:, :, 0]
    n = axis @ R.T
    flip = torch.where((n * means_c).sum(-1) > 0, -1.0, 1.0).to(n.dtype)
    n = n * flip[:, None]
    return n, (n * means_c).sum(-1).abs()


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
    """Reference of `rasterize.rasterize` (inputs already validated)."""
    p = project(means, quats, scales, opacities, camera)
    if p.means2d.requires_grad:
        p.means2d.retain_grad()
    if sh_degree is None:
        rgb = colors
    else:
        campos = -camera.viewmat[:3, :3].T @ camera.viewmat[:3, 3]
        rgb = sh_to_color(sh_degree, colors, means, campos)
    n_ch = 0 if channels is None else channels.shape[1]
    parts = [rgb] + ([channels] if channels is not None else [])
    feats = torch.cat(parts + [p.depths[:, None], p.normals, p.plane_distances[:, None]], -1)  # [N, F]

    # Front-to-back order: camera z, ties by index (a stable sort).
    live = torch.nonzero((p.radii > 0) & (opacities >= ALPHA_MIN))[:, 0]
    live = live[torch.sort(p.depths[live].detach(), stable=True).indices]
    with torch.no_grad():
        lo = p.means2d[live].detach() - p.extents[live] - 1.0  # 1 px margin: the box only has to be conservative
        hi = p.means2d[live].detach() + p.extents[live] + 1.0

    w, h = int(camera.width), int(camera.height)
    rows = []
    for y0 in range(0, h, TILE):
        y1 = min(y0 + TILE, h)
        row = []
        for x0 in range(0, w, TILE):
            x1 = min(x0 + TILE, w)
            hit = (lo[:, 0] <= x1) & (hi[:, 0] >= x0) & (lo[:, 1] <= y1) & (hi[:, 1] >= y0)
            ids = live[hit]
            ys, xs = torch.meshgrid(
                torch.arange(y0, y1, dtype=means.dtype) + 0.5, torch.arange(x0, x1, dtype=means.dtype) + 0.5, indexing="ij"
            )
            pix = torch.stack([xs.reshape(-1), ys.reshape(-1)], -1).to(means.device)
            acc, T = _composite(pix, p.means2d[ids], p.conics[ids], opacities[ids], feats[ids])
            row.append(torch.cat([acc, T[:, None]], -1).reshape(y1 - y0, x1 - x0, -1))
        rows.append(torch.cat(row, 1))
    img = torch.cat(rows, 0)  # [H, W, F + 1]

    T = img[..., -1]
    return RenderOutput(
        color=img[..., :3] + T[..., None] * background,
        channels=img[..., 3 : 3 + n_ch] if channels is not None else None,
        alpha=1.0 - T,
        depth=img[..., 3 + n_ch],
        normal=img[..., 4 + n_ch : 7 + n_ch],
        plane_distance=img[..., 7 + n_ch],
        means2d=p.means2d,
        radii=p.radii,
    )


def _composite(
    pix: Tensor,  # [P, 2] pixel centres
    means2d: Tensor,  # [G, 2] depth-sorted
    conics: Tensor,  # [G, 3]
    opacities: Tensor,  # [G]
    feats: Tensor,  # [G, F]
) -> tuple[Tensor, Tensor]:
    """Front-to-back alpha compositing of G sorted Gaussians at P pixels: ([P, F] blended, [P] final T)."""
    d = pix[:, None, :] - means2d[None]  # [P, G, 2]
    dx, dy = d[..., 0], d[..., 1]
    power = -0.5 * (conics[:, 0] * dx * dx + conics[:, 2] * dy * dy) - conics[:, 1] * dx * dy
    alpha = torch.clamp_max(opacities * torch.exp(power), ALPHA_MAX)
    alpha = torch.where((power <= 0) & (alpha >= ALPHA_MIN), alpha, torch.zeros_like(alpha))
    # Stop before the Gaussian that would bring T below T_MIN (T only falls, so this keeps a prefix).
    with torch.no_grad():
        keep = torch.cumprod(1.0 - alpha, dim=1) >= T_MIN
    alpha = torch.where(keep, alpha, torch.zeros_like(alpha))
    T_after = torch.cumprod(1.0 - alpha, dim=1)
    T_before = torch.cat([torch.ones_like(T_after[:, :1]), T_after[:, :-1]], 1)
    weights = alpha * T_before  # [P, G]
    T_final = T_after[:, -1] if T_after.shape[1] > 0 else torch.ones_like(pix[:, 0])
    return weights @ feats, T_final

