"""`langsurf colmap` through the CLI: bad input is one line and exit 2 with nothing written; reruns are cached."""

import dataclasses
import json
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest

from langsurf.errors import LangsurfError
from langsurf.formats import scene as scene_format
from langsurf.stages.colmap import ColmapConfig, run_colmap
from tests.helpers import make_transforms, write_images, write_strecha
from tests.helpers import langsurf


def contents(folder: Path) -> set[str]:
    return {p.relative_to(folder).as_posix() for p in folder.rglob("*")}


def expect_bad_input(monkeypatch, capsys, folder: Path, message: str, *options: str) -> None:
    before = contents(folder)
    code, _, err = langsurf(monkeypatch, capsys, "colmap", str(folder), "--quiet", *options)
    lines = err.strip().splitlines()
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], err
    assert contents(folder) == before  # nothing written, no workspace left behind


def test_folder_without_images(tmp_path, monkeypatch, capsys) -> None:
    (tmp_path / "images").mkdir()
    (tmp_path / "images" / "notes.txt").write_text("not a photo")
    expect_bad_input(monkeypatch, capsys, tmp_path, "no images")


def test_fewer_than_two_images(tmp_path, monkeypatch, capsys) -> None:
    write_images(tmp_path / "images", ["a.png"], 32, 24)
    expect_bad_input(monkeypatch, capsys, tmp_path, "at least two")


def test_zero_byte_image(tmp_path, monkeypatch, capsys) -> None:
    write_images(tmp_path / "images", ["a.png", "b.png"], 32, 24)
    (tmp_path / "images" / "c.jpg").write_bytes(b"")
    expect_bad_input(monkeypatch, capsys, tmp_path, "c.jpg: empty (zero-byte) image")


def test_unreadable_image(tmp_path, monkeypatch, capsys) -> None:
    write_images(tmp_path / "images", ["a.png", "b.png"], 32, 24)
    (tmp_path / "images" / "c.jpg").write_bytes(b"this is not a jpeg at all" * 10)
    expect_bad_input(monkeypatch, capsys, tmp_path, "c.jpg: not a readable image; remove or replace it")


def test_mixed_sizes_with_single_camera(tmp_path, monkeypatch, capsys) -> None:
    write_images(tmp_path / "images", ["a.png", "b.png"], 32, 24)
    write_images(tmp_path / "images", ["c.png"], 40, 30)
    expect_bad_input(monkeypatch, capsys, tmp_path, "different sizes", "--single-camera")


def test_transforms_json_with_missing_keys(tmp_path, monkeypatch, capsys) -> None:
    make_transforms(tmp_path, np.random.default_rng(0), 3)
    meta = json.loads((tmp_path / "transforms.json").read_text())
    del meta["frames"][1]["transform_matrix"]
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    expect_bad_input(monkeypatch, capsys, tmp_path, "frame 1 is missing key 'transform_matrix'")
    for key in ("fl_x", "frames"):
        make_transforms(tmp_path, np.random.default_rng(0), 3)
        meta = json.loads((tmp_path / "transforms.json").read_text())
        del meta[key]
        (tmp_path / "transforms.json").write_text(json.dumps(meta))
        expect_bad_input(monkeypatch, capsys, tmp_path, f"missing key '{key}'")


def test_sfm_that_registers_nothing(tmp_path, monkeypatch, capsys) -> None:
    write_images(tmp_path / "images", ["a.png", "b.png", "c.png"], 96, 72)  # independent noise: no geometry
    expect_bad_input(monkeypatch, capsys, tmp_path, "registered no images")


def test_unknown_option_values(tmp_path, monkeypatch, capsys) -> None:
    """The CLI refuses them with click's usage message, which names the choices; a Python caller gets the
    stage's LangsurfError."""
    write_images(tmp_path / "images", ["a.png", "b.png"], 32, 24)
    before = contents(tmp_path)
    for option, value in (("--matcher", "vocab"), ("--from", "nerf")):
        code, _, err = langsurf(monkeypatch, capsys, "colmap", str(tmp_path), "--quiet", option, value)
        assert code == 2 and f"Invalid value for '{option}'" in err and "'auto'" in err, err
    assert contents(tmp_path) == before
    with pytest.raises(LangsurfError, match="--matcher 'vocab' is not one of auto, exhaustive"):
        run_colmap(tmp_path, ColmapConfig(matcher="vocab"))


