"""PGSR's geometry terms (splat/geometry.py) on a textured plane seen by two cameras: answers known analytically."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from langsurf.splat import geometry
from langsurf.synth.layout import look_at

W, H = 64, 48
K = torch.tensor([[60.0, 0.0, 32.0], [0.0, 60.0, 24.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
PLANE_N = np.array([0.2, -0.1, 1.0]) / np.linalg.norm([0.2, -0.1, 1.0])  # world plane n·x = 0 (through the origin)


def viewmat(centre) -> torch.Tensor:
    R, t = look_at(np.asarray(centre, dtype=np.float64), np.zeros(3))
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = R, t
    return torch.from_numpy(m)


def plane_in_camera(vm: torch.Tensor) -> tuple[torch.Tensor, float]:
    """Camera-space normal (toward the camera) and distance d = |n · x_cam| of the world plane."""
    R, t = vm[:3, :3], vm[:3, 3]
    n = R @ torch.from_numpy(PLANE_N)
    offset = float(n @ t)  # plane in camera coordinates: n · x = n · t
    if offset > 0:  # flip so that n points toward the camera: n · x = -d with d > 0
        n = -n
    return n, abs(offset)


def plane_depth_by_ray(vm: torch.Tensor) -> torch.Tensor:
    """[H, W] depth of the plane along each pixel ray, from the world-space ray-plane intersection."""
    R, t = vm[:3, :3].numpy(), vm[:3, 3].numpy()
    centre = -R.T @ t
    v, u = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    rays_cam = np.stack([(u - 32.0) / 60.0, (v - 24.0) / 60.0, np.ones_like(u)], -1)
    rays_world = rays_cam @ R  # R^T r
    s = -(centre @ PLANE_N) / (rays_world @ PLANE_N)  # centre + s r on the plane; camera z of it is s
    return torch.from_numpy(s)


def texture(vm: torch.Tensor) -> torch.Tensor:
    """[H, W, 3] photo of a smooth texture painted on the plane (a function of the world point)."""
    depth = plane_depth_by_ray(vm).numpy()
    R, t = vm[:3, :3].numpy(), vm[:3, 3].numpy()
    rays = geometry.pixel_rays(K, H, W).numpy()
    world = (depth[..., None] * rays - t) @ R
    g = 0.5 + 0.25 * np.sin(7 * world[..., 0]) * np.cos(5 * world[..., 1]) + 0.2 * np.sin(11 * world[..., 1])
    return torch.from_numpy(np.repeat(g[..., None], 3, axis=-1))


REF = viewmat([0.3, -0.2, 3.0])
NB = viewmat([0.9, 0.1, 2.9])


def test_unbiased_depth_is_the_ray_plane_intersection() -> None:
    n, d = plane_in_camera(REF)
    rays = geometry.pixel_rays(K, H, W)
    alpha = 0.7  # blended normal and distance both carry the alpha: their ratio does not
    depth = geometry.unbiased_depth(alpha * n.expand(H, W, 3), torch.full((H, W), alpha * d, dtype=torch.float64), rays)
    torch.testing.assert_close(depth, plane_depth_by_ray(REF))


def test_depth_normals_of_a_plane_are_its_normal_and_the_loss_vanishes() -> None:
    n, _ = plane_in_camera(REF)
    pts = geometry.depth_points(plane_depth_by_ray(REF), geometry.pixel_rays(K, H, W))
    nd = geometry.depth_normals(pts)
    torch.testing.assert_close(nd[1:-1, 1:-1], n.expand(H - 2, W - 2, 3))
    assert float(nd[0].abs().sum() + nd[:, -1].abs().sum()) == 0.0  # border
    weight = torch.ones(H, W, dtype=torch.float64)
    interior = torch.zeros(H, W, dtype=torch.bool)
    interior[1:-1, 1:-1] = True
    loss = geometry.normal_depth_loss(torch.where(interior[..., None], n, nd), nd, weight)
    assert float(loss) < 1e-9
    tilted = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)  # a wrong normal: the L1 gap is known
    expected = (nd[1:-1, 1:-1] - tilted).abs().sum(-1).sum() / (H * W)
    loss = geometry.normal_depth_loss(torch.where(interior[..., None], tilted, nd), nd, weight)
    torch.testing.assert_close(loss, expected)


def test_edge_weight_is_zero_on_edges_and_border_one_on_flat_areas() -> None:
    img = torch.zeros(20, 30, 3)
    img[:, 15:] = 1.0  # a vertical step between columns 14 and 15
    w = geometry.edge_weight(img)
    assert torch.all(w[1:-1, 14:16] == 0)  # the central difference sees the step at columns 14 and 15
    assert torch.all(w[1:-1, 1:13] == 1) and torch.all(w[1:-1, 17:-1] == 1)
    assert torch.all(w[0] == 0) and torch.all(w[:, -1] == 0)


def test_neighbours_on_a_ring() -> None:
    angles = np.deg2rad(np.arange(0, 360, 10))
    vms = torch.stack([viewmat([3 * math.cos(a), 3 * math.sin(a), 0.0]) for a in angles])
    # optical axes 10 deg apart per step; chords 0.52 (10 deg), 1.05 (20 deg), 1.57 (30 deg)
    nbs = geometry.select_neighbours(vms, max_views=8, max_angle_deg=30, min_distance=0.01, max_distance=1.5)
    assert sorted(nbs[0][:2]) == [1, 35] and sorted(nbs[0][2:]) == [2, 34]
    assert geometry.select_neighbours(vms, max_distance=0.6)[5] in ([4, 6], [6, 4])
    assert geometry.select_neighbours(vms, max_views=1)[5] in ([4], [6])
    assert sorted(geometry.select_neighbours(vms, min_distance=0.6)[5]) == [3, 7]


def test_reprojection_error_zero_for_true_depths_and_known_for_a_wrong_one() -> None:
    d_ref, d_nb = plane_depth_by_ray(REF), plane_depth_by_ray(NB)
    phi, valid = geometry.reprojection_error(d_ref, d_nb, K, K, REF, NB)
    assert valid.float().mean() > 0.5
    assert float(phi[valid].max()) < 1e-3  # bilinear depth sampling: 1/depth, not depth, is linear on a plane
    loss, mask = geometry.geometric_loss(phi, valid)
    assert float(loss) < 1e-3 and torch.equal(mask, valid)
    # The neighbour's depth 2% too far: pixel (20, 30)'s round trip, computed by hand.
    phi, valid = geometry.reprojection_error(d_ref, 1.02 * d_nb, K, K, REF, NB)
    R, t = geometry.relative_pose(REF, NB)
    x = d_ref[20, 30] * geometry.pixel_rays(K, H, W)[20, 30]
    x_nb = R @ x + t
    back = 1.02 * x_nb  # on the neighbour's ray, 2% farther (the plane's depth along that ray scaled)
    x_ref = R.T @ (back - t)
    uv = (K @ (x_ref / x_ref[2]))[:2]
    expected = float(torch.linalg.norm(uv - torch.tensor([30.5, 20.5], dtype=torch.float64)))
    assert expected > 0.2
    assert float(phi[20, 30]) == pytest.approx(expected, rel=1e-3)
    loss, mask = geometry.geometric_loss(phi, valid)
    kept = valid & (phi < 1)
    torch.testing.assert_close(loss, (torch.exp(-phi) * phi)[kept].mean())


def test_photometric_loss_small_at_the_true_plane_larger_off_it() -> None:
    n, d = plane_in_camera(REF)
    ref_img, nb_img = geometry.grey(texture(REF)), geometry.grey(texture(NB))
    phi, valid = geometry.reprojection_error(plane_depth_by_ray(REF), plane_depth_by_ray(NB), K, K, REF, NB)
    mask = valid.clone()
    mask[:4], mask[-4:], mask[:, :4], mask[:, -4:] = False, False, False, False
    weight = torch.ones(H, W, dtype=torch.float64)

    def loss(distance: float) -> float:
        return float(
            geometry.photometric_loss(
                ref_img, nb_img, n.expand(H, W, 3), torch.full((H, W), distance, dtype=torch.float64), mask, weight,
                K, K, REF, NB, generator=torch.Generator().manual_seed(0),
            )
        )

    at_plane = loss(d)
    assert at_plane < 0.01
    assert loss(0.8 * d) > 10 * at_plane + 0.05


def test_homography_maps_plane_points_like_the_cameras() -> None:
    n, d = plane_in_camera(REF)
    R, t = geometry.relative_pose(REF, NB)
    Hm = geometry.plane_homographies(n[None], torch.tensor([d], dtype=torch.float64), K, K, R, t)[0]
    depth = plane_depth_by_ray(REF)
    x = depth[10, 40] * geometry.pixel_rays(K, H, W)[10, 40]
    uv_true = K @ ((R @ x + t) / (R @ x + t)[2])
    p = Hm @ torch.tensor([40.5, 10.5, 1.0], dtype=torch.float64)
    torch.testing.assert_close(p / p[2], uv_true)


def test_losses_backpropagate_to_rendered_maps() -> None:
    n, d = plane_in_camera(REF)
    normal = (0.9 * n.expand(H, W, 3)).clone().requires_grad_(True)
    dist = torch.full((H, W), 0.9 * d * 1.03, dtype=torch.float64, requires_grad=True)
    rays = geometry.pixel_rays(K, H, W)
    depth = geometry.unbiased_depth(normal, dist, rays)
    phi, valid = geometry.reprojection_error(depth, plane_depth_by_ray(NB), K, K, REF, NB)
    loss, _ = geometry.geometric_loss(phi, valid)
    nd = geometry.depth_normals(geometry.depth_points(depth, rays))
    total = loss + geometry.normal_depth_loss(normal, nd, torch.ones(H, W, dtype=torch.float64))
    total.backward()
    assert float(dist.grad.abs().sum()) > 0 and float(normal.grad.abs().sum()) > 0
