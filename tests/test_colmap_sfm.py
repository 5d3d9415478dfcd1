"""One real SfM run: `langsurf colmap` on a small synthetic scene (its true model removed) registers every view."""

import shutil
from pathlib import Path

import numpy as np
import pytest

from langsurf.formats import scene as scene_format
from langsurf.stages.colmap import ColmapConfig, run_colmap
from langsurf.synth import SynthConfig, generate
from tests.graphdeco_reader import assert_matches_scene

VIEWS = 12


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("synth")
    generate(out, SynthConfig(views=VIEWS, width=320, height=240))
    return out


def umeyama(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """src [N, 3] mapped onto dst by the least-squares similarity."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    u, sig, vt = np.linalg.svd((dst - mu_d).T @ (src - mu_s))
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    R = u @ d @ vt
    s = np.trace(np.diag(sig) @ d) / ((src - mu_s) ** 2).sum()
    return (s * (R @ (src - mu_s).T)).T + mu_d


def test_synthetic_true_model_imports_unchanged(synthetic: Path, tmp_path: Path) -> None:
    data = tmp_path / "scene"
    shutil.copytree(synthetic, data)
    result = run_colmap(data, ColmapConfig())
    assert (result.source, result.registered, result.skipped) == ("colmap", VIEWS, 0)
    scene = scene_format.read(data / "scene.h5")
    rows = [line.split() for line in (synthetic / "sparse/0/images.txt").read_text().splitlines() if line.strip() and not line.startswith("#")]
    assert [im.name for im in scene.images] == sorted(r[9] for r in rows)
    by_name = {r[9]: np.array(r[5:8], dtype=float) for r in rows}
    for im in scene.images:
        np.testing.assert_allclose(im.t, by_name[im.name], atol=1e-12)


def test_sfm_registers_every_synthetic_view(synthetic: Path, tmp_path: Path) -> None:
    data = tmp_path / "scene"
    shutil.copytree(synthetic, data)
    truth = run_colmap(data, ColmapConfig(source="colmap"))  # the true poses, to compare with
    true_scene = scene_format.read(truth.scene_path)
    shutil.rmtree(data / "sparse")

    result = run_colmap(data, ColmapConfig())
    assert (result.source, result.images, result.registered) == ("photos", VIEWS, VIEWS)
    assert result.points > 100 and result.mean_reprojection_error < 1.0
    assert (data / "sparse/0/cameras.bin").is_file() and (data / "sparse/0/images.bin").is_file()
    scene = scene_format.read(data / "scene.h5")
    assert scene.image_dir == "undistorted/images"
    assert all(c.model == "PINHOLE" for c in scene.cameras)
    assert_matches_scene(data / "undistorted", scene)  # graphdeco's `train.py -s DATA/undistorted` reads it
    assert all(scene.image_path(data, i).is_file() for i in range(len(scene.images)))
    true_centres = {im.name: im.center for im in true_scene.images}
    est = np.array([im.center for im in scene.images])
    gt = np.array([true_centres[im.name] for im in scene.images])
    err = np.linalg.norm(umeyama(est, gt) - gt, axis=1)
    assert np.median(err) < 0.005 * np.linalg.norm(np.ptp(gt, axis=0))

    again = run_colmap(data, ColmapConfig())
    assert again.up_to_date and again.source == "photos" and again.registered == VIEWS
