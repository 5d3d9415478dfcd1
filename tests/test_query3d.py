"""query3d: the tabulated relevancy against exact decoding, the level rule, instances, hulls and the 3D metrics."""

from __future__ import annotations

import numpy as np
import pytest

from langsurf import query3d as q3
from langsurf.errors import LangsurfError
from langsurf.models import autoencoder as ae
from langsurf.models import relevancy as rel
from langsurf.models.palette import VOCABULARY, PaletteEncoder


@pytest.fixture(scope="module")
def palette_ae(palette_autoencoder) -> tuple[ae.LangAutoencoder, PaletteEncoder]:
    return palette_autoencoder, PaletteEncoder()


def _latents(model: ae.LangAutoencoder, enc: PaletteEncoder, n: int, seed: int) -> np.ndarray:
    """[n, 3]: half uniform on the sphere, half the encodings of colour words plus small noise (as trained Gaussians)."""
    rng = np.random.default_rng(seed)
    uniform = rng.normal(size=(n // 2, 3))
    words = ae.encode(model, np.stack([enc.encode_text(w) for w in VOCABULARY]).astype(np.float32))
    near = words[rng.integers(0, len(words), n - n // 2)] + 0.05 * rng.normal(size=(n - n // 2, 3))
    z = np.concatenate([uniform, near])
    return (z / np.linalg.norm(z, axis=1, keepdims=True)).astype(np.float32)


@pytest.mark.parametrize("word", ["red", "blue", "beige"])
def test_table_error_stays_inside_the_exact_fallback_margin(palette_ae, word: str) -> None:
    model, enc = palette_ae
    query, neg = enc.encode_text(word), rel.negative_embeddings(enc)
    table = q3.tabulate(q3.decode_grid(model), query, neg)
    z = _latents(model, enc, 20000, seed=1)
    exact = q3.exact_relevancy(model, z, query, neg)
    err = np.abs(table.lookup(z) - exact)
    margin = 2 * table.error + 1e-3
    assert err.max() <= margin, (err.max(), table.error)
    assert table.error < 0.1  # the table is worth having: few Gaussians lie within its margin of the 0.5 threshold


def test_fast_selection_equals_exact_selection(palette_ae) -> None:
    model, enc = palette_ae
    query, neg = enc.encode_text("red"), rel.negative_embeddings(enc)
    latents = {lv: _latents(model, enc, 6000, seed=i) for i, lv in enumerate(q3.LEVELS)}
    fast = q3.select(latents, model, query, neg)
    exact = q3.select(latents, model, query, neg, exact=True)
    assert fast.level == exact.level
    assert 0 < fast.count < 18000 and np.array_equal(fast.mask, exact.mask)
    assert fast.exact_decodes < 0.5 * exact.exact_decodes  # most Gaussians were looked up, not decoded


def test_level_rule_picks_the_level_with_the_highest_robust_maximum(palette_ae) -> None:
    model, enc = palette_ae
    query, neg = enc.encode_text("red"), rel.negative_embeddings(enc)
    red = ae.encode(model, enc.encode_text("red")[None].astype(np.float32))
    blue = ae.encode(model, enc.encode_text("blue")[None].astype(np.float32))
    n = 500
    s = np.repeat(blue, n, axis=0)
    s[0] = red[0]  # one stray red Gaussian at level s must not decide
    m = np.repeat(blue, n, axis=0)
    m[: q3.TOP_K] = red  # a red object of TOP_K Gaussians at level m
    sel = q3.select({"s": s, "m": m, "l": np.repeat(blue, n, axis=0)}, model, query, neg, exact=True)
    assert sel.level == "m" and sel.count == q3.TOP_K
    assert sel.scores["m"] > sel.scores["s"] > sel.scores["l"]
    with pytest.raises(LangsurfError, match="--level"):
        q3.select({"s": s}, model, query, neg, level="m")


def test_split_levels_takes_s_m_l_in_order() -> None:
    lang = np.arange(18, dtype=np.float32).reshape(2, 9)
    levels = q3.split_levels(lang)
    assert list(levels) == ["s", "m", "l"] and levels["m"].tolist() == [[3, 4, 5], [12, 13, 14]]
    with pytest.raises(LangsurfError, match=r"\[N, 9\]"):
        q3.split_levels(lang[:, :6])


def test_instances_separate_two_clusters_largest_first() -> None:
    rng = np.random.default_rng(0)
    a = rng.normal([0, 0, 0], 0.02, size=(300, 3))
    b = rng.normal([1, 0, 0], 0.02, size=(100, 3))
    labels = q3.cluster_instances(np.concatenate([b, a]))
    assert set(labels[100:]) <= {0, -1} and set(labels[:100]) <= {1, -1}  # -1: a blob's tail, DBSCAN noise
    assert (labels[100:] == 0).mean() > 0.9 and (labels[:100] == 1).mean() > 0.9
    relevancy = np.r_[np.full(100, 0.9), np.full(300, 0.6)]
    assert q3.best_instance(labels, relevancy) == 1
    assert q3.best_instance(np.full(3, -1), np.ones(3)) == -1
    assert len(q3.cluster_instances(np.zeros((0, 3)))) == 0


def test_inside_hull_of_a_unit_cube() -> None:
    corners = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=float)
    pts = np.array([[0.5, 0.5, 0.5], [1.5, 0.5, 0.5], [0.999, 0.001, 0.5], [-0.01, 0.5, 0.5]])
    assert q3.inside_hull(pts, corners).tolist() == [True, False, True, False]
    with pytest.raises(LangsurfError, match="no convex hull"):
        q3.inside_hull(pts, corners[:4] * [1, 1, 0])  # a flat square


def test_fscore_on_two_point_sets_at_known_distances() -> None:
    gt = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]])
    # 3 predictions 0.01 from gt points 0, 1, 2 and one floater 0.5 away from everything
    pred = np.array([[0.0, 0.01, 0], [1, 0.01, 0], [2, 0.01, 0], [0.5, 0.5, 0]])
    s = q3.fscore(pred, gt, tau=0.05)
    assert s.precision == pytest.approx(0.75) and s.recall == pytest.approx(0.75)
    assert s.fscore == pytest.approx(0.75) and s.floater_share == pytest.approx(0.25)
    s = q3.fscore(pred[:1], gt, tau=0.05)  # P = 1, R = 1/4: F = 2 * 0.25 / 1.25 = 0.4
    assert (s.precision, s.recall, s.fscore) == pytest.approx((1.0, 0.25, 0.4))
    assert q3.fscore(np.zeros((0, 3)), gt).fscore == 0.0


def test_choose_threshold_finds_the_gap() -> None:
    gt = np.array([[x, 0.0, 0.0] for x in np.linspace(0, 1, 21)])
    means = np.concatenate([gt, gt + [0, 1, 0]])  # the object, then a second one a unit away
    relevancy = np.r_[np.full(21, 0.8), np.full(21, 0.55)]
    t, f = q3.choose_threshold(relevancy, means, gt)
    assert 0.55 <= t < 0.8 and f == pytest.approx(1.0)
