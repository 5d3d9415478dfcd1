"""`train --init PLY`: stage 1 continues from Gaussians made elsewhere (graphdeco's PLY layout)."""

import dataclasses
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from langsurf.errors import LangsurfError
from langsurf.formats import gaussians as ply_format
from langsurf.formats.common import file_digest
from langsurf.stages.train import TrainConfig, TrainPaths, run_train
from tests.scenes import make_tiny_scene
from tests.helpers import graphdeco_ply

CONFIG = TrainConfig(iterations=2, backend="torch", densify_until=0, opacity_reset_every=0, save_every=0, sh_degree=1)


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = make_tiny_scene(tmp_path_factory.mktemp("init"))
    truth = ply_format.read(root / "truth.ply")
    graphdeco_ply(root / "point_cloud.ply", truth)  # as graphdeco's save_ply writes it: no langsurf header comment
    return root


def test_init_continues_from_a_graphdeco_ply(scene: Path, tmp_path: Path) -> None:
    truth = ply_format.read(scene / "truth.ply")
    cold = run_train(TrainPaths(scene / "scene.h5", tmp_path / "cold.ply"), CONFIG)
    warm = run_train(TrainPaths(scene / "scene.h5", tmp_path / "warm.ply", init=scene / "point_cloud.ply"), CONFIG)
    assert warm.gaussians == len(truth)  # no densification: the same Gaussians, trained on
    assert warm.train_psnr > cold.train_psnr + 10  # the true Gaussians render the photos, sparse points do not
    out = ply_format.read(tmp_path / "warm.ply")
    assert out.sh_degree == 1  # SH degree 0 in, padded to --sh-degree
    assert np.abs(out.means - truth.means).max() < 0.01
    assert out.provenance["inputs"]["init"] == file_digest(scene / "point_cloud.ply")

    again = run_train(TrainPaths(scene / "scene.h5", tmp_path / "warm.ply", init=scene / "point_cloud.ply"), CONFIG)
    assert again.up_to_date
    moved = tmp_path / "moved.ply"
    graphdeco_ply(moved, dataclasses.replace(truth, means=truth.means + 0.01))
    assert not run_train(TrainPaths(scene / "scene.h5", tmp_path / "warm.ply", init=moved), CONFIG, force=True).up_to_date  # another --init: a different result, so --force


def test_init_cannot_be_the_output(scene: Path, tmp_path: Path) -> None:
    out = tmp_path / "stage1.ply"
    shutil.copy(scene / "point_cloud.ply", out)
    with pytest.raises(LangsurfError, match="is the PLY this run writes"):
        run_train(TrainPaths(scene / "scene.h5", out, init=out), CONFIG)


def test_cli_init_option(scene: Path, tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "langsurf.cli.main", "train", str(scene), "--init", str(scene / "point_cloud.ply"),
                        "--out", str(tmp_path / "s.ply"), "--iterations", "1", "--backend", "torch", "--quiet", "--json"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert ply_format.read_provenance(tmp_path / "s.ply")["inputs"]["init"] == file_digest(scene / "point_cloud.ply")
    missing = subprocess.run([sys.executable, "-m", "langsurf.cli.main", "train", str(scene), "--init", str(tmp_path / "nope.ply"),
                              "--out", str(tmp_path / "t.ply")], capture_output=True, text=True, timeout=300)
    assert missing.returncode == 2 and missing.stderr.strip() == f"error: {tmp_path / 'nope.ply'}: file not found"
