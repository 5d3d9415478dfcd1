"""PGSR's geometry regularisation (L_geo of LangSurf's step 2), as pure functions of rendered images and cameras.

Conventions: cameras are world-to-camera `viewmat` [4, 4] (OpenCV axes, x_cam = R x_world + t) and intrinsics
K [3, 3]; pixel (i, j) has its centre at u = j + 0.5, v = i + 0.5 (as the rasterizer). Rendered normals point
toward the camera and the plane distance is d = |n · x_cam|, both alpha-blended (their ratio is not).

- Unbiased depth (PGSR): D(u) = d / -(N · K⁻¹[u, v, 1]), the depth of the rendered local plane along the ray.
- Depth normal N_d: cross product of the horizontal and vertical central differences of the depth's camera
  points (zero on the border); single-view loss mean((1 - g)² · |N_d - N|₁), g the normalised image gradient.
- Multi-view geometric loss: ref pixel -> 3D by the ref depth -> neighbour pixel -> 3D by the neighbour's depth
  there -> back into the ref view; φ = that round trip's pixel error, kept where φ < 1 px; mean(exp(-φ) φ).
- Multi-view photometric loss: the homography H = K_n (R - t nᵀ / d) K_r⁻¹ of the rendered plane at a ref pixel
  maps its 7x7 grey patch into the neighbour; loss mean(w · (1 - NCC)) over the patches with NCC > 0.1.
- Neighbour views: up to 8 views whose viewing directions are within 30° and whose centres lie in a distance
  band, nearest first.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

GREY = (0.299, 0.587, 0.114)  # luma weights of the NCC's grey images


def pixel_rays(
    K: Tensor,  # [3, 3]
    height: int,
    width: int,
) -> Tensor:
    """[H, W, 3] K⁻¹ [u, v, 1] at the pixel centres (z = 1)."""
    v, u = torch.meshgrid(
        torch.arange(height, dtype=K.dtype, device=K.device) + 0.5,
        torch.arange(width, dtype=K.dtype, device=K.device) + 0.5,
        indexing="ij",
    )
    x = (u - K[0, 2] - K[0, 1] * (v - K[1, 2]) / K[1, 1]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    return torch.stack([x, y, torch.ones_like(x)], dim=-1)


def unbiased_depth(
    normal: Tensor,  # [H, W, 3] rendered camera-space normal (toward the camera)
    plane_distance: Tensor,  # [H, W] rendered |n · x_cam|
    rays: Tensor,  # [H, W, 3] from pixel_rays
    eps: float = 1e-6,
) -> Tensor:
    """[H, W] PGSR's plane depth d / -(N · ray); 0 where the plane is edge-on or nothing was rendered."""
    cos = -(normal * rays).sum(dim=-1)
    ok = cos > eps
    return torch.where(ok, plane_distance / torch.where(ok, cos, torch.ones_like(cos)), torch.zeros_like(cos))


def depth_points(
    depth: Tensor,  # [H, W] camera z
    rays: Tensor,  # [H, W, 3] from pixel_rays
) -> Tensor:
    """[H, W, 3] camera-space points of a depth map."""
    return depth[..., None] * rays


def depth_normals(points: Tensor) -> Tensor:  # [H, W, 3] camera-space points -> [H, W, 3]
    """Unit normals from the cross product of central differences (toward the camera for a visible surface:
    (right - left) x (up - down) with y down); zero on the one-pixel border."""
    right_left = points[1:-1, 2:] - points[1:-1, :-2]
    up_down = points[:-2, 1:-1] - points[2:, 1:-1]
    n = F.normalize(torch.linalg.cross(right_left, up_down, dim=-1), dim=-1)
    return F.pad(n.permute(2, 0, 1), (1, 1, 1, 1)).permute(1, 2, 0)


def edge_weight(image: Tensor) -> Tensor:  # [H, W, 3] in [0, 1] -> [H, W]
    """PGSR's edge-aware weight (1 - g)²: g = max of the x and y central-difference magnitudes (mean over
    channels), min-max normalised over the image, 1 on the border (so the border gets weight 0)."""
    gx = (image[1:-1, 2:] - image[1:-1, :-2]).abs().mean(dim=-1)
    gy = (image[:-2, 1:-1] - image[2:, 1:-1]).abs().mean(dim=-1)
    g = torch.maximum(gx, gy)
    g = (g - g.min()) / (g.max() - g.min()).clamp_min(1e-12)
    g = F.pad(g, (1, 1, 1, 1), value=1.0)
    return (1.0 - g).clamp(0, 1) ** 2


def normal_depth_loss(
    normal: Tensor,  # [H, W, 3] rendered
    depth_normal: Tensor,  # [H, W, 3] from depth_normals of the unbiased depth
    weight: Tensor,  # [H, W] edge_weight of the photo
) -> Tensor:
    """PGSR's single-view loss mean(weight · |N_d - N|₁) (the weight carries no gradient)."""
    return (weight.detach() * (depth_normal - normal).abs().sum(dim=-1)).mean()


