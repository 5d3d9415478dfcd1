"""The compiled cpu rasterizer against the PyTorch reference: outputs, gradients, gradcheck, a tiny optimisation."""

from __future__ import annotations

import platform

import pytest
import torch

from langsurf.splat import kernels
from langsurf.splat.rasterize import RenderCamera, RenderOutput, rasterize
from tests.helpers import OUTPUTS, random_scene

pytestmark = pytest.mark.skipif(not kernels.available("rasterize.cpp"), reason="the cpu rasterizer could not be built here")

PARAMS = ("means", "quats", "scales", "opacities", "colors", "channels")


def render(backend: str, params: dict, camera: RenderCamera, sh_degree, background=None):
    leaves = {k: (v.clone().requires_grad_() if v is not None else None) for k, v in params.items()}
    out = rasterize(**leaves, camera=camera, sh_degree=sh_degree, background=background, backend=backend)
    return out, leaves


def compare_impls(params, camera, sh_degree, fwd_atol, grad_rtol, background=None) -> None:
    """Forward of every output within fwd_atol; gradients of one shared random upstream within grad_rtol relative."""
    results = {}
    for backend in ("torch", "cpu"):
        out, leaves = render(backend, params, camera, sh_degree, background)
        g = torch.Generator().manual_seed(7)
        loss = sum((getattr(out, k) * torch.randn(getattr(out, k).shape, generator=g, dtype=out.color.dtype)).sum()
                   for k in OUTPUTS if getattr(out, k) is not None)  # fmt: skip
        loss.backward()
        results[backend] = (out, leaves)
    (ref, ref_leaves), (got, got_leaves) = results["torch"], results["cpu"]
    assert torch.equal(ref.radii, got.radii)
    visible = ref.radii > 0
    torch.testing.assert_close(got.means2d[visible], ref.means2d[visible], atol=fwd_atol, rtol=0)
    for k in OUTPUTS:
        a, b = getattr(ref, k), getattr(got, k)
        if a is None:
            assert b is None
            continue
        err = (a - b).abs().max().item()
        assert err < fwd_atol, f"{k}: max abs difference {err}"
    grads = [(k, ref_leaves[k].grad, got_leaves[k].grad) for k in PARAMS if ref_leaves[k] is not None]
    grads.append(("means2d", ref.means2d.grad, got.means2d.grad))
    for k, a, b in grads:
        scale = a.abs().max().item()
        assert scale > 0, f"{k}: the reference gradient is zero, the test checks nothing"
        err = (a - b).abs().max().item() / scale
        assert err < grad_rtol, f"{k} gradient: relative difference {err}"


@pytest.mark.parametrize("sh_degree", [None, 0, 1, 2, 3])
def test_cpu_matches_reference_float32(sh_degree) -> None:
    # 407: 25 whole 16-Gaussian steps (transposed loads and stores) and a partial one (gathers)
    params, cam = random_scene(407, seed=1, dtype=torch.float32, sh_degree=sh_degree, channels=5)
    compare_impls(params, cam, sh_degree, fwd_atol=1e-4, grad_rtol=1e-3, background=torch.tensor([0.2, 0.5, 0.1]))


@pytest.mark.parametrize("seed", [2, 3])
def test_cpu_matches_reference_float64_exactly(seed: int) -> None:
    # In float64 no threshold (alpha >= 1/255, T >= 1e-4) can round differently, so agreement is to rounding.
    params, cam = random_scene(300, seed=seed, dtype=torch.float64, sh_degree=3, channels=3, width=50, height=37)
    compare_impls(params, cam, 3, fwd_atol=1e-10, grad_rtol=1e-9)


def test_cpu_dense_overlap_early_termination() -> None:
    # Many nearly opaque Gaussians on a few tiles: most pixels terminate early, every tile overlaps many others.
    params, cam = random_scene(600, seed=4, dtype=torch.float64, sh_degree=None, channels=0, width=40, height=33)
    params["means"][:, :2] *= 0.3
    params["means"][:, 2] = params["means"][:, 2].abs() + 1.0
    params["opacities"] = 0.5 + 0.5 * params["opacities"]
    params["scales"] = params["scales"] * 3
    out, _ = render("cpu", params, cam, None)
    assert float((out.alpha > 1 - 1e-3).float().mean()) > 0.3  # termination really happens
    compare_impls(params, cam, None, fwd_atol=1e-10, grad_rtol=1e-9)


