"""Hand-computable cases for every CPU backend (the PyTorch reference and the compiled kernel), and input checks."""

from __future__ import annotations

import math

import pytest
import torch

from langsurf.errors import LangsurfError
from langsurf.splat import kernels
from langsurf.splat.rasterize import RenderCamera, rasterize
from langsurf.splat.sh import C0, C1, rgb_to_sh

F = 100.0  # focal length in px
W = H = 32
BACKENDS = ["torch"] + (["cpu"] if kernels.available("rasterize.cpp") else [])


def camera(viewmat: torch.Tensor | None = None, cx: float = 16.0, cy: float = 16.0) -> RenderCamera:
    K = torch.tensor([[F, 0.0, cx], [0.0, F, cy], [0.0, 0.0, 1.0]], dtype=torch.float64)
    return RenderCamera(torch.eye(4, dtype=torch.float64) if viewmat is None else viewmat, K, W, H)


def gaussians(means, scales, opacities, colors, quats=None):
    means = torch.tensor(means, dtype=torch.float64)
    n = means.shape[0]
    q = torch.tensor([[1.0, 0.0, 0.0, 0.0]] * n, dtype=torch.float64) if quats is None else torch.tensor(quats, dtype=torch.float64)
    return dict(
        means=means,
        quats=q,
        scales=torch.tensor(scales, dtype=torch.float64),
        opacities=torch.tensor(opacities, dtype=torch.float64),
        colors=torch.tensor(colors, dtype=torch.float64),
    )


def analytic_alpha(opacity: float, sigma_world: float, z: float, du: float, dv: float) -> float:
    """Alpha of an isotropic Gaussian at distance (du, dv) px from its projected centre (on the optical axis)."""
    var = (F * sigma_world / z) ** 2 + 0.3
    return min(0.99, opacity * math.exp(-0.5 * (du * du + dv * dv) / var))


@pytest.mark.parametrize("backend", BACKENDS)
def test_single_gaussian_pixel_values_are_analytic(backend: str) -> None:
    g = gaussians([[0.0, 0.0, 2.0]], [[0.05, 0.05, 0.001]], [0.8], [[1.0, 0.5, 0.25]])
    bg = torch.tensor([0.0, 0.2, 1.0], dtype=torch.float64)
    out = rasterize(**g, camera=camera(), background=bg, backend=backend)
    for i, j in [(16, 16), (15, 16), (10, 20), (16, 5)]:
        a = analytic_alpha(0.8, 0.05, 2.0, j + 0.5 - 16.0, i + 0.5 - 16.0)
        a = a if a >= 1 / 255 else 0.0
        assert float(out.alpha[i, j]) == pytest.approx(a, abs=1e-12)
        expected = a * torch.tensor([1.0, 0.5, 0.25], dtype=torch.float64) + (1 - a) * bg
        torch.testing.assert_close(out.color[i, j], expected)
        # A flat Gaussian facing the camera: normal -z (toward the camera), depth z and plane distance z.
        assert float(out.depth[i, j]) == pytest.approx(2.0 * a, abs=1e-12)
        torch.testing.assert_close(out.normal[i, j], torch.tensor([0.0, 0.0, -a], dtype=torch.float64))
        assert float(out.plane_distance[i, j]) == pytest.approx(2.0 * a, abs=1e-12)
    torch.testing.assert_close(out.means2d, torch.tensor([[16.0, 16.0]], dtype=torch.float64))
    sigma_px = math.sqrt((F * 0.05 / 2.0) ** 2 + 0.3)
    assert int(out.radii[0]) == math.ceil(3 * sigma_px)


