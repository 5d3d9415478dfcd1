"""nerfstudio transforms.json keys (applied_transform, ply_file_path, mask_path, RGBA) and Blender scenes."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from langsurf.formats import gaussians as ply_format
from langsurf.formats import scene as scene_format
from langsurf.stages.colmap import ColmapConfig, run_colmap
from tests.helpers import rotation, write_images


def colmap_model(rng: np.random.Generator, n: int) -> tuple[list[tuple[np.ndarray, np.ndarray]], np.ndarray, np.ndarray]:
    """World-to-camera poses (R, t) of a COLMAP model looking at points around the origin, the points and colours."""
    poses = []
    for _ in range(n):
        R = rotation(rng)
        centre = rng.normal(size=3) * 2 + [5.0, -3.0, 1.0]
        poses.append((R, -R @ centre))
    return poses, rng.normal(size=(40, 3)), rng.integers(0, 255, (40, 3)).astype(np.uint8)


def nerfstudio_json(poses: list[tuple[np.ndarray, np.ndarray]], applied: np.ndarray, fx: float) -> dict:
    """What nerfstudio's `colmap_to_json` writes for these poses (its lines, re-typed here): c2w with its y/z axes
    negated (OpenCV -> OpenGL), then the applied transform on the world side."""
    frames = []
    for i, (R, t) in enumerate(poses):
        w2c = np.eye(4)
        w2c[:3, :3], w2c[:3, 3] = R, t
        c2w = np.linalg.inv(w2c)
        c2w[0:3, 1:3] *= -1
        a = np.eye(4)
        a[:3] = applied
        frames.append({"file_path": f"images/frame_{i:05d}.png", "transform_matrix": (a @ c2w).tolist(), "colmap_im_id": i + 1})
    return {"w": 64, "h": 48, "fl_x": fx, "fl_y": fx, "cx": 32.0, "cy": 24.0, "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
            "camera_model": "OPENCV", "frames": frames, "applied_transform": applied.tolist(), "ply_file_path": "sparse_pc.ply"}


def nerfstudio_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray, applied: np.ndarray) -> None:
    """nerfstudio's `create_ply_from_colmap`: the points moved by applied_transform, as ASCII."""
    moved = xyz @ applied[:3, :3].T + applied[:3, 3]
    rows = "".join(f"{p[0]:.10f} {p[1]:.10f} {p[2]:.10f} {c[0]} {c[1]} {c[2]}\n" for p, c in zip(moved, rgb))
    path.write_text(f"ply\nformat ascii 1.0\nelement vertex {len(xyz)}\nproperty float x\nproperty float y\nproperty float z\n"
                    f"property uint8 red\nproperty uint8 green\nproperty uint8 blue\nend_header\n{rows}")


NERFSTUDIO_APPLIED = np.eye(4)[:3][[0, 2, 1]] * np.array([[1.0], [1.0], [-1.0]])  # colmap_to_json's default


@pytest.mark.parametrize("applied", [NERFSTUDIO_APPLIED, np.hstack([rotation(np.random.default_rng(5)), [[5.0], [0.0], [-2.0]]])])
def test_applied_transform_and_ply_points_give_the_colmap_frame(tmp_path: Path, applied: np.ndarray) -> None:
    poses, xyz, rgb = colmap_model(np.random.default_rng(2), 4)
    (tmp_path / "transforms.json").write_text(json.dumps(nerfstudio_json(poses, applied, 60.0)))
    nerfstudio_ply(tmp_path / "sparse_pc.ply", xyz, rgb, applied)
    write_images(tmp_path / "images", [f"frame_{i:05d}.png" for i in range(4)], 64, 48)
    result = run_colmap(tmp_path, ColmapConfig())
    assert (result.source, result.points) == ("transforms", 40)  # read, not triangulated again
    scene = scene_format.read(tmp_path / "scene.h5")
    for im, (R, t) in zip(scene.images, poses):
        np.testing.assert_allclose(im.center, -R.T @ t, atol=1e-6)
        np.testing.assert_allclose(im.R, R, atol=1e-9)
    np.testing.assert_allclose(scene.points_xyz, xyz, atol=1e-6)  # ASCII rounds to 1e-10; float32 to ~1e-7 relative
    np.testing.assert_array_equal(scene.points_rgb, rgb)


def test_non_rigid_applied_transform_is_refused(tmp_path: Path) -> None:
    from langsurf.errors import LangsurfError

    poses, xyz, rgb = colmap_model(np.random.default_rng(2), 2)
    meta = nerfstudio_json(poses, 2 * NERFSTUDIO_APPLIED, 60.0)
    del meta["ply_file_path"]
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    write_images(tmp_path / "images", [f"frame_{i:05d}.png" for i in range(2)], 64, 48)
    with pytest.raises(LangsurfError, match="applied_transform is not a rotation and translation"):
        run_colmap(tmp_path, ColmapConfig())