def test_cpu_gradcheck_float64() -> None:
    params, cam = random_scene(12, seed=5, dtype=torch.float64, sh_degree=2, channels=2, width=20, height=18)
    # fast_mode: gradcheck compares random projections of the Jacobians (the full ones take minutes).
    # nondet_tol: threads pick tiles dynamically, so gradient sums are added in a varying order.
    params["means"][:, 2] = params["means"][:, 2].abs() + 1.5  # keep all of them visible
    params["scales"] = params["scales"] * 4 * torch.tensor([1.0, 1.3, 1.7], dtype=torch.float64)  # no argmin ties
    params["opacities"] = params["opacities"].clamp(0.05, 0.95)  # finite differences stay inside [0, 1]
    names = [k for k in PARAMS]
    inputs = tuple(params[k].clone().requires_grad_() for k in names)

    def f(*xs):
        out = rasterize(*xs[:5], camera=cam, channels=xs[5], sh_degree=2, backend="cpu")
        return tuple(getattr(out, k) for k in OUTPUTS)

    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5, rtol=1e-4, fast_mode=True, nondet_tol=1e-12)


def test_cpu_empty_and_culled() -> None:
    params, cam = random_scene(10, seed=6, dtype=torch.float32, sh_degree=None, channels=2)
    params["means"][:, 2] = -5.0  # all behind the camera
    bg = torch.tensor([0.3, 0.6, 0.9])
    out, leaves = render("cpu", params, cam, None, background=bg)
    assert int(out.radii.max()) == 0
    torch.testing.assert_close(out.color, bg.expand(cam.height, cam.width, 3))
    out.color.sum().backward()
    assert float(leaves["means"].grad.abs().max()) == 0.0


def test_cpu_renders_without_grad_and_with_partial_upstream() -> None:
    params, cam = random_scene(100, seed=8, dtype=torch.float32, sh_degree=1, channels=0)
    with torch.no_grad():
        out = rasterize(**params, camera=cam, sh_degree=1, backend="cpu")
    assert isinstance(out, RenderOutput) and out.channels is None and not out.color.requires_grad
    # Only colour in the loss: the other outputs' gradients arrive as None and count as zero.
    a, la = render("cpu", params, cam, 1)
    b, lb = render("torch", params, cam, 1)
    a.color.sum().backward()
    b.color.sum().backward()
    torch.testing.assert_close(la["means"].grad, lb["means"].grad, rtol=1e-3, atol=1e-3 * float(lb["means"].grad.abs().max()))


def test_cpu_reads_upstream_gradients_of_any_layout() -> None:
    """The kernel reads the upstream gradients with their strides: planar, [H, W, C] and broadcast give one answer."""
    params, cam = random_scene(200, seed=9, dtype=torch.float32, sh_degree=2, channels=4)
    g = torch.Generator().manual_seed(3)
    w = {k: torch.randn(getattr(render("cpu", params, cam, 2)[0], k).shape, generator=g) for k in ("color", "channels", "normal")}
    grads = []
    for layout in ("hwc", "planar"):
        out, leaves = render("cpu", params, cam, 2)
        loss = out.depth.sum()  # a broadcast (stride 0) gradient
        for k, wk in w.items():
            img = getattr(out, k)
            # the same sum; the gradient reaching the kernel is [H, W, C]-contiguous or planar-contiguous
            loss = loss + ((img * wk).sum() if layout == "hwc" else (img.permute(2, 0, 1) * wk.permute(2, 0, 1).contiguous()).sum())
        loss.backward()
        grads.append({k: leaves[k].grad for k in PARAMS})
    for k in PARAMS:
        assert float(grads[0][k].abs().max()) > 0, k
        # the two runs add tile contributions in different orders (dynamic scheduling): float32 rounding differs
        torch.testing.assert_close(grads[0][k], grads[1][k], rtol=1e-4, atol=1e-4 * float(grads[0][k].abs().max()))


