"""SfM registers every view of a synthetic scene: the textures are rich enough (pycolmap, true model removed)."""

from pathlib import Path

import numpy as np
import pycolmap
import pytest

from langsurf.synth import SynthConfig, generate

VIEWS = 8


@pytest.mark.slow  # ~8 CPU seconds; tests/test_colmap_sfm.py runs SfM on a synthetic scene by default
def test_pycolmap_registers_every_view(tmp_path: Path) -> None:
    result = generate(tmp_path / "scene", SynthConfig(seed=1, views=VIEWS, arc=120.0))
    images = result.out_dir / "images"
    db = tmp_path / "database.db"
    pycolmap.extract_features(db, images, camera_mode=pycolmap.CameraMode.SINGLE, device=pycolmap.Device.cpu)
    pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
    models = pycolmap.incremental_mapping(db, images, tmp_path / "sparse")
    best = max(models.values(), key=lambda r: r.num_reg_images())
    assert best.num_reg_images() == VIEWS
    assert best.compute_mean_reprojection_error() < 1.0
    # the recovered centres match the true ones after a similarity transform
    truth = pycolmap.Reconstruction(str(result.out_dir / "sparse/0"))
    true_centre = {im.name: im.projection_center() for im in truth.images.values()}
    est = np.array([im.projection_center() for im in best.images.values()])
    gt = np.array([true_centre[im.name] for im in best.images.values()])
    sim = pycolmap.estimate_sim3d(est, gt)
    err = np.linalg.norm(np.array([sim * p for p in est]) - gt, axis=1)
    assert err.max() < 0.01 * np.linalg.norm(np.ptp(gt, axis=0))