@pytest.mark.parametrize("backend", BACKENDS)
def test_support_ends_where_alpha_drops_below_1_over_255(backend: str) -> None:
    g = gaussians([[0.0, 0.0, 2.0]], [[0.08, 0.08, 0.08]], [0.5], [[1.0, 1.0, 1.0]])
    out = rasterize(**g, camera=camera(), backend=backend)
    i = 16
    for j in range(W):
        a = analytic_alpha(0.5, 0.08, 2.0, j + 0.5 - 16.0, 0.5)
        assert float(out.alpha[i, j]) == (pytest.approx(a, abs=1e-12) if a >= 1 / 255 else 0.0)
    assert float(out.alpha[i, 0]) == 0.0 and float(out.alpha[i, 16]) > 0.4


@pytest.mark.parametrize("backend", BACKENDS)
def test_tilted_flat_gaussian_normal_and_plane_distance(backend: str) -> None:
    theta = 0.5
    # Rotation about the camera x axis by theta: the flat (z) axis becomes (0, -sin, cos).
    q = [[math.cos(theta / 2), math.sin(theta / 2), 0.0, 0.0]]
    z = 3.0
    g = gaussians([[0.0, 0.0, z]], [[0.2, 0.2, 1e-4]], [0.9], [[1.0, 1.0, 1.0]], quats=q)
    out = rasterize(**g, camera=camera(), backend=backend)
    a = out.alpha[16, 16]
    n = out.normal[16, 16] / a
    # Flipped toward the camera: n · μ < 0.
    torch.testing.assert_close(n, torch.tensor([0.0, math.sin(theta), -math.cos(theta)], dtype=torch.float64))
    assert float(out.plane_distance[16, 16] / a) == pytest.approx(z * math.cos(theta), rel=1e-12)
    assert float(out.depth[16, 16] / a) == pytest.approx(z, rel=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_two_gaussians_composite_by_depth_not_by_index(backend: str) -> None:
    near, far = [0.0, 0.0, 2.0], [0.0, 0.0, 4.0]
    cn, cf = [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]
    a = gaussians([far, near], [[0.05] * 3, [0.05] * 3], [0.7, 0.6], [cf, cn])
    b = gaussians([near, far], [[0.05] * 3, [0.05] * 3], [0.6, 0.7], [cn, cf])
    out_a = rasterize(**a, camera=camera(), backend=backend)
    out_b = rasterize(**b, camera=camera(), backend=backend)
    torch.testing.assert_close(out_a.color, out_b.color)
    an = analytic_alpha(0.6, 0.05, 2.0, 0.5, 0.5)
    af = analytic_alpha(0.7, 0.05, 4.0, 0.5, 0.5)
    expected = an * torch.tensor(cn) + (1 - an) * af * torch.tensor(cf)
    torch.testing.assert_close(out_a.color[16, 16], expected.double())
    assert float(out_a.alpha[16, 16]) == pytest.approx(1 - (1 - an) * (1 - af), abs=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_compositing_stops_before_transmittance_falls_below_1e_4(backend: str) -> None:
    # T after each: 0.01, 0.01 * 0.02 = 2e-4 (kept), 2e-4 * 0.1 = 2e-5 < 1e-4 (dropped, and all behind it).
    g = gaussians(
        [[0.0, 0.0, 1.0], [0.0, 0.0, 2.0], [0.0, 0.0, 3.0], [0.0, 0.0, 4.0]],
        [[1.0] * 3] * 4,
        [1.0, 0.98, 0.9, 0.9],
        [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]],
    )
    out = rasterize(**g, camera=camera(), background=torch.ones(3, dtype=torch.float64), backend=backend)
    a0 = 0.99
    a1 = 0.98 * math.exp(-0.5 * 0.5 / ((F * 1.0 / 2.0) ** 2 + 0.3))
    T = (1 - a0) * (1 - a1)
    expected = torch.tensor([a0, (1 - a0) * a1, 0.0], dtype=torch.float64) + T
    torch.testing.assert_close(out.color[16, 16], expected)
    assert float(out.alpha[16, 16]) == pytest.approx(1 - T, abs=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_culled_gaussians_render_background(backend: str) -> None:
    bg = torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64)
    behind = gaussians([[0.0, 0.0, -2.0]], [[0.5] * 3], [1.0], [[1.0, 1.0, 1.0]])
    off = gaussians([[5.0, 0.0, 1.0]], [[0.01] * 3], [1.0], [[1.0, 1.0, 1.0]])
    for g in (behind, off):
        g["means"].requires_grad_(True)
        out = rasterize(**g, camera=camera(), background=bg, backend=backend)
        assert int(out.radii[0]) == 0
        torch.testing.assert_close(out.color, bg.expand(H, W, 3))
        assert float(out.alpha.detach().abs().max()) == 0.0
        out.color.sum().backward()
        assert torch.isfinite(g["means"].grad).all() and float(g["means"].grad.abs().max()) == 0.0


@pytest.mark.parametrize("backend", BACKENDS + ["auto"])
def test_empty_set_renders_background(backend: str) -> None:
    z3 = torch.zeros(0, 3, dtype=torch.float64)
    g = dict(means=z3, quats=torch.zeros(0, 4).double(), scales=z3, opacities=torch.zeros(0).double(), colors=z3)
    bg = torch.tensor([0.5, 0.25, 1.0], dtype=torch.float64)
    ch = torch.zeros(0, 4, dtype=torch.float64)
    out = rasterize(**g, camera=camera(), channels=ch, background=bg, backend=backend)
    torch.testing.assert_close(out.color, bg.expand(H, W, 3))
    assert out.channels.shape == (H, W, 4) and out.alpha.shape == (H, W) and out.means2d.shape == (0, 2)
    assert float(out.alpha.abs().max()) == 0.0


@pytest.mark.parametrize("backend", BACKENDS)
def test_sh_colour_is_evaluated_toward_the_gaussian_from_the_camera_centre(backend: str) -> None:
    # Camera at world (0, 0, -2) looking along +z; Gaussian at the origin: direction (0, 0, 1).
    view = torch.eye(4, dtype=torch.float64)
    view[2, 3] = 2.0
    sh = torch.zeros(1, 4, 3, dtype=torch.float64)
    sh[0, 0] = rgb_to_sh(torch.tensor([0.3, 0.4, 0.5], dtype=torch.float64))
    sh[0, 2] = torch.tensor([0.2, -0.1, -2.0], dtype=torch.float64)  # the z-linear term (+C1 z)
    g = gaussians([[0.0, 0.0, 0.0]], [[0.5] * 3], [1.0], [[0.0] * 3])
    g["colors"] = sh
    out = rasterize(**g, camera=camera(view), sh_degree=1, backend=backend)
    a = float(out.alpha[16, 16])
    expected = torch.clamp_min(torch.tensor([0.3, 0.4, 0.5]).double() + C1 * sh[0, 2], 0.0) * a
    torch.testing.assert_close(out.color[16, 16], expected)
    out0 = rasterize(**g, camera=camera(view), sh_degree=0, backend=backend)  # higher coefficients ignored
    torch.testing.assert_close(out0.color[16, 16], torch.tensor([0.3, 0.4, 0.5]).double() * a)
    assert C0 * float(sh[0, 0, 0]) + 0.5 == pytest.approx(0.3)


@pytest.mark.parametrize("backend", BACKENDS)
def test_channels_blend_like_colour(backend: str) -> None:
    g = gaussians([[0.0, 0.0, 2.0], [0.1, 0.0, 3.0]], [[0.1] * 3] * 2, [0.6, 0.9], [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    ch = torch.tensor([[1.0, 0.0, 7.0, 1.0], [0.0, 0.0, 1.0, 3.0]], dtype=torch.float64)
    out = rasterize(**g, camera=camera(), channels=ch, backend=backend)
    torch.testing.assert_close(out.channels[..., 0], out.color[..., 0])
    torch.testing.assert_close(out.channels[..., 1], out.color[..., 1])
    torch.testing.assert_close(out.channels[..., 2], 6 * out.color[..., 0] + out.alpha)


@pytest.mark.parametrize("backend", BACKENDS)
def test_means2d_grad_is_the_screen_space_gradient(backend: str) -> None:
    # u = fx x / z + cx, and cx enters nothing else: dL/du summed over Gaussians equals dL/dcx.
    g = gaussians([[0.0, 0.0, 2.0], [0.2, -0.1, 3.0]], [[0.05, 0.1, 0.02]] * 2, [0.8, 0.7], [[1.0, 0.2, 0.1], [0.1, 0.9, 0.3]])
    g["means"].requires_grad_(True)
    target = torch.linspace(0, 1, H * W * 3, dtype=torch.float64).reshape(H, W, 3)

    def loss(cx: float) -> torch.Tensor:
        out = rasterize(**g, camera=camera(cx=cx), backend=backend)
        return ((out.color - target) ** 2).sum(), out

    value, out = loss(13.3)
    value.backward()
    eps = 1e-5
    with torch.no_grad():
        numeric = (loss(13.3 + eps)[0] - loss(13.3 - eps)[0]) / (2 * eps)
    assert out.means2d.grad is not None
    assert float(out.means2d.grad[:, 0].sum()) == pytest.approx(float(numeric), rel=1e-5)
    assert float(out.means2d.grad.abs().max()) > 0


def test_gradcheck_reference_float64() -> None:
    torch.manual_seed(0)
    n = 4
    means = (torch.randn(n, 3, dtype=torch.float64) * 0.2 + torch.tensor([0.0, 0.0, 2.0])).requires_grad_()
    quats = torch.randn(n, 4, dtype=torch.float64).requires_grad_()
    scales = (torch.rand(n, 3, dtype=torch.float64) * 0.1 + 0.05).requires_grad_()
    opac = (torch.rand(n, dtype=torch.float64) * 0.8 + 0.1).requires_grad_()
    sh = (torch.randn(n, 4, 3, dtype=torch.float64) * 0.3).requires_grad_()
    ch = torch.randn(n, 2, dtype=torch.float64).requires_grad_()
    small = RenderCamera(torch.eye(4, dtype=torch.float64), torch.tensor([[30.0, 0, 8], [0, 30.0, 8], [0, 0, 1]]).double(), 16, 16)

    def f(means, quats, scales, opac, sh, ch):
        o = rasterize(means, quats, scales, opac, sh, small, channels=ch, sh_degree=1, backend="torch")
        return o.color, o.channels, o.depth, o.normal, o.plane_distance, o.alpha

    assert torch.autograd.gradcheck(f, (means, quats, scales, opac, sh, ch), eps=1e-6, atol=1e-5, fast_mode=True)


def _valid() -> dict:
    return gaussians([[0.0, 0.0, 2.0]], [[0.1] * 3], [0.5], [[1.0, 1.0, 1.0]])


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda g: g.update(means=g["means"][:, :2]), "means must"),
        (lambda g: g.update(quats=g["quats"][:, :3]), "quats must have shape"),
        (lambda g: g.update(opacities=g["opacities"][None]), "opacities must have shape"),
        (lambda g: g["means"].__setitem__((0, 0), float("nan")), "means contains NaN"),
        (lambda g: g["scales"].__setitem__((0, 1), float("inf")), "scales contains NaN"),
        (lambda g: g["scales"].__setitem__((0, 1), -1.0), "scales must be activated"),
        (lambda g: g["opacities"].__setitem__(0, 1.5), "opacities must be activated"),
        (lambda g: g["quats"].zero_(), "zero quaternion"),
        (lambda g: g.update(colors=torch.zeros(1, 4, 3, dtype=torch.float64)), "colors must have shape"),
    ],
)
@pytest.mark.parametrize("backend", BACKENDS)
def test_bad_gaussians_raise(change, message: str, backend: str) -> None:
    g = _valid()
    change(g)
    with pytest.raises(LangsurfError, match=message):
        rasterize(**g, camera=camera(), backend=backend)


