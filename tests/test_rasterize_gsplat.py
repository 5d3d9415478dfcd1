"""The gsplat backend against the PyTorch reference (CUDA only; skipped elsewhere)."""

from __future__ import annotations

import pytest
import torch

from langsurf.splat import _gsplat
from langsurf.splat.rasterize import rasterize
from tests.helpers import OUTPUTS, random_scene

pytestmark = pytest.mark.skipif(not _gsplat.available(), reason="needs CUDA and gsplat")


@pytest.mark.parametrize("sh_degree", [None, 3])
def test_gsplat_close_to_reference(sh_degree) -> None:
    params, cam = random_scene(300, seed=1, dtype=torch.float32, sh_degree=sh_degree, channels=4)
    ref = rasterize(**params, camera=cam, sh_degree=sh_degree, backend="torch")
    cuda = {k: v.cuda() if v is not None else None for k, v in params.items()}
    cam_cuda = type(cam)(cam.viewmat.cuda(), cam.K.cuda(), cam.width, cam.height)
    leaves = {k: v.clone().requires_grad_() if v is not None else None for k, v in cuda.items()}
    got = rasterize(**leaves, camera=cam_cuda, sh_degree=sh_degree, backend="gsplat")
    for k in OUTPUTS:
        # gsplat's support (whole tiles, alpha <= 0.999) differs slightly from the reference's exact one
        diff = (getattr(got, k).cpu() - getattr(ref, k)).abs()
        assert float(diff.mean()) < 2e-3, k
    torch.testing.assert_close(got.radii.cpu() > 0, ref.radii > 0)
    got.color.sum().backward()
    assert got.means2d.grad is not None and float(got.means2d.grad.abs().max()) > 0
    assert float(leaves["means"].grad.abs().max()) > 0


def test_auto_picks_gsplat_for_cuda_tensors() -> None:
    params, cam = random_scene(50, seed=2, dtype=torch.float32, sh_degree=None, channels=0)
    cuda = {k: v.cuda() if v is not None else None for k, v in params.items()}
    cam_cuda = type(cam)(cam.viewmat.cuda(), cam.K.cuda(), cam.width, cam.height)
    out = rasterize(**cuda, camera=cam_cuda, backend="auto")
    assert out.color.is_cuda