@pytest.mark.parametrize("backend", ["torch", "cpu"])
def test_tiny_optimisation_loss_curve(backend: str) -> None:
    """A 3DGS fit of a target image; both backends must trace the same loss curve (checked against torch)."""
    curves = {b: _fit(b) for b in ("torch", backend)}
    ref, got = torch.tensor(curves["torch"]), torch.tensor(curves[backend])
    assert ref[-1] < 0.5 * ref[0]  # the optimisation works
    torch.testing.assert_close(got, ref, rtol=2e-3, atol=1e-6)


def _fit(backend: str, steps: int = 25) -> list[float]:
    target_params, cam = random_scene(40, seed=9, dtype=torch.float32, sh_degree=0, channels=0, width=32, height=24)
    with torch.no_grad():
        for k in ("means",):
            target_params[k][:, 2] = target_params[k][:, 2].abs() + 2.0
        target = rasterize(**target_params, camera=cam, sh_degree=0, backend="torch").color
    g = torch.Generator().manual_seed(10)
    means = (target_params["means"] + 0.1 * torch.randn(40, 3, generator=g)).requires_grad_()
    log_scales = torch.log(target_params["scales"] * 1.5).requires_grad_()
    quats = torch.randn(40, 4, generator=g).requires_grad_()
    logit = torch.zeros(40).requires_grad_()
    sh = torch.zeros(40, 1, 3).requires_grad_()
    opt = torch.optim.Adam([means, log_scales, quats, logit, sh], lr=0.02)
    losses = []
    for _ in range(steps):
        out = rasterize(means, quats, log_scales.exp(), torch.sigmoid(logit), sh, cam, sh_degree=0, backend=backend)
        loss = (out.color - target).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    return losses


def _cpu_flags() -> set[str]:
    try:
        return {f for line in open("/proc/cpuinfo") if line.startswith("flags") for f in line.split()}
    except OSError:
        return set()


@pytest.mark.skipif(platform.machine() not in ("x86_64", "AMD64"), reason="builds for x86-64")
@pytest.mark.parametrize("march", ["x86-64", "haswell"])
def test_portable_build_matches_native(march: str) -> None:
    """The kernel built for generic x86-64 (SSE2: 16 lanes as 4 registers) or for AVX2 (haswell: two registers)
    gives the native build's outputs and gradients: on an AVX-512 machine the native build is one register per 4x4
    block, so each vector path is checked against another."""
    if march == "haswell" and not {"avx2", "fma", "bmi2"} <= _cpu_flags():
        pytest.skip("this CPU cannot run an AVX2 build")
    portable = kernels._build("rasterize.cpp", [f"-march={march}"])
    native = kernels.extension("rasterize.cpp")
    p, cam = random_scene(300, 5, torch.float32, sh_degree=3, channels=6, width=70, height=50)
    args = (p["means"], p["quats"], p["scales"], p["opacities"], p["colors"], p["channels"], torch.zeros(3),
            cam.viewmat, cam.K, cam.width, cam.height, float(cam.near), float(cam.far), 3)  # fmt: skip
    g = torch.Generator().manual_seed(3)
    shapes = [(3, 50, 70), (6, 50, 70), (50, 70), (50, 70), (3, 50, 70), (50, 70)]
    upstream = [torch.randn(s, generator=g) for s in shapes]
    results = []
    for ext in (native, portable):
        problems, out = ext.forward(*args)
        assert problems == 0
        grads = ext.backward(*args, *out[8:], upstream)
        results.append((out[:6], grads))
    (out_n, grads_n), (out_p, grads_p) = results
    assert float(out_n[0].abs().max()) > 0.1  # the scene is visible
    for a, b in zip(out_n, out_p):
        torch.testing.assert_close(b, a, atol=1e-4, rtol=0)
    for a, b in zip(grads_n, grads_p):
        torch.testing.assert_close(b, a, atol=1e-3 * float(a.abs().max()) + 1e-6, rtol=1e-3)
