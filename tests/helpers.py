"""Helpers that several test modules share: tiny scenes, models and files written here, the CLI run in-process."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from langsurf.cli.main import main
from langsurf.formats import scene as scene_format
from langsurf.formats.gaussians import GaussianData
from langsurf.formats.hcam import HcamImage
from langsurf.formats.scene import Camera, PosedImage, Scene
from langsurf.splat.rasterize import RenderCamera


def make_scene(n: int = 3, points: int = 10, seed: int = 0) -> Scene:
    rng = np.random.default_rng(seed)
    cams = [Camera("PINHOLE", 64, 48, 50.0, 51.0, 32.0, 24.0)]
    images = [PosedImage(f"img_{i}.png", 0, rotation(rng), rng.normal(size=3)) for i in range(n)]
    center, scale = scene_format.normalization_from_cameras(images)
    return Scene(
        cams,
        images,
        rng.normal(size=(points, 3)),
        rng.integers(0, 255, (points, 3)).astype(np.uint8),
        rng.random(points).astype(np.float32),
        center=center,
        scale=scale,
    )


def langsurf(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture, *args: str) -> tuple[int, str, str]:
    """Run the real entry point in-process (importing the CLI once keeps the tests fast)."""
    monkeypatch.setattr(sys, "argv", ["langsurf", *args])
    with pytest.raises(SystemExit) as exit_info:
        main()
    out = capsys.readouterr()
    return int(exit_info.value.code or 0), out.out, out.err


def write_strecha(folder: Path, rng: np.random.Generator, n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    (folder / "gt_dense_cameras").mkdir(parents=True)
    poses = []
    for i in range(n):
        R_c2w, C = rotation(rng), rng.normal(size=3) * 5
        K = "100.5 0 31.25\n0 101.5 23.5\n0 0 1"
        rows = "\n".join(" ".join(repr(float(v)) for v in r) for r in R_c2w)
        (folder / "gt_dense_cameras" / f"{i:04d}.jpg.camera").write_text(f"{K}\n0 0 0\n{rows}\n{' '.join(map(repr, map(float, C)))}\n64 48\n")
        poses.append((R_c2w.T, -R_c2w.T @ C))
    write_images(folder / "images", [f"{i:04d}.jpg" for i in range(n)], 64, 48)
    return poses


def make_transforms(folder: Path, rng: np.random.Generator, n: int, distortion: dict[str, float] | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """A transforms.json with n frames of known world-to-camera (OpenCV) poses; returns those poses."""
    poses, frames = [], []
    for i in range(n):
        R, t = rotation(rng), rng.normal(size=3)
        c2w_cv = np.eye(4)
        c2w_cv[:3, :3], c2w_cv[:3, 3] = R.T, -R.T @ t
        c2w_gl = c2w_cv.copy()
        c2w_gl[:3, 1:3] *= -1  # OpenCV camera axes (y down, z forward) -> OpenGL (y up, z backward)
        frames.append({"file_path": f"images/f{i:02d}.png", "transform_matrix": c2w_gl.tolist()})
        poses.append((R, t))
    meta = {"fl_x": 60.0, "fl_y": 61.0, "cx": 33.0, "cy": 23.0, "w": 64, "h": 48, **(distortion or {}), "frames": frames}
    (folder / "transforms.json").write_text(json.dumps(meta))
    write_images(folder / "images", [f"f{i:02d}.png" for i in range(n)], 64, 48)
    return poses


def write_images(folder: Path, names: list[str], width: int, height: int, seed: int = 0) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for name in names:
        cv2.imwrite(str(folder / name), rng.integers(0, 255, (height, width, 3), dtype=np.uint8))


def rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def random_scene(n: int, seed: int, dtype: torch.dtype, sh_degree: int | None, channels: int, width=64, height=48):
    """Gaussians in front of the camera plus the awkward ones: behind it, off-screen, huge, tiny, opacity 0 and ~1."""
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g, dtype=dtype) * torch.tensor([1.0, 0.8, 1.0], dtype=dtype)
    means[:, 2] += 3.0
    quats = torch.randn(n, 4, generator=g, dtype=dtype)
    scales = torch.exp(torch.randn(n, 3, generator=g, dtype=dtype) * 0.7 - 2.5)
    opacities = torch.rand(n, generator=g, dtype=dtype)
    q = n // 10
    means[:q, 2] = -means[:q, 2]  # behind the camera
    means[q : 2 * q, 0] += 8.0  # off-screen to the right
    scales[2 * q : 2 * q + 3] = 2.0  # huge: covers every tile
    scales[2 * q + 3 : 3 * q] = 1e-4  # tiny: below a pixel, dilation dominates
    opacities[3 * q : 3 * q + 3] = 0.0
    opacities[3 * q + 3 : 4 * q] = 0.999
    means[4 * q : 4 * q + 3, 2] = 0.005  # in front of the near plane
    if sh_degree is None:
        colors = torch.rand(n, 3, generator=g, dtype=dtype)
    else:
        colors = torch.randn(n, 16, 3, generator=g, dtype=dtype) * 0.3
    extra = torch.randn(n, channels, generator=g, dtype=dtype) if channels else None
    view = torch.eye(4, dtype=dtype)
    # A slightly rotated and shifted camera so that no axis is special.
    c, s = 0.96, 0.28
    view[:3, :3] = torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]], dtype=dtype)
    view[:3, 3] = torch.tensor([0.1, -0.2, 0.3], dtype=dtype)
    K = torch.tensor([[70.0, 0.0, width / 2 + 1.3], [0.0, 72.0, height / 2 - 0.7], [0.0, 0.0, 1.0]], dtype=dtype)
    params = dict(means=means, quats=quats, scales=scales, opacities=opacities, colors=colors, channels=extra)
    return params, RenderCamera(view, K, width, height)


OUTPUTS = ("color", "channels", "alpha", "depth", "normal", "plane_distance")


def graphdeco_ply(path: Path, data: GaussianData, dtype: str = "<f4", extra: list[str] = ()) -> None:
    """Write a PLY the way graphdeco-inria's save_ply does (plyfile, channel-major f_rest), independently."""
    n, k = len(data), data.sh_rest.shape[1]
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"] + [f"f_rest_{i}" for i in range(3 * k)]
    names += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3", *extra]
    rest = data.sh_rest.transpose(0, 2, 1).reshape(n, -1)  # graphdeco: features_rest.transpose(1, 2).flatten
    cols = [data.means, np.zeros((n, 3)), data.sh_dc, rest, data.opacity_logits[:, None], data.log_scales, data.quats]
    cols += [np.full((n, 1), 5.0)] * len(extra)
    table = np.concatenate([np.asarray(c).reshape(n, -1) for c in cols], axis=1)
    ply_type = {"<f4": "float", ">f4": "float", "<f8": "double"}[dtype]
    fmt = "binary_big_endian" if dtype.startswith(">") else "binary_little_endian"
    header = f"ply\nformat {fmt} 1.0\nelement vertex {n}\n" + "".join(f"property {ply_type} {p}\n" for p in names) + "end_header\n"
    path.write_bytes(header.encode() + table.astype(dtype).tobytes())


def gaussian_data(n: int = 7, degree: int = 3, features: tuple[str, ...] = (), seed: int = 0) -> GaussianData:
    """n random Gaussians of SH `degree` with 3-wide `features`, provenance {"stage": 1}."""
    rng = np.random.default_rng(seed)
    k = (degree + 1) ** 2 - 1
    f = lambda *shape: rng.normal(size=shape).astype(np.float32)  # noqa: E731
    return GaussianData(f(n, 3), f(n, 3), f(n, k, 3), f(n), f(n, 3), f(n, 4), {name: f(n, 3) for name in features}, {"stage": 1})


def hcam_image(name: str = "a.png", m: int = 2, d: int = 4) -> HcamImage:
    """A 1x3-pixel hcam image with m one-hot segment features of width d at every level."""
    feats = np.eye(m, d, dtype=np.float32)
    seg = np.array([[0, 1, -1]], np.int32)
    return HcamImage(name, "d" * 64, {lv: seg for lv in "sml"}, {lv: feats for lv in "sml"})
