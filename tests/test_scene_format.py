from pathlib import Path

import numpy as np
import pytest

from langsurf.errors import LangsurfError
from langsurf.formats import scene as scene_format
from tests.helpers import make_scene


def test_round_trip(tmp_path: Path) -> None:
    s = make_scene()
    path = tmp_path / "scene.h5"
    scene_format.write(path, s, inputs={"images": "abc"}, options={"matcher": "exhaustive"})
    r = scene_format.read(path)
    assert [i.name for i in r.images] == [i.name for i in s.images]
    for a, b in zip(r.images, s.images):
        np.testing.assert_array_equal(a.R, b.R)
        np.testing.assert_array_equal(a.t, b.t)
    np.testing.assert_array_equal(r.points_xyz, s.points_xyz)
    np.testing.assert_array_equal(r.points_rgb, s.points_rgb)
    assert r.cameras[0] .fx == 50.0 and r.cameras[0].fy == 51.0
    assert r.scale == pytest.approx(s.scale)
    assert r.provenance["options"] == {"matcher": "exhaustive"}
    assert r.provenance["inputs"] == {"images": "abc"}


def test_normalization_puts_cameras_in_unit_sphere() -> None:
    s = make_scene(n=8)
    centers = np.stack([i.center for i in s.images])
    radii = np.linalg.norm((centers - s.center) * s.scale, axis=1)
    assert radii.max() == pytest.approx(1 / 1.1)


def test_invalid_scene_is_not_written(tmp_path: Path) -> None:
    s = make_scene()
    s.images[0].R = s.images[0].R * 2.0
    with pytest.raises(LangsurfError, match="not a rotation"):
        scene_format.write(tmp_path / "scene.h5", s)
    assert not any(tmp_path.iterdir())


def test_truncated_file_is_rejected(tmp_path: Path) -> None:
    path = tmp_path / "scene.h5"
    scene_format.write(path, make_scene(points=5000))
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(LangsurfError, match="scene.h5"):
        scene_format.read(path)


def test_missing_dataset_is_rejected(tmp_path: Path) -> None:
    import h5py

    path = tmp_path / "scene.h5"
    scene_format.write(path, make_scene())
    with h5py.File(path, "a") as f:
        del f["images/R"]
    with pytest.raises(LangsurfError, match="corrupt"):
        scene_format.read(path)


def test_image_digests_are_optional_and_checked(tmp_path: Path) -> None:
    import h5py

    s = make_scene(n=3)
    s.images[0].sha256, s.images[1].sha256 = "a" * 64, "b" * 64  # image 2: unknown
    path = tmp_path / "scene.h5"
    scene_format.write(path, s)
    r = scene_format.read(path)
    assert [i.sha256 for i in r.images] == ["a" * 64, "b" * 64, None]
    scene_format.check_image_digests(r, path, {"img_0.png": "a" * 64, "img_2.png": "c" * 64})  # unknown: not checked
    with pytest.raises(LangsurfError, match=r"image images/img_1.png is not what this scene.h5 was made from.*rerun `langsurf colmap"):
        scene_format.check_image_digests(r, path, {"img_0.png": "a" * 64, "img_1.png": "c" * 64})
    # A file from before digests (no images/sha256) reads as before and is never checked.
    with h5py.File(path, "a") as f:
        del f["images/sha256"]
    old = scene_format.read(path)
    assert all(i.sha256 is None for i in old.images)
    scene_format.check_image_digests(old, path, {"img_0.png": "c" * 64})
    # Without any known digest the writer adds no dataset; a digest list of the wrong length is corrupt.
    scene_format.write(path, make_scene(n=3))
    with h5py.File(path, "a") as f:
        assert "sha256" not in f["images"]
        f["images/sha256"] = np.array(["a" * 64], dtype=h5py.string_dtype())
    with pytest.raises(LangsurfError, match="corrupt.*1 image digests for 3 images"):
        scene_format.read(path)
    s.images[2].sha256 = "not hex"
    with pytest.raises(LangsurfError, match="img_2.png digest is not a hex sha256"):
        scene_format.write(path, s)
