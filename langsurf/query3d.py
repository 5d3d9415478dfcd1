"""The 3D answer: per-Gaussian relevancy of a text, the level, the selection, instances, and the 3D metrics.

Pure functions on arrays (no files, no CLI); `stages/` and `bench/` build on them.

Relevancy. Each Gaussian carries one 3-d latent per level s, m, l (the autoencoder's code of an HCAM feature,
a unit vector). Its relevancy is LERF/LangSplat's: decode the latent to a D-dim feature, then
min over the canonical negatives of softmax(10 [cos(f, q), cos(f, neg)]) (models/relevancy.py). Latents are
normalised before decoding, as the autoencoder's encoder outputs them.

Fast path (issue 19 point 4). The relevancy depends on the latent alone, and the latents live on the unit
sphere, so it is tabulated once per query on a latitude-longitude grid of the sphere (65 x 129 nodes by
default) and read back by bilinear interpolation. The decoded features of the grid do not depend on the query
(`decode_grid`: 17k decodes, once per autoencoder; field.py caches them), so a query costs dot products on the
grid plus one lookup per Gaussian and level, instead of 3N decodes. The table measures its own interpolation error at every cell centre (`RelevancyTable.error`);
Gaussians whose looked-up relevancy lies within `margin = 2 error + 1e-3` of the threshold are decoded exactly,
so the selection is the exact one wherever the interpolation error is no larger than twice that measured at
the centres (tests/test_query3d.py compares both on random and clustered latents).

Level (LangSplat's rule in 3D). LangSplat answers a prompt with the level whose smoothed relevancy map has the
highest maximum; the smoothing keeps one stray pixel from deciding. In 3D the map is the set of Gaussians and
the smoothing becomes a robust maximum: the mean of the `TOP_K` highest relevancies of each level (computed
exactly). The chosen level's relevancy answers.

Threshold. LangSplat thresholds the min-max normalised 2D map at 0.4, which always selects something. In 3D
the raw relevancy is thresholded instead, at `DEFAULT_THRESHOLD` = 0.5: above it a Gaussian is closer to the
text than to every canonical negative, so a text that is absent selects nothing (`choose_threshold` sweeps it
against labelled points, which is how the default is checked on the synthetic scenes).

Instances. The selected Gaussians' instance features are clustered by DBSCAN (scikit-learn); instance 0 is the
largest cluster, noise (-1) belongs to none; `best_instance` is the one of highest mean relevancy.

Metrics (DESIGN.md, ScanNet protocol): precision = share of predicted points within tau of a ground-truth
point of the category, recall = share of the category's ground-truth points within tau of a predicted point,
F = 2PR / (P + R); floater share = share of predicted points farther than tau from the category's ground-truth
surface (issue 18's definition, so it equals 1 - precision when the prediction is not empty).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import torch
from scipy.spatial import ConvexHull, QhullError, cKDTree

from langsurf.errors import LangsurfError
from langsurf.models import relevancy as rel
from langsurf.models.autoencoder import LangAutoencoder

LEVELS = ("s", "m", "l")
LATENT_DIM = 3
DEFAULT_THRESHOLD = 0.5
TOP_K = 64  # Gaussians averaged for a level's robust maximum
TABLE_SIZE = (64, 128)  # latitude x longitude cells of the relevancy table (max error 0.02-0.05 on the palette)
# DBSCAN's eps over the median k-distance. Chosen on stage2-losses' synthetic scene s1 (two blue objects, 300
# stage-3 iterations, instance features 1.18 apart with a spread of 0.55): 4 merged them, 2 gives 1430 / 1267 of 2800.
EPS_FACTOR = 2.0
CLUSTER_SAMPLE = 10_000  # Gaussians DBSCAN clusters at most (cluster_instances)
MARGIN_SIGMAS = 2.0  # removal grows an object's hull by this many standard deviations (stages/edit.py says why)
MIN_PART = 0.1  # a spatial cluster under this share of the largest is a fragment, not an object to remove
TAU = 0.05  # F-score distance in world units: the frame of the PLY and the labelled points (DESIGN.md, issue 18)


def split_levels(lang: np.ndarray) -> dict[str, np.ndarray]:
    """A Gaussian PLY's `lang` feature [N, 9] (s, m, l, 3 each, in that order) -> level -> [N, 3]."""
    if lang.ndim != 2 or lang.shape[1] != LATENT_DIM * len(LEVELS):
        raise LangsurfError(f"language features of shape {lang.shape}: expected [N, {LATENT_DIM * len(LEVELS)}] (3-d latents for s, m, l)")
    return {level: lang[:, LATENT_DIM * i : LATENT_DIM * (i + 1)] for i, level in enumerate(LEVELS)}


