import math

import torch

from langsurf.splat.densify import DensifyStrategy, duplicate, remove, split, update_parameters
from langsurf.splat.gaussians import Gaussians, init_from_points
from langsurf.splat.rasterize import RenderOutput
from langsurf.training.common import make_optimizer
from langsurf.training.stage1 import TrainConfig, learning_rates


def _model(n: int = 10, seed: int = 0) -> tuple[Gaussians, torch.optim.Adam]:
    torch.manual_seed(seed)
    g = init_from_points(torch.rand(n, 3).numpy(), (torch.rand(n, 3) * 255).byte().numpy(), sh_degree=1)
    opt = make_optimizer(g, learning_rates(TrainConfig(), extent=1.0))
    loss = sum((p * torch.randn_like(p)).sum() for p in g.params.values())
    loss.backward()
    opt.step()
    opt.zero_grad()
    return g, opt


def _assert_consistent(g: Gaussians, opt: torch.optim.Adam) -> None:
    n = len(g)
    groups = {group["name"]: group["params"] for group in opt.param_groups}
    for name, p in g.params.items():
        assert p.shape[0] == n
        assert groups[name] == [p]  # the optimiser optimises the live parameter, not a stale one
        for key in ("exp_avg", "exp_avg_sq"):
            assert opt.state[p][key].shape == p.shape


def test_duplicate_keeps_old_moments_and_zeroes_new() -> None:
    g, opt = _model()
    before = {name: opt.state[p]["exp_avg"].clone() for name, p in g.params.items()}
    means = g.means.detach().clone()
    mask = torch.zeros(10, dtype=torch.bool)
    mask[[2, 5]] = True
    duplicate(g.params, opt, mask)
    _assert_consistent(g, opt)
    assert len(g) == 12
    torch.testing.assert_close(g.means[10:], means[[2, 5]])
    for name, p in g.params.items():
        torch.testing.assert_close(opt.state[p]["exp_avg"][:10], before[name])
        assert bool((opt.state[p]["exp_avg"][10:] == 0).all())


def test_split_replaces_parents_with_two_smaller_children() -> None:
    g, opt = _model()
    log_scales = g.params["log_scales"].detach().clone()
    mask = torch.zeros(10, dtype=torch.bool)
    mask[[1, 7]] = True
    split(g.params, opt, mask, factor=1.6)
    _assert_consistent(g, opt)
    assert len(g) == 12
    torch.testing.assert_close(g.params["log_scales"][8:], log_scales[[1, 7, 1, 7]] - math.log(1.6))
    torch.testing.assert_close(g.params["log_scales"][:8], log_scales[~mask])


def test_remove_and_optimizer_still_steps() -> None:
    g, opt = _model()
    exp_avg = opt.state[g.params["means"]]["exp_avg"].clone()
    mask = torch.zeros(10, dtype=torch.bool)
    mask[[0, 3, 4]] = True
    remove(g.params, opt, mask)
    _assert_consistent(g, opt)
    torch.testing.assert_close(opt.state[g.params["means"]]["exp_avg"], exp_avg[~mask])
    g.means.sum().backward()
    opt.step()  # would raise if state and parameters disagreed
    assert len(g) == 7


def test_update_parameters_only_named() -> None:
    g, opt = _model()
    quats = g.params["quats"]
    update_parameters(g.params, opt, lambda name, p: p * 0 - 3, lambda name, key, v: torch.zeros_like(v), names=["opacity_logits"])
    assert g.params["quats"] is quats
    assert bool((g.params["opacity_logits"] == -3).all())
    assert bool((opt.state[g.params["opacity_logits"]]["exp_avg_sq"] == 0).all())


def _info(n: int, grads: torch.Tensor) -> RenderOutput:
    means2d = torch.zeros(n, 2, requires_grad=True)
    means2d.grad = grads
    z = torch.zeros(1)
    return RenderOutput(z, None, z, z, z, z, means2d, torch.full((n,), 3, dtype=torch.int32))


def test_strategy_clones_small_splits_large_prunes_transparent() -> None:
    g, opt = _model()
    with torch.no_grad():
        g.params["log_scales"][:] = math.log(0.001)
        g.params["log_scales"][1] = math.log(0.5)  # large: split
        g.params["opacity_logits"][:] = 2.0
        g.params["opacity_logits"][9] = -10.0  # transparent: pruned
    strategy = DensifyStrategy(start_iter=0, every=1, reset_every=0, grow_grad2d=0.01)
    state = strategy.initialize_state()
    grads = torch.zeros(10, 2)
    grads[[0, 1], 0] = 1.0  # NDC gradient = 1 * width / 2, far above the threshold
    changes = strategy.step_post_backward(g.params, opt, state, 1, _info(10, grads), 64, 48, extent=1.0)
    assert changes == {"cloned": 1, "split": 1, "pruned": 1}
    _assert_consistent(g, opt)
    assert len(g) == 10 + 1 + 1 - 1
    assert len(state["grad2d"]) == len(g)


def test_strategy_respects_max_gaussians() -> None:
    g, opt = _model()
    with torch.no_grad():
        g.params["log_scales"][:] = math.log(0.001)
        g.params["opacity_logits"][:] = 2.0
    strategy = DensifyStrategy(start_iter=0, every=1, reset_every=0, grow_grad2d=0.01, max_gaussians=12)
    state = strategy.initialize_state()
    grads = torch.ones(10, 2)
    grads[3] = 10.0
    strategy.step_post_backward(g.params, opt, state, 1, _info(10, grads), 64, 48, extent=1.0)
    assert len(g) == 12


def test_opacity_reset() -> None:
    g, opt = _model()
    with torch.no_grad():
        g.params["opacity_logits"][:] = 3.0
    strategy = DensifyStrategy(start_iter=100, reset_every=5, prune_opacity=0.005)
    state = strategy.initialize_state()
    strategy.step_post_backward(g.params, opt, state, 5, _info(10, torch.zeros(10, 2)), 64, 48, extent=1.0)
    torch.testing.assert_close(torch.sigmoid(g.params["opacity_logits"]), torch.full((10,), 0.01))


def test_oriented_init_puts_the_short_axis_on_the_surface_normal() -> None:
    from langsurf.splat.gaussians import quat_to_rotmat

    rng = torch.Generator().manual_seed(0)
    pts = torch.rand(200, 3, generator=rng)
    pts[:, 2] = 0.3  # a horizontal plane: normal ±z
    g = init_from_points(pts.numpy(), (pts * 255).byte().numpy(), sh_degree=0, orient=True)
    short = torch.argmin(g.params["log_scales"], dim=1)
    axes = quat_to_rotmat(g.quats)  # [N, 3, 3], columns = local axes
    normal = axes[torch.arange(len(g)), :, short]
    assert bool((normal[:, 2].abs() > 0.99).all())
