"""`langsurf query` (2D, from hcam.h5) on a tiny synthetic scene: the mask of a colour against the ground truth,
the PNGs and summaries, the output folder rules and bad input (one line, exit 2, nothing written)."""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from langsurf.cli.main import app
from langsurf.errors import LangsurfError
from langsurf.models import relevancy as rel
from langsurf.stages.colmap import ColmapConfig, run_colmap
from langsurf.stages.extract_hcam import ExtractHcamConfig, run_extract_hcam
from langsurf.stages.evaluate import EvaluateConfig, EvaluatePaths, polygon_mask, read_label_file, run_evaluate
from langsurf.stages.query import QueryConfig, QueryPaths, run_query
from langsurf.synth import SynthConfig, generate

W, H = 160, 120


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    data = tmp_path_factory.mktemp("synth") / "scene"
    generate(data, SynthConfig(seed=0, views=3, width=W, height=H, supersample=1))
    run_colmap(data, ColmapConfig(source="colmap"))
    run_extract_hcam(data, ExtractHcamConfig())
    return data


def _categories(data: Path) -> list[str]:
    return json.loads((data / "gt" / "scene.json").read_text())["categories"]


def _gt_category(data: Path, view: str) -> np.ndarray:
    return np.load(data / "gt" / "category" / f"{Path(view).stem}.npy")


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "langsurf.cli.main", *args], capture_output=True, text=True, timeout=120)