def camera_centres(viewmats: Tensor) -> Tensor:  # [V, 4, 4] -> [V, 3]
    R, t = viewmats[:, :3, :3], viewmats[:, :3, 3]
    return -(R.transpose(1, 2) @ t[..., None])[..., 0]


def select_neighbours(
    viewmats: Tensor,  # [V, 4, 4] world-to-camera
    max_views: int = 8,
    max_angle_deg: float = 30.0,
    min_distance: float = 0.01,
    max_distance: float = 1.5,
) -> list[list[int]]:
    """For each view, PGSR's neighbours: views whose optical axes are within `max_angle_deg` and whose centres lie
    between `min_distance` and `max_distance` away (the scene's units), nearest first, at most `max_views`."""
    centres = camera_centres(viewmats).double()
    axes = viewmats[:, 2, :3].double()  # the camera z axis in world coordinates
    cos = (axes @ axes.T).clamp(-1, 1)
    angle = torch.rad2deg(torch.arccos(cos))
    dist = torch.cdist(centres, centres)
    result = []
    for i in range(len(viewmats)):
        ok = (angle[i] < max_angle_deg) & (dist[i] > min_distance) & (dist[i] < max_distance)
        ok[i] = False
        order = [int(j) for j in torch.argsort(dist[i]) if ok[j]]
        result.append(order[:max_views])
    return result


def _project(points: Tensor, K: Tensor) -> Tensor:  # [..., 3] camera -> [..., 2] pixel coordinates (u, v)
    z = points[..., 2:3].clamp_min(1e-8)
    uv1 = (points / z) @ K.T
    return uv1[..., :2]


