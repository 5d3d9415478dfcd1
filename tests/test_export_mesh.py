"""export-mesh: PGSR's unbiased depth, TSDF fusion of a known plane, the mesh format, bad input; surface scores."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from langsurf import field as field_mod
from langsurf.errors import LangsurfError
from langsurf.formats import gaussians as ply_format
from langsurf.formats import mesh as mesh_format
from langsurf.formats import scene as scene_format
from langsurf.splat.gaussians import rgb_to_sh
from langsurf.splat.rasterize import RenderCamera, rasterize
from langsurf.stages.export_mesh import ExportMeshConfig, ExportMeshPaths, query_mesh, run_export_mesh, unbiased_depth
from langsurf.synth.ground_truth import surface_scores
from tests.scenes import _look_at

LANGSURF = [sys.executable, "-c", "from langsurf.cli.main import main; main()"]
W, H = 64, 48


def _plane_gaussians(n: int = 24) -> dict[str, torch.Tensor]:
    """n x n flat discs tiling the square [-0.6, 0.6]^2 of the plane z = 0, grey-checkered."""
    g = (torch.arange(n) + 0.5) / n * 1.2 - 0.6
    x, y = torch.meshgrid(g, g, indexing="ij")
    means = torch.stack([x.flatten(), y.flatten(), torch.zeros(n * n)], dim=1)
    checker = ((torch.arange(n)[:, None] + torch.arange(n)[None]) % 2).flatten().float()
    colours = torch.stack([0.2 + 0.6 * checker, 0.5 * torch.ones(n * n), 0.8 - 0.6 * checker], dim=1)
    return {"means": means, "quats": torch.tensor([[1.0, 0, 0, 0]]).repeat(n * n, 1), "scales": torch.tensor([[1.2 / n, 1.2 / n, 1e-4]]).repeat(n * n, 1),
            "opacities": torch.full((n * n,), 0.99), "colors": colours}


def _camera(center: list[float]) -> tuple[np.ndarray, np.ndarray, RenderCamera]:
    R, t = _look_at(np.asarray(center, dtype=float))
    viewmat = np.eye(4)
    viewmat[:3, :3], viewmat[:3, 3] = R, t
    K = torch.tensor([[0.9 * W, 0, W / 2], [0, 0.9 * W, H / 2], [0, 0, 1]])
    return R, t, RenderCamera(torch.tensor(viewmat, dtype=torch.float32), K, W, H)


def test_unbiased_depth_is_the_plane_depth_at_every_pixel() -> None:
    g = _plane_gaussians()
    _, _, cam = _camera([1.2, 0.4, 1.5])  # oblique: the blended camera z of a disc is not the plane's depth
    out = rasterize(g["means"], g["quats"], g["scales"], g["opacities"], g["colors"], cam, backend="torch")
    depth = unbiased_depth(out, cam)
    v, u = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(W) + 0.5, indexing="ij")
    rays = torch.stack([u, v, torch.ones_like(u)], -1) @ torch.linalg.inv(cam.K).T  # camera space, z = 1
    R, t = cam.viewmat[:3, :3], cam.viewmat[:3, 3]
    origin, dirs = -R.T @ t, rays @ R  # world: the plane z = 0 is hit at origin + s dirs, camera z = s
    truth = -origin[2] / dirs[..., 2]
    valid = depth > 0
    assert valid.float().mean() > 0.3  # the square covers ~40% of the view
    assert torch.allclose(depth[valid], truth[valid], rtol=1e-3)
    blended = out.depth[valid] / out.alpha[valid]
    assert (blended - truth[valid]).abs().max() > 10 * (depth[valid] - truth[valid]).abs().max()


@pytest.fixture(scope="module")
def plane_scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """8 photos of the plane from above, its Gaussians as stage1.ply."""
    root = tmp_path_factory.mktemp("plane")
    (root / "images").mkdir()
    g = _plane_gaussians()
    camera = scene_format.Camera("PINHOLE", W, H, 0.9 * W, 0.9 * W, W / 2, H / 2)
    images = []
    for i in range(8):
        a = 2 * math.pi * i / 8
        R, t, cam = _camera([1.3 * math.cos(a), 1.3 * math.sin(a), 1.6])
        images.append(scene_format.PosedImage(f"v{i}.png", 0, R, t))
        out = rasterize(g["means"], g["quats"], g["scales"], g["opacities"], g["colors"], cam, backend="torch")
        cv2.imwrite(str(root / "images" / f"v{i}.png"), cv2.cvtColor((out.color.numpy() * 255).round().astype(np.uint8), cv2.COLOR_RGB2BGR))
    center, scale = scene_format.normalization_from_cameras(images)
    scene_format.write(root / "scene.h5", scene_format.Scene([camera], images, np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros(0, np.float32), center=center, scale=scale))
    ply_format.write(root / "stage1.ply", ply_format.GaussianData(
        means=g["means"].numpy(), sh_dc=rgb_to_sh(g["colors"]).numpy(), sh_rest=np.zeros((len(g["means"]), 0, 3), np.float32),
        opacity_logits=np.full(len(g["means"]), math.log(0.99 / 0.01), np.float32), log_scales=np.log(g["scales"].numpy()), quats=g["quats"].numpy(),
    ))  # fmt: skip
    return root


def test_fused_mesh_lies_on_the_plane(plane_scene: Path, tmp_path: Path) -> None:
    r = subprocess.run([*LANGSURF, "export-mesh", str(plane_scene), "--out", str(tmp_path / "m.ply"), "--voxel-size", "0.02", "--json", "--quiet"],
                       capture_output=True, text=True)  # fmt: skip
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout.splitlines()[-1])
    assert summary["views"] == 7 and summary["voxel_size"] == 0.02 and summary["ply"].endswith("stage1.ply")
    mesh = mesh_format.read(tmp_path / "m.ply")
    assert len(mesh.triangles) == summary["triangles"] > 100 and len(mesh.vertices) == summary["vertices"]
    assert np.abs(mesh.vertices[:, 2]).max() < 0.02  # within a voxel of z = 0
    assert np.abs(mesh.vertices[:, :2]).max() < 0.6 + 2 * 0.05 + 0.02  # the edge discs reach out ~2 sigma, + a voxel
    extent = mesh.vertices[:, :2].max(0) - mesh.vertices[:, :2].min(0)
    assert (extent > 0.9).all()  # most of the 1.2 x 1.2 square (the views see its middle best)
    assert mesh.colors.mean() > 40  # the rendered colours (overlapping discs blend the checker to grey-blue), not black
    assert json.loads((tmp_path / "m.json").read_text())["options"]["voxel_size"] == 0.02


def test_mesh_format_round_trip_and_open3d(tmp_path: Path) -> None:
    import open3d as o3d

    m = mesh_format.Mesh(np.random.default_rng(0).random((4, 3), dtype=np.float32), np.arange(12, dtype=np.uint8).reshape(4, 3),
                         np.array([[0, 1, 2], [0, 2, 3]], np.int32), {"ply": "x"})  # fmt: skip
    mesh_format.write(tmp_path / "a.ply", m)
    back = mesh_format.read(tmp_path / "a.ply")
    assert np.array_equal(back.vertices, m.vertices) and np.array_equal(back.colors, m.colors) and np.array_equal(back.triangles, m.triangles)
    o3 = o3d.io.read_triangle_mesh(str(tmp_path / "a.ply"))
    assert np.allclose(np.asarray(o3.vertices), m.vertices) and np.array_equal(np.asarray(o3.triangles), m.triangles)


@pytest.mark.parametrize("args, message", [
    (["--voxel-size", "0"], "--voxel-size 0.0: must be positive"),
    (["--voxel-size", "-1"], "--voxel-size -1.0: must be positive"),
    (["--out", "missing/m.ply"], "does not exist"),
])  # fmt: skip
def test_bad_options_are_one_line(plane_scene: Path, tmp_path: Path, args: list[str], message: str) -> None:
    r = subprocess.run([*LANGSURF, "export-mesh", str(plane_scene), "--out", str(tmp_path / "m.ply"), *args], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 2 and message in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_before_stage_1(tmp_path: Path, plane_scene: Path) -> None:
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "scene.h5").write_bytes((plane_scene / "scene.h5").read_bytes())
    with pytest.raises(LangsurfError, match=r"stage1.ply: not found; run `langsurf train .* --stage 1` first"):
        run_export_mesh(ExportMeshPaths(tmp_path / "s" / "scene.h5", tmp_path / "m.ply"), ExportMeshConfig())


def test_surface_scores_known_answer() -> None:
    gt = np.stack(np.meshgrid(*[np.arange(10) * 0.1] * 3), -1).reshape(-1, 3)  # 1000 points 0.1 apart
    s = surface_scores(gt + [0.01, 0, 0], gt, tau=0.02)
    assert s.chamfer == pytest.approx(0.01, rel=1e-6) and s.fscore == 1.0
    assert surface_scores(gt + [0.03, 0, 0], gt, tau=0.02).fscore == 0.0
    half = surface_scores(gt[:500], gt, tau=1e-9)  # a perfect half: precision 1, recall 1/2
    assert (half.precision, half.recall) == (1.0, 0.5) and half.fscore == pytest.approx(2 / 3)


def _object_mesh(field_folder: Path) -> tuple[mesh_format.Mesh, dict[str, slice]]:
    """A mesh through the hand-made field's Gaussians: triangles (i, i+1, i+2) within each object's block."""
    from tests.fields import OBJECTS

    g = ply_format.read(field_folder / "stage3.ply")
    blocks, start, triangles = {}, 0, []
    for name, (_, _, count, *_rest) in OBJECTS.items():
        blocks[name] = slice(start, start + count)
        triangles += [(i, i + 1, i + 2) for i in range(start, start + count - 2)]
        start += count
    return mesh_format.Mesh(g.means + 0.001, np.zeros((len(g.means), 3), np.uint8), np.array(triangles, np.int32)), blocks


def test_text_colours_by_relevancy_and_keep_query_keeps_only_the_object(field_folder: Path) -> None:
    mesh, blocks = _object_mesh(field_folder)
    fld = field_mod.read_field(field_folder)
    coloured = query_mesh(mesh, fld, ExportMeshConfig(text="blue"))
    assert len(coloured.triangles) == len(mesh.triangles)
    # turbo: high relevancy is red, low is blue
    assert coloured.colors[blocks["blue"], 0].min() > coloured.colors[blocks["floor"], 0].max()
    kept = query_mesh(mesh, fld, ExportMeshConfig(text="blue", keep_query=True))
    b = blocks["blue"]
    assert len(kept.triangles) == b.stop - b.start - 2 and len(kept.vertices) == b.stop - b.start
    np.testing.assert_allclose(kept.vertices, mesh.vertices[b])
    one = query_mesh(mesh, fld, ExportMeshConfig(text="red", keep_query=True, instance="0"))  # the larger red box
    a = blocks["red_a"]
    np.testing.assert_allclose(one.vertices, mesh.vertices[a])


def test_keep_query_needs_text(tiny_scene: Path, tmp_path: Path) -> None:
    with pytest.raises(LangsurfError, match="--keep-query .* give --text"):
        run_export_mesh(ExportMeshPaths(tiny_scene / "scene.h5", tmp_path / "m.ply"), ExportMeshConfig(keep_query=True))


def test_ctrl_c_says_nothing_was_written(plane_scene: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    from langsurf.stages import export_mesh as mesh_stage
    from tests.helpers import langsurf

    def ctrl_c(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(mesh_stage, "render_view", ctrl_c)
    out = tmp_path / "m.ply"
    code, _, err = langsurf(monkeypatch, capsys, "export-mesh", str(plane_scene), "--out", str(out), "-q")
    assert code == 130
    assert err.strip() == f"interrupted: export-mesh stopped while fusing view 1 of 7: {out} was not written; run the same command again"
    assert list(tmp_path.iterdir()) == []