def test_query_masks_the_colour(scene: Path, tmp_path: Path) -> None:
    categories = _categories(scene)
    areas = [(_gt_category(scene, "view_000.png") == k).sum() for k in range(len(categories))]
    k = int(np.argmax(areas))  # the colour with the most pixels in view 0
    out = tmp_path / "heat"
    result = CliRunner().invoke(app, ["query", str(scene), "--text", categories[k], "--heatmaps", str(out), "--views", "all", "--json", "-q"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    assert summary["views"] == 3 and summary["text"] == categories[k] and summary["max_relevancy"] > 0.5
    assert [r["view"] for r in summary["per_view"]] == ["view_000.png", "view_001.png", "view_002.png"]
    assert [r["split"] for r in summary["per_view"]] == ["test", "train", "train"]  # every 8th view is a test view
    with open(out / "query.csv") as f:
        assert [r["view"] for r in csv.DictReader(f)] == ["view_000.png", "view_001.png", "view_002.png"]
    for row in summary["per_view"]:
        stem = Path(row["view"]).stem
        for kind in ("heatmap", "mask", "overlay"):
            png = cv2.imread(str(out / f"{stem}_{kind}.png"))
            assert png is not None and png.shape == (H, W, 3), kind
        mask = cv2.imread(str(out / f"{stem}_mask.png"), cv2.IMREAD_GRAYSCALE) > 127
        gt = _gt_category(scene, row["view"]) == k
        assert row["mask_pixels"] == mask.sum()
        precision = (mask & gt).sum() / max(mask.sum(), 1)
        # chance: a mask placed at random is inside the colour's pixels with probability gt.mean()
        assert rel.iou(mask, gt) >= 0.5 and precision >= 0.8 and precision >= 3 * gt.mean(), (row, gt.mean())
    assert not list(out.glob(".*.tmp"))


def test_fixed_level_and_test_views(scene: Path, tmp_path: Path) -> None:
    paths = QueryPaths(scene / "scene.h5", scene / "hcam.h5", tmp_path / "q")
    r = run_query(paths, QueryConfig(text=_categories(scene)[0], level="s"))
    assert [(row["view"], row["split"], row["level"]) for row in r.rows] == [("view_000.png", "test", "s")]
    assert r.levels == {"s": 1}
    r2 = run_query(paths, QueryConfig(text=_categories(scene)[0], views="view_002.png,1", level="l"))
    assert [row["view"] for row in r2.rows] == ["view_002.png", "view_001.png"]
    # a rerun into the folder of an earlier query replaces its outputs: the view-0 PNGs of the first run go
    names = sorted(p.name for p in (tmp_path / "q").iterdir())
    assert names == sorted(["query.csv", "query.json"] + [f"view_00{i}_{k}.png" for i in (1, 2) for k in ("heatmap", "mask", "overlay")])
    with pytest.raises(LangsurfError, match="--level 'x': must be auto, max, s, m, l"):
        run_query(paths, QueryConfig(text="red", level="x"))
    langsplat = run_query(paths, QueryConfig(text=_categories(scene)[0], level="max", force=True))  # LangSplat's rule
    assert langsplat.rows[0]["level"] in ("s", "m", "l")
    with pytest.raises(LangsurfError, match="--views: '9' is neither"):
        run_query(paths, QueryConfig(text="red", views="9"))


def test_unknown_word_is_one_line_and_writes_nothing(scene: Path, tmp_path: Path) -> None:
    r = _cli("query", str(scene), "--text", "xyzzy", "--heatmaps", str(tmp_path / "q"))
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "'xyzzy'" in r.stderr and "red" in r.stderr
    assert not (tmp_path / "q").exists()


def test_3d_answer_needs_stage_2(scene: Path, tmp_path: Path) -> None:
    r = _cli("query", str(scene), "--text", "red", "--out", str(tmp_path / "pc.ply"), "--heatmaps", str(tmp_path / "q"))
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0
    assert "train" in r.stderr and "--stage 2" in r.stderr
    assert not (tmp_path / "pc.ply").exists() and not (tmp_path / "q").exists()


def test_bad_input(scene: Path, tmp_path: Path) -> None:
    def fails(match: str, text: str = "red", **paths: Path) -> None:
        p = QueryPaths(paths.get("scene", scene / "scene.h5"), paths.get("hcam", scene / "hcam.h5"), tmp_path / "q")
        with pytest.raises(LangsurfError, match=match):
            run_query(p, QueryConfig(text=text))
        assert not (tmp_path / "q").exists()

    fails("--text is empty", text="  ")
    fails("nope.h5: not found; run `langsurf extract-hcam", hcam=tmp_path / "nope.h5")
    # a copy of the scene with one image changed: scene.h5 is refused first, then (after colmap) hcam.h5
    other = tmp_path / "other"
    shutil.copytree(scene, other, ignore=shutil.ignore_patterns("gt"))
    img = cv2.imread(str(other / "images" / "view_001.png"))
    cv2.imwrite(str(other / "images" / "view_001.png"), 255 - img)
    fails("images/view_001.png is not what this scene.h5 was made from.*rerun `langsurf colmap", scene=other / "scene.h5", hcam=other / "hcam.h5")
    run_colmap(other, ColmapConfig(source="colmap"))  # scene.h5 now matches the images; hcam.h5 still does not
    fails("other images.*changed view_001.png.*extract-hcam --force", scene=other / "scene.h5", hcam=other / "hcam.h5")
    # an encoder backend that cannot be loaded here
    shutil.copy(scene / "hcam.h5", tmp_path / "onnx.h5")
    with h5py.File(tmp_path / "onnx.h5", "r+") as f:
        f.attrs["encoder"] = "onnx:/nonexistent/clip"
    fails("made with the encoder 'onnx:/nonexistent/clip', which cannot be loaded", hcam=tmp_path / "onnx.h5")


def test_foreign_folder_needs_force(scene: Path, tmp_path: Path) -> None:
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    paths = QueryPaths(scene / "scene.h5", scene / "hcam.h5", out)
    with pytest.raises(LangsurfError, match="not query outputs \\(notes.txt\\).*--force"):
        run_query(paths, QueryConfig(text="red"))
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    run_query(paths, QueryConfig(text="red", force=True))
    assert (out / "notes.txt").read_text() == "keep me" and (out / "view_000_mask.png").is_file()


def test_help_lists_query() -> None:
    result = CliRunner().invoke(app, ["--help"])
    assert result.exit_code == 0 and "query" in result.stdout


def test_evaluate_2d_reads_the_lerf_labels_and_scores_the_query_masks(scene: Path, tmp_path: Path) -> None:
    labels = sorted((scene / "gt" / "labels").glob("*.json"))
    result = run_evaluate(EvaluatePaths(scene, labels=scene / "gt" / "labels"), EvaluateConfig())
    name, w, h, cats = read_label_file(labels[0])
    rows = {r["query"]: r for r in result.rows}
    assert set(rows) == set(cats) and all(r["views"] == len(labels) for r in rows.values())
    text = max(cats, key=lambda c: cats[c][0].sum())
    run_query(QueryPaths(scene / "scene.h5", scene / "hcam.h5", tmp_path / "q"), QueryConfig(text=text, views="all"))
    mask = cv2.imread(str(tmp_path / "q" / f"{Path(name).stem}_mask.png"), cv2.IMREAD_GRAYSCALE) > 127
    assert mask.shape == (h, w) and len(labels) == 1
    assert rows[text]["miou"] == pytest.approx(rel.iou(mask, cats[text][0])) and rows[text]["miou"] > 0.5
    assert 0.0 <= result.overall["loc_acc"] <= 1.0 and rows[text]["loc_acc"] == 1.0
    assert polygon_mask(json.loads(labels[0].read_text())["objects"][0]["segmentation"], w, h).any()


def test_ctrl_c_says_which_views_are_kept(scene: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    from langsurf import scene_folder
    from tests.helpers import langsurf

    out, real, calls = tmp_path / "heat", scene_folder.write_png, []

    def ctrl_c_in_view_2(path: Path, rgb: np.ndarray) -> None:
        calls.append(path)
        if len(calls) > 3:  # three PNGs per view
            raise KeyboardInterrupt
        real(path, rgb)

    monkeypatch.setattr(scene_folder, "write_png", ctrl_c_in_view_2)
    code, _, err = langsurf(monkeypatch, capsys, "query", str(scene), "--text", _categories(scene)[0], "--heatmaps", str(out), "--views", "all", "-q")
    assert code == 130
    assert err.strip() == (f"interrupted: query stopped after 1 of 3 views; their PNGs are in {out}, "
                           "query.json and query.csv were not updated; run the same command again")
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in calls[:3])