def test_existing_model_is_not_replaced_by_sfm_without_force(tmp_path, monkeypatch, capsys) -> None:
    write_strecha(tmp_path, np.random.default_rng(5), 2)
    (tmp_path / "sparse" / "0").mkdir(parents=True)
    for name in ("cameras.txt", "images.txt", "points3D.txt"):
        (tmp_path / "sparse" / "0" / name).write_text("")
    expect_bad_input(monkeypatch, capsys, tmp_path, "would replace", "--from", "photos")


def test_corrupt_or_truncated_scene_h5_is_rejected_on_reading(tmp_path, monkeypatch, capsys) -> None:
    write_strecha(tmp_path, np.random.default_rng(6), 3)
    code, out, err = langsurf(monkeypatch, capsys, "colmap", str(tmp_path), "--quiet", "--json")
    assert code == 0, err
    path = tmp_path / "scene.h5"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(LangsurfError, match="truncated"):
        scene_format.read(path)
    code, _, err = langsurf(monkeypatch, capsys, "info", str(path))
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    path.write_bytes(b"\0" * len(data))
    with pytest.raises(LangsurfError, match="not a readable HDF5"):
        scene_format.read(path)


def test_damaged_scene_h5_is_replaced_only_with_force(tmp_path, monkeypatch, capsys) -> None:
    write_strecha(tmp_path, np.random.default_rng(6), 3)
    path = tmp_path / "scene.h5"
    path.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    junk = path.read_bytes()
    expect_bad_input(
        monkeypatch, capsys, tmp_path,
        "scene.h5: existing file is not a valid scene.h5 (not a readable HDF5 file (OSError)); pass --force to replace it",
    )
    assert path.read_bytes() == junk
    code, out, err = langsurf(monkeypatch, capsys, "colmap", str(tmp_path), "--quiet", "--json", "--force")
    assert code == 0 and json.loads(out.strip().splitlines()[-1])["up_to_date"] is False, err
    assert len(scene_format.read(path).images) == 3
    # A valid scene.h5 of an unknown format version is refused the same way; a valid one is still up to date.
    code, out, _ = langsurf(monkeypatch, capsys, "colmap", str(tmp_path), "--quiet", "--json")
    assert code == 0 and json.loads(out.strip().splitlines()[-1])["up_to_date"] is True
    with h5py.File(path, "r+") as f:
        f.attrs["format_version"] = 99
    expect_bad_input(
        monkeypatch, capsys, tmp_path,
        "not a valid scene.h5 (langsurf.scene format version 99 is not supported by this langsurf (supported: 1)); pass --force",
    )


def test_scene_h5_that_is_a_folder_is_refused_even_with_force(tmp_path, monkeypatch, capsys) -> None:
    write_strecha(tmp_path, np.random.default_rng(6), 3)
    (tmp_path / "scene.h5").mkdir()
    (tmp_path / "scene.h5" / "keep.txt").write_text("user data")
    for extra in ([], ["--force"]):
        expect_bad_input(monkeypatch, capsys, tmp_path, "is a folder, not a scene.h5 file", *extra)
    assert (tmp_path / "scene.h5" / "keep.txt").read_text() == "user data"


