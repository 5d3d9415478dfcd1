"""Synthetic scenes for the tests, built once per session by the fixtures of conftest.py.

`make_tiny_scene`: a tiny scene rendered from known Gaussians (64x48, a few views), for training and rendering;
`toy_image` / `toy_scene`: hand-drawn images of coloured objects with instance maps, for masks and HCAM.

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
from langsurf.formats.scene import Camera, PosedImage, Scene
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


# Objects of the hand-drawn images: (category, sRGB).
OBJECTS = (("red", (215, 35, 35)), ("blue", (40, 75, 215)), ("yellow", (240, 215, 45)), ("green", (45, 165, 60)), ("pink", (240, 140, 190)))


def toy_image(seed: int, h: int = 240, w: int = 320) -> tuple[np.ndarray, np.ndarray]:
    """Shaded, textured rectangles and discs of OBJECTS' colours on a textured warm-grey floor.

    Returns image [H, W, 3] uint8 and the instance map [H, W] int (index into OBJECTS, -1 = background)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:h, :w].astype(np.float32)
    blotch = cv2.resize(rng.normal(0, 1, (h // 16, w // 16)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    img = np.array([170.0, 160.0, 148.0]) * (1 + 0.08 * blotch)[..., None] + rng.normal(0, 6, (h, w, 3))
    gt = np.full((h, w), -1)
    cells = rng.permutation(6)[: len(OBJECTS)]
    for k, (_, rgb) in enumerate(OBJECTS):
        cy, cx = (cells[k] // 3) * h / 2 + h / 4 + rng.uniform(-8, 8), (cells[k] % 3) * w / 3 + w / 6 + rng.uniform(-8, 8)
        ry, rx = rng.uniform(0.13, 0.2) * h, rng.uniform(0.08, 0.13) * w
        if k % 2:
            m = ((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 <= 1
        else:
            m = (np.abs(yy - cy) <= ry) & (np.abs(xx - cx) <= rx)
        shade = 0.62 + 0.38 * np.clip((xx - cx + rx) / (2 * rx), 0, 1)  # linear-light shading across the object
        linear = (np.asarray(rgb) / 255.0) ** 2.2 * shade[..., None]
        texture = 1 + 0.06 * blotch[..., None] + rng.normal(0, 0.03, (h, w, 1))
        img[m] = (255 * (linear ** (1 / 2.2)) * texture)[m]
        gt[m] = k
    return np.clip(img, 0, 255).astype(np.uint8), gt


def toy_scene(root: Path, views: int = 3) -> list[np.ndarray]:
    """A scene folder (images/ + scene.h5) of `views` hand-drawn images; returns their instance maps."""
    (root / "images").mkdir(parents=True)
    images, gts = [], []
    for i in range(views):
        img, gt = toy_image(i)
        cv2.imwrite(str(root / "images" / f"view_{i:02d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        images.append(PosedImage(f"view_{i:02d}.png", 0, np.eye(3), np.array([0.1 * i, 0.0, 0.0])))
        gts.append(gt)
    center, scale = scene_format.normalization_from_cameras(images)
    scene = Scene([Camera("PINHOLE", 320, 240, 300.0, 300.0, 160.0, 120.0)], images,
                  np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros(0, np.float32), center=center, scale=scale)
    scene_format.write(root / "scene.h5", scene)
    return gts
