"""LangSurf's semantic and instance losses (splat/semantic.py) against brute-force and hand-computed answers."""

from __future__ import annotations

import numpy as np
import torch

from langsurf.splat import semantic


def _maps(seed: int = 0, h: int = 9, w: int = 11, c: int = 3, m: int = 4):
    g = torch.Generator().manual_seed(seed)
    feats = torch.randn(h, w, c, generator=g, dtype=torch.float64)
    seg = torch.randint(-1, m, (h, w), generator=g)
    return feats, seg


def test_latent_loss_l2_and_l1_by_hand() -> None:
    feats = torch.zeros(2, 2, 3, dtype=torch.float64)
    feats[0, 0] = torch.tensor([1.0, 0.0, 0.0])
    seg = torch.tensor([[0, -1], [1, 1]])
    latents = torch.tensor([[0.0, 0.0, 0.0], [0.0, 2.0, 0.0]], dtype=torch.float64)
    # pixels with a segment: (0,0) -> |(1,0,0)|² = 1; (1,0), (1,1) -> |(0,-2,0)|² = 4 each
    assert float(semantic.latent_loss(feats, seg, latents)) == (1 + 4 + 4) / 3
    assert float(semantic.latent_loss(feats, seg, latents, power=1)) == (1 + 2 + 2) / 9
    assert float(semantic.latent_loss(feats, torch.full((2, 2), -1), latents)) == 0.0


def test_grouping_loss_equals_the_pairwise_sum() -> None:
    feats, seg = _maps()
    brute = []
    for j in range(4):
        f = feats[seg == j]
        pair = ((f[:, None] - f[None]) ** 2).sum(-1).sum()  # all ordered pairs v1, v2 in M_j
        brute.append(pair / len(f) ** 2)
    torch.testing.assert_close(semantic.grouping_loss(feats, seg, 4), torch.stack(brute).mean())


def test_grouping_loss_is_zero_for_constant_masks_and_skips_empty_ones() -> None:
    seg = torch.tensor([[0, 0, 2], [2, -1, 2]])
    feats = torch.zeros(2, 3, 2)
    feats[seg == 2] = torch.tensor([3.0, -1.0])
    assert float(semantic.grouping_loss(feats, seg, 5)) == 0.0  # segments 1, 3, 4 have no pixel


def test_mask_means_are_the_per_mask_average() -> None:
    feats, seg = _maps(1)
    z, counts = semantic.mask_means(feats, seg, 5)
    for j in range(4):
        torch.testing.assert_close(z[j], feats[seg == j].mean(0))
        assert int(counts[j]) == int((seg == j).sum())
    assert int(counts[4]) == 0 and float(z[4].abs().sum()) == 0.0


def test_contrastive_loss_by_hand() -> None:
    z = torch.tensor([[0.0, 0.0], [0.3, 0.0], [2.0, 0.0]], dtype=torch.float64)
    # only the pair (0, 1) is closer than D_min = 1: 0.7 in each order, summed over ordered pairs, / 3 masks
    torch.testing.assert_close(semantic.contrastive_loss(z, 1.0), torch.tensor(1.4 / 3, dtype=torch.float64))
    assert float(semantic.contrastive_loss(z, 0.2)) == 0.0
    assert float(semantic.contrastive_loss(z[:1], 1.0)) == 0.0
    same = torch.zeros(2, 3, requires_grad=True)
    semantic.contrastive_loss(same, 1.0).backward()  # coincident features: a finite gradient
    assert torch.isfinite(same.grad).all()


def test_spatial_loss_is_the_mean_kl() -> None:
    g = torch.Generator().manual_seed(2)
    lat = torch.nn.functional.normalize(torch.randn(6, 2, 3, generator=g, dtype=torch.float64), dim=-1).reshape(6, 6)
    nbr = torch.tensor([[1, 2], [0, 2], [0, 1], [4, 5], [3, 5], [3, 4]])
    T = 0.1
    p = torch.softmax(lat.reshape(6, 2, 3) / T, -1).numpy()
    kl = [
        np.sum(p[j, lev] * np.log(p[j, lev] / p[k, lev])) for j in range(6) for k in nbr[j].tolist() for lev in range(2)
    ]
    torch.testing.assert_close(semantic.spatial_loss(lat, nbr, T), torch.tensor(np.mean(kl), dtype=torch.float64))
    same = lat.clone()
    same[1] = same[2] = same[0]
    assert float(semantic.spatial_loss(same[:3], nbr[:3], T)) < 1e-12


def test_nearest_neighbours_match_brute_force_and_graph_refreshes() -> None:
    rng = np.random.default_rng(0)
    pts = rng.random((200, 3))
    idx = semantic.nearest_neighbours(pts, 5)
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    np.testing.assert_array_equal(np.sort(idx, 1), np.sort(np.argsort(d, 1)[:, :5], 1))
    assert semantic.nearest_neighbours(pts[:3], 5).shape == (3, 2)
    dup = np.zeros((4, 3))
    assert all(i not in row for i, row in enumerate(semantic.nearest_neighbours(dup, 2).tolist()))

    graph = semantic.NeighbourGraph(k=5, refresh_every=10)
    means = torch.from_numpy(pts).float()
    first = graph.get(means, 0)
    moved = means.flip(0)
    assert graph.get(moved, 5) is first  # not yet due
    assert not torch.equal(graph.get(moved, 10), first)  # due: rebuilt on the moved points
    assert graph.get(means[:50], 11).shape == (50, 5)  # pruned: rebuilt at once


def test_spatial_loss_on_anchors_is_their_share_of_the_mean() -> None:
    g = torch.Generator().manual_seed(3)
    lat = torch.randn(20, 9, generator=g, dtype=torch.float64)
    nbr = torch.from_numpy(semantic.nearest_neighbours(np.random.default_rng(1).random((20, 3)), 4))
    anchors = torch.tensor([0, 5, 5, 17])
    per_row = torch.stack([semantic.spatial_loss(lat, nbr, 0.2, anchors=torch.tensor([j])) for j in range(20)])
    torch.testing.assert_close(per_row.mean(), semantic.spatial_loss(lat, nbr, 0.2))
    torch.testing.assert_close(per_row[anchors].mean(), semantic.spatial_loss(lat, nbr, 0.2, anchors=anchors))