@pytest.mark.parametrize(
    "tensor, index, value, message",
    [
        ("colors", (2500, 15, 2), float("nan"), "colors contains NaN"),  # a coefficient degree 1 does not use
        ("channels", (2999, 4), float("-inf"), "channels contains NaN"),
        ("background", (1,), float("nan"), "background contains NaN"),
        ("means", (1700, 2), float("inf"), "means contains NaN"),
        ("opacities", (2048,), -0.01, "opacities must be activated"),
        ("scales", (17, 0), -1e-6, "scales must be activated"),
    ],
)
@pytest.mark.parametrize("backend", BACKENDS)
def test_one_bad_value_in_a_large_float32_set_raises(tensor: str, index: tuple, value: float, message: str, backend: str) -> None:
    gen = torch.Generator().manual_seed(0)
    n = 3000  # several of the kernel's chunks of 1024 and its 16-lane steps
    g = dict(
        means=torch.randn(n, 3, generator=gen) * 0.3 + torch.tensor([0.0, 0.0, 3.0]),
        quats=torch.randn(n, 4, generator=gen),
        scales=torch.rand(n, 3, generator=gen) * 0.05,
        opacities=torch.rand(n, generator=gen),
        colors=torch.randn(n, 16, 3, generator=gen),
        channels=torch.randn(n, 5, generator=gen),
        background=torch.zeros(3),
    )
    cam = RenderCamera(torch.eye(4), camera().K.float(), W, H)
    rasterize(**g, camera=cam, sh_degree=1, backend=backend)  # valid as generated
    g[tensor][index] = value
    with pytest.raises(LangsurfError, match=message):
        rasterize(**g, camera=cam, sh_degree=1, backend=backend)


