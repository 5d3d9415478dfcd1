"""Importers (COLMAP text model, transforms.json, Strecha .camera) on tiny models written here, and on the real files."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from langsurf.formats import scene as scene_format
from langsurf.importers import strecha, transforms_json
from langsurf.stages.colmap import ColmapConfig, run_colmap
from tests.helpers import make_transforms, write_images, write_strecha

DATASETS = Path(__file__).resolve().parents[2] / "shared" / "datasets"


def quat_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    """Hamilton quaternion (w, x, y, z) -> rotation matrix, written out (COLMAP's images.txt convention)."""
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def test_colmap_text_model_round_trips_through_scene_h5(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    model = tmp_path / "sparse" / "0"
    model.mkdir(parents=True)
    (model / "cameras.txt").write_text("# two cameras\n1 PINHOLE 64 48 50.5 51.25 31.5 24.75\n2 SIMPLE_PINHOLE 80 60 70.125 40 30\n")
    names = [f"img_{i}.png" for i in range(4)]
    quats = [q / np.linalg.norm(q) * np.sign(q[0]) for q in rng.normal(size=(4, 4))]
    trans = rng.normal(size=(4, 3))
    lines = [f"{i + 1} {' '.join(map(repr, map(float, quats[i])))} {' '.join(map(repr, map(float, trans[i])))} {1 + i % 2} {names[i]}\n" for i in range(4)]
    (model / "images.txt").write_text("\n".join(lines) + "\n")
    xyz = rng.normal(size=(5, 3))
    rgb = rng.integers(0, 255, (5, 3))
    err = rng.random(5)
    (model / "points3D.txt").write_text(
        "".join(f"{k + 1} {' '.join(map(repr, map(float, xyz[k])))} {' '.join(map(str, rgb[k]))} {float(err[k])!r}\n" for k in range(5))
    )
    for i, name in enumerate(names):
        write_images(tmp_path / "images", [name], *((64, 48) if i % 2 == 0 else (80, 60)))

    result = run_colmap(tmp_path, ColmapConfig())
    assert (result.source, result.registered, result.points) == ("colmap", 4, 5)
    scene = scene_format.read(tmp_path / "scene.h5")
    assert scene.image_dir == "images"
    assert [im.name for im in scene.images] == names
    for i, im in enumerate(scene.images):
        np.testing.assert_allclose(im.R, quat_wxyz_to_matrix(quats[i]), atol=1e-12)
        np.testing.assert_allclose(im.t, trans[i], atol=1e-12)
        cam = scene.cameras[im.camera]
        expected = (64, 48, 50.5, 51.25, 31.5, 24.75) if i % 2 == 0 else (80, 60, 70.125, 70.125, 40, 30)
        assert (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy) == expected
        assert cam.model == ("PINHOLE" if i % 2 == 0 else "SIMPLE_PINHOLE")
    order = np.lexsort(scene.points_xyz.T)
    ref = np.lexsort(xyz.T)
    np.testing.assert_allclose(scene.points_xyz[order], xyz[ref], atol=1e-12)
    np.testing.assert_array_equal(scene.points_rgb[order], rgb[ref])
    np.testing.assert_allclose(scene.points_error[order], err[ref], rtol=1e-6)
    assert not any(p.name.startswith(".langsurf") for p in tmp_path.iterdir())


def test_transforms_json_poses_after_axis_conversion(tmp_path: Path) -> None:
    poses = make_transforms(tmp_path, np.random.default_rng(2), 5)
    (tmp_path / "images" / "f03.png").unlink()  # a frame without its image is skipped and counted
    imported = transforms_json.load(tmp_path, tmp_path / "work")
    assert (imported.found, imported.skipped, len(imported.images)) == (5, 1, 4)
    assert imported.image_dir == tmp_path / "images"  # no distortion: the images are used in place
    assert [im.name for im in imported.images] == ["f00.png", "f01.png", "f02.png", "f04.png"]
    for im, (R, t) in zip(imported.images, [p for i, p in enumerate(poses) if i != 3]):
        np.testing.assert_allclose(im.R, R, atol=1e-9)
        np.testing.assert_allclose(im.t, t, atol=1e-9)
    cam = imported.cameras[0]
    assert (cam.model, cam.fx, cam.fy, cam.cx, cam.cy) == ("PINHOLE", 60.0, 61.0, 33.0, 23.0)


def test_transforms_json_distortion_is_undistorted_with_opencv(tmp_path: Path) -> None:
    """A dot drawn where the distorted camera sees a 3D point lands where the new pinhole camera projects it."""
    make_transforms(tmp_path, np.random.default_rng(3), 2, {"k1": -0.2, "k2": 0.05, "p1": 0.002, "p2": -0.001})
    K = np.array([[60.0, 0, 33.0], [0, 61.0, 23.0], [0, 0, 1]])
    dist = np.array([-0.2, 0.05, 0.002, -0.001, 0.0])
    ray = np.array([[0.3, -0.25, 1.0]])  # a camera-space direction towards the image's corner region
    (u, v), = cv2.projectPoints(ray, np.zeros(3), np.zeros(3), K, dist)[0][:, 0]
    yy, xx = np.mgrid[0:48, 0:64]
    dot = np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * 1.2**2))
    cv2.imwrite(str(tmp_path / "images" / "f00.png"), np.repeat((255 * dot).astype(np.uint8)[..., None], 3, axis=2))

    imported = transforms_json.load(tmp_path, tmp_path / "work")
    assert imported.image_dir == tmp_path / "work" / "undistorted" / "images"
    cam = imported.cameras[0]
    assert cam.model == "PINHOLE" and not np.any(cam.distortion)
    out = cv2.imread(str(imported.image_dir / "f00.png"), cv2.IMREAD_GRAYSCALE).astype(np.float64)
    out[out < 0.3 * out.max()] = 0
    found = np.array([(out * xx).sum(), (out * yy).sum()]) / out.sum()
    expected = (cam.K @ ray[0])[:2] / ray[0, 2]
    np.testing.assert_allclose(found, expected, atol=0.35)


