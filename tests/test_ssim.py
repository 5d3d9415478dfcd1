"""The fused cpu SSIM (csrc/ssim.cpp) against the PyTorch SSIM: values, gradients, gradcheck, layouts, dispatch."""

from __future__ import annotations

import pytest
import torch

from langsurf.splat import kernels, losses

pytestmark = pytest.mark.skipif(not kernels.available("ssim.cpp"), reason="the fused cpu SSIM could not be built here")


def images(h: int, w: int, c: int, seed: int, dtype=torch.float32, planar=False) -> tuple[torch.Tensor, torch.Tensor]:
    """pred (a leaf; planar: a [C, H, W] buffer seen as [H, W, C], as the rasterizer returns it) and a target
    near it, both [H, W, C] in [0, 1]."""
    g = torch.Generator().manual_seed(seed)
    target = torch.rand(h, w, c, generator=g, dtype=dtype)
    pred = (target + 0.15 * torch.randn(h, w, c, generator=g, dtype=dtype)).clamp(0, 1)
    if planar:
        pred = pred.permute(2, 0, 1).contiguous().permute(1, 2, 0)
    return pred.requires_grad_(), target


def compare_impls(pred: torch.Tensor, target: torch.Tensor, upstream: float = 0.7, **kw) -> None:
    """Values within 1e-5, dL/dpred of L = upstream * SSIM within 1e-4 of the largest gradient."""
    results = []
    for impl in (losses._ssim_torch, losses._ssim_cpu):
        value = impl(pred, target, **kw)
        (grad,) = torch.autograd.grad(upstream * value, pred)
        results.append((value.detach(), grad))
    (v_ref, g_ref), (v, g) = results
    assert v.dtype == v_ref.dtype and v.shape == ()
    torch.testing.assert_close(v, v_ref, rtol=0, atol=1e-5)
    assert g.shape == g_ref.shape and g.stride() == pred.stride()
    torch.testing.assert_close(g, g_ref, rtol=1e-4, atol=1e-4 * float(g_ref.abs().max()))


@pytest.mark.parametrize("planar", [False, True], ids=["interleaved", "planar"])
@pytest.mark.parametrize("h, w, c", [(240, 320, 3), (48, 64, 1), (23, 37, 3), (23, 37, 1), (5, 7, 3), (1, 1, 3)])
def test_matches_torch(h: int, w: int, c: int, planar: bool) -> None:
    compare_impls(*images(h, w, c, seed=h * w + c, planar=planar))


def test_matches_torch_float64_and_other_windows() -> None:
    pred, target = images(31, 26, 3, seed=3, dtype=torch.float64)
    compare_impls(pred, target)
    compare_impls(pred, target, window=7, sigma=1.0)
    compare_impls(*images(30, 41, 3, seed=4), window=3, sigma=0.8)


def test_gradcheck_float64() -> None:
    for h, w, c, planar in [(9, 13, 2, False), (14, 6, 3, True)]:
        pred, target = images(h, w, c, seed=h + w, dtype=torch.float64, planar=planar)
        assert torch.autograd.gradcheck(lambda p: losses._ssim_cpu(p, target), (pred,), eps=1e-6, atol=1e-9, rtol=1e-6)


def test_identical_images_give_one() -> None:
    for h, w, c in [(37, 23, 3), (4, 3, 1)]:
        img = torch.rand(h, w, c, generator=torch.Generator().manual_seed(h))
        assert abs(float(losses._ssim_cpu(img, img.clone())) - 1.0) < 1e-6
    far = torch.rand(40, 40, 3, generator=torch.Generator().manual_seed(1))
    assert float(losses._ssim_cpu(far, 1 - far)) < 0.5


def test_ssim_dispatches_to_the_fused_kernel_on_cpu() -> None:
    pred, target = images(20, 30, 3, seed=5)
    assert type(losses.ssim(pred, target).grad_fn).__name__ == "_FusedSSIMBackward"
    assert type(losses.ssim(pred.double(), target.double()).grad_fn).__name__ == "_FusedSSIMBackward"
    # A target that wants a gradient, half precision or an even window: the PyTorch SSIM, which handles them.
    target.requires_grad_()
    value = losses.ssim(pred, target)
    assert type(value.grad_fn).__name__ != "_FusedSSIMBackward"
    assert torch.autograd.grad(value, target)[0].abs().sum() > 0
    assert type(losses.ssim(pred.bfloat16(), target.bfloat16()).grad_fn).__name__ != "_FusedSSIMBackward"
    assert type(losses.ssim(pred, target.detach(), window=10).grad_fn).__name__ != "_FusedSSIMBackward"


def test_no_grad_forward_matches() -> None:
    pred, target = images(33, 47, 3, seed=6)
    with torch.no_grad():
        v = losses.ssim(pred, target)
    assert v.grad_fn is None
    torch.testing.assert_close(v, losses._ssim_torch(pred, target).detach(), rtol=0, atol=1e-5)
