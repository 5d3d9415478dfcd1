import csv
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from langsurf.stages.render import RenderConfig, RenderPaths, run_render

LANGSURF = [sys.executable, "-c", "from langsurf.cli.main import main; main()"]


@pytest.fixture
def tiny(tiny_scene: Path) -> Path:
    return tiny_scene


def test_true_gaussians_reproduce_the_photos(tiny: Path, tmp_path: Path) -> None:
    out = tmp_path / "r"
    result = run_render(RenderPaths(tiny / "scene.h5", tiny / "truth.ply", out), RenderConfig(views="all", backend="torch"))
    assert [r["view"] for r in result.rows] == [f"v{i:02d}.png" for i in range(6)]  # the session's tiny scene: 6 views
    assert [r["split"] for r in result.rows] == ["test"] + ["train"] * 5  # every 8th view held out
    assert all(r["psnr"] > 40 and r["ssim"] > 0.98 for r in result.rows)  # only 8-bit rounding differs
    for kind in ("color", "depth", "normal", "compare"):
        image = cv2.imread(str(out / f"v01_{kind}.png"))
        assert image.shape == ((48, 128, 3) if kind == "compare" else (48, 64, 3))
    photo = cv2.imread(str(tiny / "images" / "v01.png")).astype(int)
    assert np.abs(cv2.imread(str(out / "v01_color.png")).astype(int) - photo).max() <= 2
    with open(out / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["view"] for r in rows] == [r["view"] for r in result.rows]
    assert float(rows[2]["psnr"]) == pytest.approx(result.rows[2]["psnr"])
    assert json.loads((out / "metrics.json").read_text())["psnr"] == pytest.approx(result.psnr)


def test_cli_views_by_index_and_name(tiny: Path, tmp_path: Path) -> None:
    r = subprocess.run([*LANGSURF, "render", str(tiny), "--ply", str(tiny / "truth.ply"), "--views", "2,v03.png", "--out", str(tmp_path / "r"),
                        "--backend", "torch", "--json"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout.splitlines()[-1])["views"] == 2
    assert sorted(p.name for p in (tmp_path / "r").glob("*_color.png")) == ["v02_color.png", "v03_color.png"]
    bad = subprocess.run([*LANGSURF, "render", str(tiny), "--ply", str(tiny / "truth.ply"), "--views", "9", "--out", str(tmp_path / "r")],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "--views: '9'" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1


def test_ctrl_c_says_which_views_are_kept(tiny: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    from langsurf.stages import render as render_stage
    from tests.helpers import langsurf

    real, calls = render_stage.render_view, []

    def ctrl_c_in_view_3(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(render_stage, "render_view", ctrl_c_in_view_3)
    out = tmp_path / "r"
    code, _, err = langsurf(monkeypatch, capsys, "render", str(tiny), "--ply", str(tiny / "truth.ply"), "--views", "all", "--out", str(out), "--backend", "torch", "-q")
    assert code == 130
    assert err.strip() == (f"interrupted: render stopped after 2 of 6 views; their PNGs are in {out}, "
                           "metrics.csv and metrics.json were not updated; run the same command again")
    assert sorted(p.name for p in out.glob("*_color.png")) == ["v00_color.png", "v01_color.png"] and not (out / "metrics.json").exists()