def blender_scene(root: Path, synth: Path) -> np.ndarray:
    """A Blender / NeRF-synthetic folder (transforms_train.json, camera_angle_x, RGBA ./train/r_i.png) made from a
    synthetic scene's true COLMAP model; the alpha is 0 on a 6 px border whose colour is noise. Returns the centres."""
    from langsurf.importers import colmap_model as colmap_importer

    rec = colmap_importer.read_reconstruction(synth / "sparse/0")
    cameras, images, _, _, _ = colmap_importer.convert(rec)
    cam = cameras[0]
    (root / "train").mkdir(parents=True)
    frames, centres = [], []
    for i, im in enumerate(images):
        bgr = cv2.imread(str(synth / "images" / im.name), cv2.IMREAD_COLOR)
        alpha = np.zeros(bgr.shape[:2], np.uint8)
        alpha[6:-6, 6:-6] = 255
        bgr[alpha == 0] = np.random.default_rng(i).integers(0, 255, (int((alpha == 0).sum()), 3))
        cv2.imwrite(str(root / "train" / f"r_{i}.png"), np.dstack([bgr, alpha]))
        c2w = np.eye(4)
        c2w[:3, :3], c2w[:3, 3] = im.R.T, im.center
        c2w[:3, 1:3] *= -1
        frames.append({"file_path": f"./train/r_{i}", "rotation": 0.0, "transform_matrix": c2w.tolist()})
        centres.append(im.center)
    angle = 2 * np.arctan(cam.width / (2 * cam.fx))
    (root / "transforms_train.json").write_text(json.dumps({"camera_angle_x": angle, "frames": frames}))
    (root / "transforms_test.json").write_text(json.dumps({"camera_angle_x": angle, "frames": frames[:2]}))
    return np.array(centres)


@pytest.fixture(scope="module")
def blender(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, np.ndarray]:
    from langsurf.synth import SynthConfig, generate

    synth = tmp_path_factory.mktemp("synth")
    generate(synth, SynthConfig(views=8, width=160, height=120))
    root = tmp_path_factory.mktemp("blender")
    return root, blender_scene(root, synth)


def test_blender_scene_imports_with_alpha_composited(blender: tuple[Path, np.ndarray]) -> None:
    root, centres = blender
    result = run_colmap(root, ColmapConfig())
    assert (result.source, result.registered) == ("transforms", 8) and result.points > 0  # triangulated: few at this size
    assert result.notes == ["transforms_train.json: the alpha of 8 images is composited onto black (train with --background black)",
                            "transforms_test.json not imported: the scene is transforms_train.json's frames (hold views out with train --eval-split)"]
    scene = scene_format.read(root / "scene.h5")
    np.testing.assert_allclose(np.array([im.center for im in scene.images]), centres[np.argsort([f"r_{i}" for i in range(8)])], atol=1e-6)
    assert scene.image_dir == "undistorted/images"
    img = cv2.imread(str(scene.image_path(root, 0)), cv2.IMREAD_UNCHANGED)
    assert img.shape == (120, 160, 3) and img[:6].max() == 0 and img[10:-10, 10:-10].max() > 0


@pytest.mark.slow
def test_blender_scene_trains(blender: tuple[Path, np.ndarray]) -> None:
    from langsurf.stages.train import TrainConfig, TrainPaths, run_train

    root, _ = blender
    run_colmap(root, ColmapConfig())
    result = run_train(TrainPaths(root / "scene.h5", root / "stage1.ply"), TrainConfig(iterations=30, backend="torch", save_every=0), force=True)
    # A smoke test: 30 iterations from a handful of triangulated points say nothing about quality.
    assert (result.iterations, result.train_views, result.width, result.height) == (30, 7, 160, 120)
    assert np.isfinite(result.train_psnr) and len(ply_format.read(root / "stage1.ply")) == result.gaussians > 0


def test_masks_are_reported_unused(tmp_path: Path) -> None:
    poses, xyz, rgb = colmap_model(np.random.default_rng(2), 3)
    meta = nerfstudio_json(poses, NERFSTUDIO_APPLIED, 60.0)
    for i, frame in enumerate(meta["frames"]):
        frame["mask_path"] = f"masks/frame_{i:05d}.png"
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    nerfstudio_ply(tmp_path / "sparse_pc.ply", xyz, rgb, NERFSTUDIO_APPLIED)
    write_images(tmp_path / "images", [f"frame_{i:05d}.png" for i in range(3)], 64, 48)
    result = run_colmap(tmp_path, ColmapConfig())
    assert result.notes == ["transforms.json: mask_path of 3 frames is not used: every pixel is trained on"]
