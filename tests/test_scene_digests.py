"""scene.h5 records each image's sha256 at `langsurf colmap` time; stages that read the photos refuse one whose
bytes changed since (one line, exit 2), through the CLI on a tiny scene imported from a COLMAP text model."""

import json
import shutil
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from langsurf.formats import scene as scene_format
from langsurf.formats.common import file_digest
from tests.helpers import langsurf
from tests.helpers import make_transforms
from tests.scenes import make_tiny_scene

TRAIN = ["train", "--iterations", "2", "--backend", "torch", "--save-every", "0", "--quiet"]


def write_colmap_text(root: Path, scene: scene_format.Scene) -> None:
    """root/sparse/0 as a COLMAP text model of `scene` (pinhole cameras, points with empty tracks)."""
    model = root / "sparse" / "0"
    model.mkdir(parents=True)
    (model / "cameras.txt").write_text(
        "".join(f"{k + 1} PINHOLE {c.width} {c.height} {c.fx!r} {c.fy!r} {c.cx!r} {c.cy!r}\n" for k, c in enumerate(scene.cameras))
    )
    lines = []
    for i, im in enumerate(scene.images):
        qx, qy, qz, qw = pycolmap.Rotation3d(im.R).quat
        lines.append(" ".join([str(i + 1), *(repr(float(v)) for v in (qw, qx, qy, qz, *im.t)), str(im.camera + 1), im.name]) + "\n")
    (model / "images.txt").write_text("\n".join(lines) + "\n")
    (model / "points3D.txt").write_text("".join(
        f"{k + 1} {' '.join(map(repr, map(float, p)))} {' '.join(map(str, c))} 0.5\n" for k, (p, c) in enumerate(zip(scene.points_xyz, scene.points_rgb))
    ))


def make_imported(root: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> Path:
    """A tiny scene whose scene.h5 comes from `langsurf colmap` (so it records digests); returns root."""
    make_tiny_scene(root, views=4)
    write_colmap_text(root, scene_format.read(root / "scene.h5"))
    (root / "scene.h5").unlink()
    code, _, err = langsurf(monkeypatch, capsys, "colmap", str(root), "--from", "colmap", "--quiet")
    assert code == 0, err
    return root


def error_line(code: int, err: str) -> str:
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1, (code, err)
    return lines[0]


def test_colmap_records_the_digest_of_every_image(tmp_path, monkeypatch, capsys) -> None:
    root = make_imported(tmp_path, monkeypatch, capsys)
    scene = scene_format.read(root / "scene.h5")
    assert scene.image_dir == "images" and len(scene.images) == 4
    assert [im.sha256 for im in scene.images] == [file_digest(root / "images" / im.name) for im in scene.images]


def test_train_and_render_refuse_an_image_replaced_after_colmap(tmp_path, monkeypatch, capsys) -> None:
    root = make_imported(tmp_path / "s", monkeypatch, capsys)
    code, _, err = langsurf(monkeypatch, capsys, *TRAIN, str(root))
    assert code == 0, err  # untouched: trains
    # Another photo of the same size under the same name: the names and sizes still match scene.h5.
    shutil.copy(root / "images" / "v01.png", root / "images" / "v02.png")
    line = error_line(*langsurf(monkeypatch, capsys, *TRAIN, "--force", str(root))[::2])
    assert "images/v02.png is not what this scene.h5 was made from" in line and f"rerun `langsurf colmap {root}`" in line
    assert "v01.png" not in line
    line = error_line(*langsurf(monkeypatch, capsys, "render", str(root), "--out", str(tmp_path / "r"), "--quiet")[::2])
    assert "images/v02.png is not what" in line
    line = error_line(*langsurf(monkeypatch, capsys, "extract-hcam", str(root), "--quiet")[::2])
    assert "images/v02.png is not what" in line and not (root / "hcam.h5").exists()
    # The fix the message names: colmap sees the changed input, records the new digest, and train runs again.
    code, _, err = langsurf(monkeypatch, capsys, "colmap", str(root), "--quiet")
    assert code == 0, err
    code, _, err = langsurf(monkeypatch, capsys, *TRAIN, "--force", str(root))
    assert code == 0, err


def test_scene_without_digests_is_not_checked(tmp_path, monkeypatch, capsys) -> None:
    root = make_tiny_scene(tmp_path, views=4)  # scene.h5 written directly, as before digests existed
    assert all(im.sha256 is None for im in scene_format.read(root / "scene.h5").images)
    shutil.copy(root / "images" / "v01.png", root / "images" / "v02.png")
    code, _, err = langsurf(monkeypatch, capsys, *TRAIN, str(root))
    assert code == 0, err


def test_undistorted_copies_are_digested_and_a_changed_copy_is_redone(tmp_path, monkeypatch, capsys) -> None:
    """With lens distortion scene.h5 points to DATA/undistorted/images: the digests are of those copies, and a
    rerun of colmap (the fix the error names) rewrites a changed copy although the source photos are unchanged."""
    make_transforms(tmp_path, np.random.default_rng(3), 3, {"k1": -0.2, "k2": 0.05})
    code, _, err = langsurf(monkeypatch, capsys, "colmap", str(tmp_path), "--quiet")
    assert code == 0, err
    scene = scene_format.read(tmp_path / "scene.h5")
    assert scene.image_dir == "undistorted/images"
    copies = [tmp_path / "undistorted" / "images" / im.name for im in scene.images]
    assert [im.sha256 for im in scene.images] == [file_digest(p) for p in copies]
    good = copies[1].read_bytes()
    shutil.copy(copies[0], copies[1])
    line = error_line(*langsurf(monkeypatch, capsys, "extract-hcam", str(tmp_path), "--quiet")[::2])
    assert "undistorted/images/f01.png is not what" in line
    code, out, err = langsurf(monkeypatch, capsys, "colmap", str(tmp_path), "--quiet", "--json")
    assert code == 0 and json.loads(out.strip().splitlines()[-1])["up_to_date"] is False, err
    assert copies[1].read_bytes() == good