def _sample(image: Tensor, uv: Tensor) -> Tensor:
    """Bilinear samples of image [H, W, C] at pixel coordinates uv [..., 2] (centre convention); [..., C]."""
    h, w = image.shape[:2]
    grid = torch.stack([2 * uv[..., 0] / w - 1, 2 * uv[..., 1] / h - 1], dim=-1).reshape(1, -1, 1, 2)
    out = F.grid_sample(image.permute(2, 0, 1)[None], grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out[0, :, :, 0].T.reshape(*uv.shape[:-1], image.shape[2])


def _inside(uv: Tensor, height: int, width: int) -> Tensor:
    return (uv[..., 0] >= 0.5) & (uv[..., 0] <= width - 0.5) & (uv[..., 1] >= 0.5) & (uv[..., 1] <= height - 0.5)


def relative_pose(viewmat_ref: Tensor, viewmat_nb: Tensor) -> tuple[Tensor, Tensor]:
    """R [3, 3], t [3] with x_nb = R x_ref + t for camera-space points."""
    rel = viewmat_nb @ torch.linalg.inv(viewmat_ref)
    return rel[:3, :3], rel[:3, 3]


def reprojection_error(
    depth_ref: Tensor,  # [H, W] unbiased depth of the ref view
    depth_nb: Tensor,  # [H', W'] unbiased depth of the neighbour
    K_ref: Tensor,  # [3, 3]
    K_nb: Tensor,  # [3, 3]
    viewmat_ref: Tensor,  # [4, 4]
    viewmat_nb: Tensor,  # [4, 4]
) -> tuple[Tensor, Tensor]:
    """φ [H, W]: ref pixel -> neighbour by depth_ref, back by depth_nb (sampled bilinearly there) -> ref pixel
    distance in pixels; valid [H, W]: positive depths and inside the neighbour image."""
    h, w = depth_ref.shape
    rays = pixel_rays(K_ref, h, w)
    R, t = relative_pose(viewmat_ref, viewmat_nb)
    x_nb = depth_points(depth_ref, rays) @ R.T + t
    uv_nb = _project(x_nb, K_nb)
    z_nb = _sample(depth_nb[..., None], uv_nb)[..., 0]
    valid = (depth_ref > 0) & (x_nb[..., 2] > 1e-6) & _inside(uv_nb, *depth_nb.shape) & (z_nb > 0)
    back = (x_nb / x_nb[..., 2:3].clamp_min(1e-8)) * z_nb[..., None]  # the neighbour's surface on that ray
    x_ref = (back - t) @ R  # R⁻¹ = Rᵀ
    uv_ref = _project(x_ref, K_ref)
    phi = (uv_ref - _project(rays, K_ref)).norm(dim=-1)  # the rays project back onto the pixel centres
    return phi, valid & (x_ref[..., 2] > 1e-6)


def geometric_loss(phi: Tensor, valid: Tensor, max_error: float = 1.0) -> tuple[Tensor, Tensor]:
    """PGSR's mean(exp(-φ) φ) over the pixels with valid and φ < max_error (the weight exp(-φ) detached), and that
    mask [H, W]; 0 (connected to φ) when no pixel qualifies."""
    mask = valid & (phi < max_error)
    if not bool(mask.any()):
        return phi.sum() * 0.0, mask
    return (torch.exp(-phi.detach()) * phi)[mask].mean(), mask


def grey(image: Tensor) -> Tensor:  # [H, W, 3] -> [H, W, 1]
    return (image * image.new_tensor(GREY)).sum(dim=-1, keepdim=True)


def patch_offsets(size: int, like: Tensor) -> Tensor:  # -> [size², 2] (du, dv)
    r = torch.arange(size, dtype=like.dtype, device=like.device) - size // 2
    dv, du = torch.meshgrid(r, r, indexing="ij")
    return torch.stack([du.reshape(-1), dv.reshape(-1)], dim=-1)


def ncc(ref: Tensor, nb: Tensor, eps: float = 1e-8) -> Tensor:  # [B, P] x2 -> [B] in [-1, 1]
    """Normalised cross-correlation of patches."""
    a = ref - ref.mean(dim=1, keepdim=True)
    b = nb - nb.mean(dim=1, keepdim=True)
    return (a * b).sum(dim=1) / torch.sqrt((a * a).sum(dim=1) * (b * b).sum(dim=1) + eps)


def plane_homographies(
    normal: Tensor,  # [B, 3] camera-space normal of the ref view at the pixels (toward the camera)
    plane_distance: Tensor,  # [B] |n · x_cam| at those pixels
    K_ref: Tensor,  # [3, 3]
    K_nb: Tensor,  # [3, 3]
    R: Tensor,  # [3, 3] ref camera -> neighbour camera
    t: Tensor,  # [3]
) -> Tensor:
    """[B, 3, 3] H = K_nb (R - t nᵀ / d) K_ref⁻¹: the plane nᵀx = -d (n toward the camera) seen by both views."""
    d = plane_distance.clamp_min(1e-8)[:, None, None]
    H = R[None] - t[None, :, None] * normal[:, None, :] / d
    return K_nb[None] @ H @ torch.linalg.inv(K_ref)[None]


def photometric_loss(
    grey_ref: Tensor,  # [H, W, 1] photo of the ref view
    grey_nb: Tensor,  # [H', W', 1] photo of the neighbour
    normal: Tensor,  # [H, W, 3] rendered ref normal
    plane_distance: Tensor,  # [H, W] rendered ref plane distance
    mask: Tensor,  # [H, W] pixels to use (geometric_loss's mask)
    weight: Tensor,  # [H, W] per-pixel weight (PGSR: exp(-φ)), detached
    K_ref: Tensor,
    K_nb: Tensor,
    viewmat_ref: Tensor,
    viewmat_nb: Tensor,
    patch: int = 7,
    max_pixels: int = 4096,
    min_ncc: float = 0.1,
    generator: torch.Generator | None = None,
) -> Tensor:
    """PGSR's multi-view photometric loss: mean(weight · (1 - NCC)) of the `patch`² grey patches around up to
    `max_pixels` random mask pixels and their homography warps, over the patches with NCC > `min_ncc` (PGSR keeps
    1 - NCC < 0.9); 0 when none."""
    idx = torch.nonzero(mask.reshape(-1))[:, 0]
    if len(idx) > max_pixels:
        idx = idx[torch.randperm(len(idx), generator=generator)[:max_pixels]]
    zero = (normal.sum() + plane_distance.sum()) * 0.0
    if len(idx) == 0:
        return zero
    h, w = mask.shape
    uv = torch.stack([(idx % w).to(grey_ref.dtype) + 0.5, (idx // w).to(grey_ref.dtype) + 0.5], dim=-1)  # [B, 2]
    patches = uv[:, None, :] + patch_offsets(patch, uv)[None]  # [B, P, 2]
    ref_vals = _sample(grey_ref, patches)[..., 0]
    R, t = relative_pose(viewmat_ref, viewmat_nb)
    H = plane_homographies(normal.reshape(-1, 3)[idx], plane_distance.reshape(-1)[idx], K_ref, K_nb, R, t)
    p = torch.cat([patches, torch.ones_like(patches[..., :1])], dim=-1) @ H.transpose(1, 2)  # [B, P, 3]
    warped = p[..., :2] / p[..., 2:3].clamp_min(1e-8)
    nb_vals = _sample(grey_nb, warped)[..., 0]
    cost = (1.0 - ncc(ref_vals, nb_vals)).clamp(0, 2)
    keep = (cost < 1.0 - min_ncc) & (p[..., 2] > 0).all(dim=1)
    if not bool(keep.any()):
        return zero
    return (weight.reshape(-1)[idx].detach() * cost)[keep].mean()


def normal_angle_deg(a: Tensor, b: Tensor) -> Tensor:  # [..., 3] x2 -> [...] degrees between the directions
    cos = (F.normalize(a, dim=-1) * F.normalize(b, dim=-1)).sum(dim=-1).clamp(-1, 1)
    return torch.rad2deg(torch.arccos(cos))