def test_strecha_camera_files(tmp_path: Path) -> None:
    poses = write_strecha(tmp_path, np.random.default_rng(4), 3)
    imported = strecha.load(tmp_path, tmp_path / "work")
    assert len(imported.images) == 3 and len(imported.cameras) == 1
    cam = imported.cameras[0]
    assert (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy) == (64, 48, 100.5, 101.5, 31.25, 23.5)
    for im, (R, t) in zip(imported.images, poses):
        np.testing.assert_allclose(im.R, R, atol=1e-12)
        np.testing.assert_allclose(im.t, t, atol=1e-12)


@pytest.mark.skipif(not (DATASETS / "fox").is_dir(), reason="../shared/datasets/fox not present")
def test_fox_transforms_json_gives_the_source_poses(tmp_path: Path) -> None:
    meta = json.loads((DATASETS / "fox" / "transforms.json").read_text())
    imported = transforms_json.load(DATASETS / "fox", tmp_path)
    by_name = {Path(f["file_path"]).name: np.asarray(f["transform_matrix"]) for f in meta["frames"]}
    present = sorted(p.name for p in (DATASETS / "fox" / "images").iterdir() if p.suffix == ".jpg")
    assert [im.name for im in imported.images] == present
    assert imported.skipped == len(meta["frames"]) - len(present)
    for im in imported.images:
        c2w = by_name[im.name]
        np.testing.assert_allclose(im.center, c2w[:3, 3], atol=1e-6)
        np.testing.assert_allclose(im.R.T @ np.diag([1.0, -1.0, -1.0]), c2w[:3, :3], atol=1e-6)
    assert imported.cameras[0].model == "PINHOLE"
    assert cv2.imread(str(imported.image_dir / present[0])).shape == (1920, 1080, 3)


@pytest.mark.skipif(not (DATASETS / "fountain-P11").is_dir(), reason="../shared/datasets/fountain-P11 not present")
def test_fountain_camera_files_give_the_source_poses(tmp_path: Path) -> None:
    imported = strecha.load(DATASETS / "fountain-P11", tmp_path)
    assert len(imported.images) == 11 and imported.skipped == 0
    for im in imported.images:
        rows = [list(map(float, line.split())) for line in (DATASETS / "fountain-P11" / "gt_dense_cameras" / f"{im.name}.camera").read_text().splitlines() if line.strip()]
        np.testing.assert_allclose(im.R.T, np.array(rows[4:7]), atol=1e-6)
        np.testing.assert_allclose(im.center, np.array(rows[7]), atol=1e-6)
        cam = imported.cameras[im.camera]
        np.testing.assert_allclose([cam.fx, cam.fy, cam.cx, cam.cy], [rows[0][0], rows[1][1], rows[0][2], rows[1][2]])