@pytest.mark.parametrize("backend", BACKENDS)
def test_large_finite_values_whose_sum_overflows_are_accepted(backend: str) -> None:
    g = gaussians([[0.0, 0.0, 2.0], [0.1, 0.0, 2.0]], [[0.1] * 3] * 2, [0.5, 0.5], [[1.0, 1.0, 1.0]] * 2)
    g = {k: v.float() for k, v in g.items()}
    channels = torch.full((2, 1), 3e38)  # finite float32; their float32 sum is inf
    out = rasterize(**g, channels=channels, camera=RenderCamera(torch.eye(4), camera().K.float(), W, H), backend=backend)
    assert out.channels.shape[-1] == 1


def test_bad_camera_and_options_raise() -> None:
    bad_focal = camera()
    bad_focal.K[0, 0] = 0.0
    with pytest.raises(LangsurfError, match="focal lengths must be positive"):
        rasterize(**_valid(), camera=bad_focal, backend="torch")
    for bad in ("viewmat", "K"):
        cam = camera()
        getattr(cam, bad)[0, 2] = float("nan")
        with pytest.raises(LangsurfError, match="viewmat or camera.K contains NaN"):
            rasterize(**_valid(), camera=cam, backend="torch")
    with pytest.raises(LangsurfError, match="image size must be positive"):
        rasterize(**_valid(), camera=RenderCamera(torch.eye(4).double(), camera().K, 0, 10), backend="torch")
    with pytest.raises(LangsurfError, match="unknown rasterizer backend"):
        rasterize(**_valid(), camera=camera(), backend="vulkan")
    with pytest.raises(LangsurfError, match="sh_degree must be"):
        rasterize(**_valid(), camera=camera(), sh_degree=4, backend="torch")
    g = _valid()
    g["colors"] = torch.zeros(1, 3, 3, dtype=torch.float64)
    with pytest.raises(LangsurfError, match=r"K>=4"):
        rasterize(**g, camera=camera(), sh_degree=1, backend="torch")
    if not torch.cuda.is_available():
        with pytest.raises(LangsurfError, match="gsplat needs CUDA"):
            rasterize(**_valid(), camera=camera(), backend="gsplat")