def _unit(latents: np.ndarray) -> np.ndarray:
    return latents / np.maximum(np.linalg.norm(latents, axis=-1, keepdims=True), 1e-12)


@torch.no_grad()
def exact_relevancy(
    model: LangAutoencoder,
    latents: np.ndarray,  # [N, 3]
    query: np.ndarray,  # [D]
    negatives: np.ndarray,  # [K, D]
    batch: int = 65536,
) -> np.ndarray:
    """[N] relevancy of each latent, decoding every one (the slow, obvious twin of `RelevancyTable`)."""
    model.eval()
    z = _unit(np.asarray(latents, dtype=np.float32))
    out = np.empty(len(z), dtype=np.float32)
    for i in range(0, len(z), batch):
        feats = model.decode(torch.from_numpy(np.ascontiguousarray(z[i : i + batch]))).numpy()
        out[i : i + batch] = rel.relevancy(feats, query, negatives)
    return out


def _sphere(theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Unit vectors [..., 3] at polar angle theta (from +z) and azimuth phi."""
    s = np.sin(theta)
    return np.stack([s * np.cos(phi), s * np.sin(phi), np.cos(theta)], axis=-1)


@dataclass
class RelevancyTable:
    """Relevancy tabulated on the unit sphere: node (i, j) at theta = i pi / T, phi = -pi + j 2 pi / P."""

    values: np.ndarray  # [T + 1, P + 1] float32; column P repeats column 0 (phi wraps)
    error: float  # largest |interpolated - exact| over the cell centres

    def lookup(self, latents: np.ndarray) -> np.ndarray:  # [N, 3] -> [N] float32
        """Bilinear interpolation of the table at the latents' directions."""
        t_cells, p_cells = self.values.shape[0] - 1, self.values.shape[1] - 1
        x, y, z = np.ascontiguousarray(np.asarray(latents, dtype=np.float32).T)  # columns, contiguous: 5x faster
        r = np.maximum(np.sqrt(x * x + y * y + z * z), 1e-12)
        u = np.arccos(np.clip(z / r, -1.0, 1.0)) * np.float32(t_cells / np.pi)
        v = (np.arctan2(y, x) + np.float32(np.pi)) * np.float32(p_cells / (2 * np.pi))
        return _bilinear(self.values, u, v)


def _bilinear(values: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """values [T+1, P+1] at fractional node coordinates u in [0, T], v in [0, P] (arrays of one shape)."""
    i = np.clip(u.astype(np.int64), 0, values.shape[0] - 2)
    j = np.clip(v.astype(np.int64), 0, values.shape[1] - 2)
    fu, fv = (u - i).astype(np.float32), (v - j).astype(np.float32)
    flat, k, row = values.ravel(), i * values.shape[1] + j, values.shape[1]
    v00, v01, v10, v11 = (np.take(flat, k + d) for d in (0, 1, row, row + 1))
    top = v00 + fv * (v01 - v00)
    return top + fu * (v10 + fv * (v11 - v10) - top)


@dataclass
class DecodedGrid:
    """The autoencoder's decoded features on the table's grid: the part of the table that no query changes."""

    nodes: np.ndarray  # [T + 1, P + 1, D] float32, at theta = i pi / T, phi = -pi + j 2 pi / P
    centres: np.ndarray  # [T, P, D] float32, at the cell centres (to measure the interpolation error)


@torch.no_grad()
def decode_grid(model: LangAutoencoder, size: tuple[int, int] = TABLE_SIZE, batch: int = 65536) -> DecodedGrid:
    """Decode the grid's nodes and cell centres once per autoencoder ((T+1)(P+1) + TP decodes)."""
    model.eval()
    t_cells, p_cells = size
    nodes = _sphere(*np.meshgrid(np.linspace(0.0, np.pi, t_cells + 1), np.linspace(-np.pi, np.pi, p_cells + 1), indexing="ij"))
    ct, cp = np.meshgrid(np.arange(t_cells) + 0.5, np.arange(p_cells) + 0.5, indexing="ij")
    centres = _sphere(ct * np.pi / t_cells, -np.pi + cp * 2 * np.pi / p_cells)

    def decode(z: np.ndarray) -> np.ndarray:
        flat = torch.from_numpy(z.reshape(-1, 3).astype(np.float32))
        out = torch.cat([model.decode(flat[i : i + batch]) for i in range(0, len(flat), batch)])
        return out.numpy().reshape(*z.shape[:-1], -1)

    return DecodedGrid(decode(nodes), decode(centres))


def tabulate(
    grid: DecodedGrid,
    query: np.ndarray,  # [D]
    negatives: np.ndarray,  # [K, D]
) -> RelevancyTable:
    """The query's relevancy at the grid's nodes, and the interpolation error measured at every cell centre."""
    values = rel.relevancy(grid.nodes, query, negatives).astype(np.float32)
    values[:, -1] = values[:, 0]
    t_cells, p_cells = grid.centres.shape[:2]
    ct, cp = np.meshgrid(np.arange(t_cells) + 0.5, np.arange(p_cells) + 0.5, indexing="ij")
    exact = rel.relevancy(grid.centres, query, negatives)
    error = float(np.abs(_bilinear(values, ct, cp) - exact).max())
    return RelevancyTable(values, error)


@dataclass
class Selection:
    """A query's answer over N Gaussians."""

    level: str
    threshold: float
    relevancy: np.ndarray  # [N] float32, of the chosen level
    mask: np.ndarray  # [N] bool, relevancy > threshold
    scores: dict[str, float] = field(default_factory=dict)  # level -> robust maximum (mean of the top TOP_K)
    exact_decodes: int = 0  # Gaussian latents decoded exactly (all of them with exact=True)
    table_error: float = 0.0  # the table's measured interpolation error (0 with exact=True)

    @property
    def count(self) -> int:
        return int(self.mask.sum())


def relevancies(
    latents: Mapping[str, np.ndarray],  # level -> [N, 3]
    model: LangAutoencoder,
    query: np.ndarray,  # [D]
    negatives: np.ndarray,  # [K, D]
    threshold: float = DEFAULT_THRESHOLD,
    exact: bool = False,
    grid: DecodedGrid | None = None,
) -> tuple[dict[str, np.ndarray], int, float]:
    """level -> [N] relevancy, the number of exact decodes, the table error.

    With exact=False the values come from the table, except those within the margin of `threshold` and each
    level's TOP_K highest, which are decoded exactly (so the selection and the level are the exact ones)."""
    if exact:
        out = {lv: exact_relevancy(model, z, query, negatives) for lv, z in latents.items()}
        return out, sum(len(z) for z in latents.values()), 0.0
    table = tabulate(grid or decode_grid(model), query, negatives)
    margin = 2.0 * table.error + 1e-3
    out, decoded = {}, 0
    for lv, z in latents.items():
        r = table.lookup(z)
        near = np.abs(r - threshold) <= margin
        if len(r) > TOP_K:
            near[np.argpartition(r, -TOP_K)[-TOP_K:]] = True
        else:
            near[:] = True
        idx = np.flatnonzero(near)
        r[idx] = exact_relevancy(model, z[idx], query, negatives)
        out[lv], decoded = r, decoded + len(idx)
    return out, decoded, table.error


def level_score(relevancy: np.ndarray) -> float:
    """A level's robust maximum: the mean of its TOP_K highest relevancies."""
    if len(relevancy) == 0:
        return 0.0
    k = min(TOP_K, len(relevancy))
    return float(np.partition(relevancy, -k)[-k:].mean())


def select(
    latents: Mapping[str, np.ndarray],  # level -> [N, 3]
    model: LangAutoencoder,
    query: np.ndarray,  # [D]
    negatives: np.ndarray,  # [K, D]
    threshold: float = DEFAULT_THRESHOLD,
    level: str = "auto",
    exact: bool = False,
    grid: DecodedGrid | None = None,
) -> Selection:
    """The Gaussians answering a query: the level (`auto`: highest robust maximum) and relevancy > threshold."""
    if level == "max":  # LangSplat's rule is the 3D rule already: the highest (robust) maximum
        level = "auto"
    if level != "auto" and level not in latents:
        raise LangsurfError(f"--level {level!r}: the Gaussians have levels {', '.join(latents)} (or use auto)")
    chosen = dict(latents) if level == "auto" else {level: latents[level]}
    values, decoded, error = relevancies(chosen, model, query, negatives, threshold, exact, grid)
    scores = {lv: level_score(r) for lv, r in values.items()}
    best = max(scores, key=scores.__getitem__)
    r = values[best]
    return Selection(best, threshold, r, r > threshold, scores, decoded, error)


def cluster_instances(
    ins: np.ndarray,  # [M, C] instance features (or positions) of the selected Gaussians
    eps: float | None = None,
    min_samples: int = 10,
    sample: int = CLUSTER_SAMPLE,
) -> np.ndarray:
    """[M] int instance label per Gaussian (-1: noise), 0 = the largest instance, 1 the next, ...

    DBSCAN over the instance features; eps None picks it from the data: EPS_FACTOR x the median distance of a
    Gaussian to its `min_samples`-th neighbour in feature space (DBSCAN's k-distance rule). Above `sample`
    Gaussians DBSCAN runs on a fixed random `sample` of them and every other one takes the label of its nearest
    sampled Gaussian if that lies within eps (as DBSCAN attaches a border point), else -1: DBSCAN's neighbour
    lists grow with the density, so 200k selected Gaussians took 20 s, a 10k sample 0.1 s."""
    from sklearn.cluster import DBSCAN  # heavy import, only for --instance

    if len(ins) == 0:
        return np.zeros(0, dtype=np.int64)
    rows = np.sort(np.random.default_rng(0).choice(len(ins), sample, replace=False)) if len(ins) > sample else np.arange(len(ins))
    part = np.asarray(ins, dtype=np.float64)[rows]
    k = min(min_samples, len(part) - 1)
    if eps is None:
        if k < 1:
            return np.zeros(len(ins), dtype=np.int64)
        dist, _ = cKDTree(part).query(part, k=k + 1)
        eps = max(EPS_FACTOR * float(np.median(dist[:, -1])), 1e-6)
    raw = DBSCAN(eps=eps, min_samples=max(1, min(min_samples, len(part)))).fit_predict(part)
    if len(rows) < len(ins):
        dist, nearest = cKDTree(part).query(ins, k=1)
        raw = np.where(dist <= eps, raw[nearest], -1)
    ids, counts = np.unique(raw[raw >= 0], return_counts=True)
    order = ids[np.argsort(-counts, kind="stable")]
    remap = np.full(raw.max() + 2 if len(raw) else 1, -1, dtype=np.int64)
    remap[order] = np.arange(len(order))
    return remap[raw]


def best_instance(labels: np.ndarray, relevancy: np.ndarray) -> int:
    """The instance (label >= 0) of highest mean relevancy; -1 if there is none."""
    ids = np.unique(labels[labels >= 0])
    if len(ids) == 0:
        return -1
    return int(ids[np.argmax([relevancy[labels == i].mean() for i in ids])])


def inside_hull(
    points: np.ndarray,  # [N, 3]
    hull_points: np.ndarray,  # [M, 3], M >= 4 and not coplanar
    margin: float = 0.0,
    tolerance: float = 1e-6,
) -> np.ndarray:
    """[N] bool: each point inside the convex hull of `hull_points` grown by `margin` (+ `tolerance`).

    The hull is its facets' half-spaces n.x + b <= 0 (unit normals n): a point is inside when n.x + b <= margin
    for every facet and it lies in the hull's bounding box grown by margin (which cuts the corners that moving
    the planes out would stretch). A matrix product, run only on the points in the grown box, in the points'
    precision about the hull's centre (float32 points: 3x faster than float64, 0.13 s for 250k points and
    120 facets)."""
    try:
        hull = ConvexHull(np.asarray(hull_points, dtype=np.float64))
    except (QhullError, ValueError) as e:
        raise LangsurfError(f"the {len(hull_points)} selected Gaussians span no volume, so they have no convex hull; select more (lower --threshold)") from e
    corners = hull.points[hull.vertices]
    reach = margin + tolerance
    pts = np.asarray(points)
    dtype = pts.dtype if pts.dtype in (np.float32, np.float64) else np.dtype(np.float64)
    lo, hi = (corners.min(axis=0) - reach).astype(dtype), (corners.max(axis=0) + reach).astype(dtype)
    inside = np.all((pts >= lo) & (pts <= hi), axis=1)
    idx = np.flatnonzero(inside)
    centre = corners.mean(axis=0)
    normals = hull.equations[:, :3]
    offsets = (hull.equations[:, 3] + normals @ centre - reach).astype(dtype)  # n.(x - centre) + offset <= 0
    normals, centre = normals.T.astype(dtype), centre.astype(dtype)
    step = max(1, 2**22 // len(offsets))  # points per block, so a block's [step, facets] products stay small
    for i in range(0, len(idx), step):
        block = idx[i : i + step]
        inside[block] = ((pts[block].astype(dtype) - centre) @ normals + offsets).max(axis=1) <= 0.0
    return inside


def inside_object_hulls(
    points: np.ndarray,  # [N, 3] Gaussian positions
    log_scales: np.ndarray,  # [N, 3] their log standard deviations
    selected: np.ndarray,  # [N] bool, the Gaussians answering the text
    min_samples: int = 10,
    margin_sigmas: float = MARGIN_SIGMAS,
    min_part: float = MIN_PART,
) -> np.ndarray:
    """[N] bool: the Gaussians `remove` deletes (`extract` keeps): inside the hull of an object of `selected`,
    grown by `margin_sigmas` of that object's Gaussians' median largest standard deviation.

    Objects are the spatial clusters of the selected positions (DBSCAN, the eps rule of cluster_instances);
    a cluster under `min_part` of the largest is a fragment (on s1: 11 Gaussians on the blue-tinged edge of the
    cyan box beside 1410 and 1297 on the two blue objects), as are DBSCAN's noise: no hull, so stray selected
    Gaussians and the gaps between two objects of one kind are left out, which one hull around all of them
    would swallow. The margin: stages/edit.py says why."""
    pos = points[selected]
    sigma = np.exp(log_scales[selected].max(axis=1))
    labels = cluster_instances(np.asarray(pos, dtype=np.float64), min_samples=min_samples)
    sizes = np.bincount(labels[labels >= 0])
    inside = np.zeros(len(points), dtype=bool)
    for k, size in enumerate(sizes):
        if size < max(4, min_part * sizes[0]):
            continue
        part = labels == k
        try:
            inside |= inside_hull(points, pos[part], margin_sigmas * float(np.median(sigma[part])))
        except LangsurfError:  # a flat cluster has no volume to delete
            continue
    return inside


@dataclass
class Scores3D:
    precision: float
    recall: float
    fscore: float
    floater_share: float
    predicted: int
    ground_truth: int


def fscore(
    predicted: np.ndarray,  # [P, 3]
    ground_truth: np.ndarray,  # [G, 3] points of the query's category
    tau: float = TAU,
) -> Scores3D:
    """Precision, recall, F-score at tau and floater share (module docstring); 0 where undefined."""
    p, g = len(predicted), len(ground_truth)
    if p == 0 or g == 0:
        return Scores3D(0.0, 0.0, 0.0, 0.0, p, g)
    d_pred, _ = cKDTree(ground_truth).query(predicted, k=1)
    d_gt, _ = cKDTree(predicted).query(ground_truth, k=1)
    precision, recall = float(np.mean(d_pred <= tau)), float(np.mean(d_gt <= tau))
    f = 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)
    return Scores3D(precision, recall, f, 1.0 - precision, p, g)


def choose_threshold(
    relevancy: np.ndarray,  # [N] of the chosen level
    means: np.ndarray,  # [N, 3]
    ground_truth: np.ndarray,  # [G, 3]
    candidates: np.ndarray | None = None,
    tau: float = TAU,
) -> tuple[float, float]:
    """The candidate threshold of highest F-score against labelled points, and that F-score."""
    candidates = np.round(np.arange(0.3, 0.91, 0.05), 2) if candidates is None else candidates
    best = (float(candidates[0]), -1.0)
    for t in candidates:
        f = fscore(means[relevancy > t], ground_truth, tau).fscore
        if f > best[1]:
            best = (float(t), f)
    return best
