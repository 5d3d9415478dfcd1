"""Per-Gaussian feature channels (stages 2 and 3) train, densify, save and resume through the one loop."""

from __future__ import annotations

import os
import shutil
import signal
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import Tensor

from langsurf.errors import Interrupted
from langsurf.formats import checkpoint as ckpt_format
from langsurf.formats import gaussians as ply_format
from langsurf.scene_folder import View
from langsurf.splat.densify import duplicate, remove, split
from langsurf.splat.gaussians import Gaussians
from langsurf.splat.rasterize import RenderOutput
from langsurf.training.common import make_optimizer, render_view
from langsurf.training.loop import TrainPaths, run_stage
from langsurf.training.stage1 import Stage1, TrainConfig, learning_rates

WIDTH = 12


class _WithFeature(Stage1):
    """Stage 1 plus a width-12 `lang` feature rendered as channels and pulled toward a fixed target."""

    def init_gaussians(self) -> Gaussians:
        g = super().init_gaussians()
        g.add_feature("lang", torch.zeros(len(g), WIDTH))
        return g

    def learning_rates(self) -> dict[str, float]:
        return {**super().learning_rates(), "lang": 0.05}

    def render(self, g: Gaussians, view: View, iteration: int) -> RenderOutput:
        return render_view(g, view.camera, self.sh_degree(iteration), self.background, self.config.backend, channels=g.params["lang"])

    def loss(self, g: Gaussians, view: View, out: RenderOutput, iteration: int) -> Tensor:
        assert out.channels is not None
        target = torch.linspace(0, 1, WIDTH)
        return super().loss(g, view, out, iteration) + (out.channels - out.alpha[..., None] * target).abs().mean()


def _config(**kw: int) -> TrainConfig:
    return TrainConfig(backend="torch", densify_from=4, densify_every=4, densify_until=30, opacity_reset_every=16, sh_every=8, **kw)


def test_width12_feature_trains_densifies_saves_and_resumes(tiny_scene: Path, tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    for d in (a, b):
        shutil.copytree(tiny_scene, d, ignore=shutil.ignore_patterns("*.ply", "*.ckpt"))
    spec = _WithFeature(_config(iterations=24, save_every=0))
    full = run_stage(spec, TrainPaths(a / "scene.h5", a / "stage2.ply"))
    start = len(spec.init_gaussians())
    ga = ply_format.read(a / "stage2.ply")
    assert full.gaussians != start  # densified
    assert ga.features["lang"].shape == (len(ga), WIDTH) == (full.gaussians, WIDTH)
    assert np.abs(ga.features["lang"]).max() > 1e-3  # trained away from its zero start
    assert ckpt_format.read(a / "stage2.ckpt").params["lang"].shape == (full.gaussians, WIDTH)

    def stop_at_10(task: str, done: int, total: int | None = None, **metrics: object) -> None:
        if done == 10:
            os.kill(os.getpid(), signal.SIGINT)  # as Ctrl-C: the loop finishes the iteration, saves, stops

    paths_b = TrainPaths(b / "scene.h5", b / "stage2.ply")
    with pytest.raises(Interrupted, match="at iteration 10 of 24.*--resume"):
        run_stage(_WithFeature(_config(iterations=24, save_every=0)), paths_b, stop_at_10)
    assert ckpt_format.read(b / "stage2.ckpt").iteration == 10 and not (b / "stage2.ply").exists()
    run_stage(_WithFeature(_config(iterations=24, save_every=0)), paths_b, resume=True)
    gb = ply_format.read(b / "stage2.ply")
    assert len(gb) == len(ga)
    np.testing.assert_allclose(gb.features["lang"], ga.features["lang"], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(gb.means, ga.means, rtol=1e-4, atol=1e-5)


def test_densify_keeps_a_width12_feature_aligned() -> None:
    n = 6
    g = Gaussians.from_tensors({
        "means": torch.randn(n, 3), "log_scales": torch.full((n, 3), -2.0), "quats": torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
        "opacity_logits": torch.zeros(n), "sh_dc": torch.zeros(n, 1, 3), "sh_rest": torch.zeros(n, 0, 3),
        "ins": torch.arange(n, dtype=torch.float32)[:, None].repeat(1, WIDTH),  # row i holds i: tracks identity
    }, 0)
    opt = make_optimizer(g, {**learning_rates(TrainConfig(), 1.0), "ins": 0.01}, frozen=("sh_rest",))
    duplicate(g.params, opt, torch.tensor([True, False, False, False, False, True]))
    assert g.params["ins"][:, 0].tolist() == [0, 1, 2, 3, 4, 5, 0, 5]
    split(g.params, opt, torch.tensor([False, True] + [False] * 6))
    assert g.params["ins"][:, 0].tolist() == [0, 2, 3, 4, 5, 0, 5, 1, 1]
    remove(g.params, opt, g.params["ins"][:, 0] == 5)
    assert g.params["ins"][:, 0].tolist() == [0, 2, 3, 4, 0, 1, 1]
    assert all(len(p) == 7 for p in g.params.values())
    assert all(s["exp_avg"].shape == p.shape for p, s in ((p, opt.state[p]) for p in g.params.values() if p in opt.state))
    data = ply_format.GaussianData(
        means=g.means.detach().numpy(), sh_dc=np.zeros((7, 3), np.float32), sh_rest=np.zeros((7, 0, 3), np.float32),
        opacity_logits=np.zeros(7, np.float32), log_scales=np.zeros((7, 3), np.float32), quats=np.tile([1.0, 0, 0, 0], (7, 1)),
        features={"ins": g.params["ins"].detach().numpy()},
    )
    data.validate("width-12 feature")


def test_ply_reads_the_feature_width_from_the_header(tmp_path: Path) -> None:
    n = 5
    data = ply_format.GaussianData(
        means=np.zeros((n, 3), np.float32), sh_dc=np.zeros((n, 3), np.float32), sh_rest=np.zeros((n, 0, 3), np.float32),
        opacity_logits=np.zeros(n, np.float32), log_scales=np.zeros((n, 3), np.float32), quats=np.tile([1.0, 0, 0, 0], (n, 1)),
        features={"lang": np.random.default_rng(0).normal(size=(n, 9)).astype(np.float32), "ins": np.ones((n, WIDTH), np.float32)},
    )
    ply_format.write(tmp_path / "g.ply", data)
    back = ply_format.read(tmp_path / "g.ply")
    assert {k: v.shape for k, v in back.features.items()} == {"lang": (n, 9), "ins": (n, WIDTH)}
    np.testing.assert_array_equal(back.features["lang"], data.features["lang"])


def test_a_trainable_parameter_without_learning_rate_is_an_error() -> None:
    g = Gaussians.from_tensors({"means": torch.zeros(2, 3), "lang": torch.zeros(2, WIDTH)}, 0)
    with pytest.raises(ValueError, match=r"none for \['lang'\]"):
        make_optimizer(g, {"means": 0.1})
    opt = make_optimizer(g, {"means": 0.1}, frozen=("lang",))
    assert [group["name"] for group in opt.param_groups] == ["means"] and not g.params["lang"].requires_grad