def test_import_then_rerun_is_up_to_date_and_force_redoes(tmp_path, monkeypatch, capsys) -> None:
    """Strecha poses without points: the points come from triangulating SIFT matches with the known poses."""
    poses = write_strecha(tmp_path, np.random.default_rng(7), 3)
    code, out, err = langsurf(monkeypatch, capsys, "colmap", str(tmp_path), "--json")
    assert code == 0, err
    first = json.loads(out.strip().splitlines()[-1])
    assert (first["source"], first["images"], first["registered"], first["up_to_date"]) == ("strecha", 3, 3, False)
    assert {"images", "registered", "points", "mean_reprojection_error", "seconds"} <= first.keys()
    assert "extract features" in err  # progress lines on stderr
    scene = scene_format.read(tmp_path / "scene.h5")
    np.testing.assert_allclose(scene.images[0].R, poses[0][0], atol=1e-12)
    assert scene.provenance["options"]["source"] == "strecha"

    code, out, _ = langsurf(monkeypatch, capsys, "colmap", str(tmp_path), "--json", "--quiet")
    assert code == 0 and json.loads(out.strip().splitlines()[-1])["up_to_date"] is True
    code, out, _ = langsurf(monkeypatch, capsys, "colmap", str(tmp_path), "--json", "--quiet", "--force")
    assert code == 0 and json.loads(out.strip().splitlines()[-1])["up_to_date"] is False
    # A changed input (one image) makes the scene stale.
    cv2.imwrite(str(tmp_path / "images" / "0000.jpg"), np.full((48, 64, 3), 7, np.uint8))
    code, out, _ = langsurf(monkeypatch, capsys, "colmap", str(tmp_path), "--json", "--quiet")
    assert code == 0 and json.loads(out.strip().splitlines()[-1])["up_to_date"] is False
    # A scene.h5 without image digests (an older one) cannot be checked: it is remade, with digests.
    scene = scene_format.read(tmp_path / "scene.h5")
    undigested = dataclasses.replace(scene, images=[dataclasses.replace(im, sha256=None) for im in scene.images])
    scene_format.write(tmp_path / "scene.h5", undigested, scene.provenance["inputs"], scene.provenance["options"])
    code, out, _ = langsurf(monkeypatch, capsys, "colmap", str(tmp_path), "--json", "--quiet")
    assert code == 0 and json.loads(out.strip().splitlines()[-1])["up_to_date"] is False
    assert all(im.sha256 for im in scene_format.read(tmp_path / "scene.h5").images)


def test_model_with_implausible_focal_length_is_rejected(tmp_path) -> None:
    """Global SfM can 'register' an image with a 12 px focal length; such a model is refused."""
    from langsurf.importers.colmap_model import read_reconstruction
    from langsurf.stages.colmap import check_focal_lengths

    for focal, ok in ((5.0, False), (800.0, True), (20000.0, False)):
        model = tmp_path / f"f{focal:g}"
        model.mkdir()
        (model / "cameras.txt").write_text(f"1 SIMPLE_RADIAL 1000 700 {focal} 500 350 0\n")
        (model / "images.txt").write_text("1 1 0 0 0 0 0 0 1 a.jpg\n\n2 1 0 0 0 1 0 0 1 b.jpg\n\n")
        (model / "points3D.txt").write_text("")
        rec = read_reconstruction(model)
        if ok:
            check_focal_lengths(rec, tmp_path)
        else:
            with pytest.raises(LangsurfError, match="focal length"):
                check_focal_lengths(rec, tmp_path)


def test_transforms_json_with_malformed_matrix(tmp_path, monkeypatch, capsys) -> None:
    make_transforms(tmp_path, np.random.default_rng(0), 3)
    meta = json.loads((tmp_path / "transforms.json").read_text())
    meta["frames"][2]["transform_matrix"] = [[1, 0, 0], [0, 1]]
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    expect_bad_input(monkeypatch, capsys, tmp_path, "frame 2 has a malformed number or matrix")


def test_ctrl_c_says_nothing_was_written(tmp_path, monkeypatch, capsys) -> None:
    from langsurf.stages import colmap as colmap_stage

    make_transforms(tmp_path, np.random.default_rng(0), 3)
    before = contents(tmp_path)

    def ctrl_c(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(colmap_stage, "_read_sizes", ctrl_c)
    code, _, err = langsurf(monkeypatch, capsys, "colmap", str(tmp_path), "--quiet")
    assert code == 130
    assert err.strip() == f"interrupted: colmap stopped before the end: {tmp_path / 'scene.h5'} was not written (there is none yet); run the same command again"
    assert contents(tmp_path) == before
