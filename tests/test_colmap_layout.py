"""`langsurf colmap` leaves DATA/undistorted/{images,sparse/0} as graphdeco's convert.py does, for every source."""

import shutil
from pathlib import Path

import numpy as np

from langsurf.formats import scene as scene_format
from langsurf.stages.colmap import ColmapConfig, run_colmap
from tests.graphdeco_reader import assert_matches_scene
from tests.helpers import write_images, write_strecha


def test_imported_poses_leave_a_graphdeco_model(tmp_path: Path) -> None:
    write_strecha(tmp_path, np.random.default_rng(7), 3)
    first = run_colmap(tmp_path, ColmapConfig())
    scene = scene_format.read(tmp_path / "scene.h5")
    assert scene.image_dir == "images"  # pinhole: scene.h5 reads the photos themselves
    assert_matches_scene(tmp_path / "undistorted", scene)
    for im in scene.images:
        assert (tmp_path / "undistorted/images" / im.name).read_bytes() == (tmp_path / "images" / im.name).read_bytes()
    assert not (tmp_path / "sparse").exists()  # DATA/sparse/0 is left to the user's own models

    rerun = run_colmap(tmp_path, ColmapConfig())
    assert rerun.up_to_date
    np.testing.assert_equal(rerun.mean_reprojection_error, first.mean_reprojection_error)  # the recorded figure, not another
    shutil.rmtree(tmp_path / "undistorted")
    again = run_colmap(tmp_path, ColmapConfig())
    assert not again.up_to_date
    assert_matches_scene(tmp_path / "undistorted", scene_format.read(tmp_path / "scene.h5"))


def test_distorted_colmap_model_is_undistorted_into_sparse_0(tmp_path: Path) -> None:
    model = tmp_path / "sparse" / "0"
    model.mkdir(parents=True)
    (model / "cameras.txt").write_text("1 SIMPLE_RADIAL 64 48 60 32 24 0.05\n")
    rng = np.random.default_rng(3)
    (model / "images.txt").write_text("".join(f"{i + 1} 1 0 0 0 {i * 0.5} 0 0 1 im{i}.png\n\n" for i in range(3)))
    (model / "points3D.txt").write_text("".join(f"{k + 1} {x} {y} {z} 10 20 30 0.5\n" for k, (x, y, z) in enumerate(rng.normal(size=(4, 3)) + [0, 0, 5])))
    write_images(tmp_path / "images", [f"im{i}.png" for i in range(3)], 64, 48)
    assert np.isnan(run_colmap(tmp_path, ColmapConfig()).mean_reprojection_error)  # no tracks: unknown, on every run
    assert np.isnan(run_colmap(tmp_path, ColmapConfig()).mean_reprojection_error)
    scene = scene_format.read(tmp_path / "scene.h5")
    assert scene.image_dir == "undistorted/images"
    assert_matches_scene(tmp_path / "undistorted", scene)
    assert sorted(p.name for p in (tmp_path / "undistorted/sparse").iterdir()) == ["0"]
