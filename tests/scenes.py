"""Synthetic scenes for the tests, built once per session by the fixtures of conftest.py.

`make_tiny_scene`: a tiny scene rendered from known Gaussians (64x48, a few views), for training and rendering.

Independent of `langsurf synth`: the photos are renders of random ground-truth Gaussians with the
rasterizer's reference backend, so a trained model can in principle reproduce them exactly.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from langsurf.formats import gaussians as ply_format
from langsurf.formats import scene as scene_format
from langsurf.splat.gaussians import rgb_to_sh
from langsurf.splat.rasterize import RenderCamera, rasterize


def _look_at(center: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    z = -center / np.linalg.norm(center)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    return R, -R @ center


def make_tiny_scene(root: Path, views: int = 6, width: int = 64, height: int = 48, gaussians: int = 150, seed: int = 0) -> Path:
    """Write root/images/*.png, root/scene.h5 (sparse points: a noisy third of the true means) and the true
    Gaussians as root/truth.ply (SH degree 0); returns root."""
    rng = np.random.default_rng(seed)
    (root / "images").mkdir(parents=True, exist_ok=True)
    f32 = lambda a: torch.tensor(a, dtype=torch.float32)  # noqa: E731
    means = f32(rng.uniform(-0.5, 0.5, (gaussians, 3)))
    scales = f32(rng.uniform(0.04, 0.12, (gaussians, 3)))
    quats = f32(rng.normal(size=(gaussians, 4)))
    colours = f32(rng.uniform(0, 1, (gaussians, 3)))
    camera = scene_format.Camera("PINHOLE", width, height, 0.9 * width, 0.9 * width, width / 2, height / 2)
    images = []
    for i in range(views):
        a = 2 * np.pi * i / views
        R, t = _look_at(np.array([2.5 * np.cos(a), 2.5 * np.sin(a), 0.8 + 0.3 * np.sin(3 * a)]))
        img = scene_format.PosedImage(f"v{i:02d}.png", 0, R, t)
        images.append(img)
        cam = RenderCamera(f32(img.world_to_camera), f32(camera.K), width, height)
        out = rasterize(means, quats, scales, torch.full((gaussians,), 0.9), colours, cam, backend="torch")
        pixels = (out.color.clamp(0, 1).numpy() * 255).round().astype(np.uint8)
        cv2.imwrite(str(root / "images" / img.name), cv2.cvtColor(pixels, cv2.COLOR_RGB2BGR))
    center, scale = scene_format.normalization_from_cameras(images)
    points = means.numpy()[::3] + rng.normal(0, 0.02, (len(means[::3]), 3))
    rgb = (colours.numpy()[::3] * 255).astype(np.uint8)
    scene = scene_format.Scene([camera], images, points, rgb, np.zeros(len(points), np.float32), center=center, scale=scale)
    scene_format.write(root / "scene.h5", scene)
    truth = ply_format.GaussianData(
        means=means.numpy(), sh_dc=rgb_to_sh(colours).numpy(), sh_rest=np.zeros((gaussians, 0, 3), np.float32),
        opacity_logits=np.full(gaussians, np.log(0.9 / 0.1), np.float32), log_scales=np.log(scales.numpy()), quats=quats.numpy(),
    )
    ply_format.write(root / "truth.ply", truth)
    return root
