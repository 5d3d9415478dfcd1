"""LERF/LangSplat relevancy of features to a text query, and the 2D evaluation built on it.

relevancy(f, q) = min over canonical negatives n of softmax(10 [cos(f, q), cos(f, n)])[0]
                = min_n sigmoid(10 (cos(f, q) - cos(f, n)))
2D segmentation (LangSplat's evaluation): per level, smooth the relevancy map (mean of it and its box
filter), one level answers the prompt (choose_level: LangSplat's rule, the highest maximum, or by default the
coarsest level about as sure as that one); its map is min-max normalised and thresholded at 0.4. Localisation (LERF): the argmax of the box-filtered map must fall inside a
ground-truth box of the prompt.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from scipy.ndimage import uniform_filter

from langsurf.models.base import DenseEncoder

CANONICAL_NEGATIVES = ("object", "things", "stuff", "texture")
TEMPERATURE = 10.0
THRESHOLD = 0.4
SMOOTH_SIZE = 5  # box filter side in pixels of hcam.h5's maps (bench/hcam.py's mIoU uses it)
LEVEL_RULES = ("coarsest", "max")  # see choose_level; "max" is LangSplat's
LEVEL_MARGIN = 0.1


def negative_embeddings(encoder: DenseEncoder) -> np.ndarray:
    """[4, D] embeddings of the canonical negatives."""
    return np.stack([encoder.encode_text(t) for t in CANONICAL_NEGATIVES])


def relevancy(
    features: np.ndarray,  # [..., D], need not be normalised
    query: np.ndarray,  # [D]
    negatives: np.ndarray,  # [K, D]
) -> np.ndarray:
    """[...] relevancy in (0, 1)."""
    f = features / np.maximum(np.linalg.norm(features, axis=-1, keepdims=True), 1e-12)
    q = query / np.linalg.norm(query)
    n = negatives / np.linalg.norm(negatives, axis=-1, keepdims=True)
    cos_q = f @ q  # [...]
    cos_n = f @ n.T  # [..., K]
    pos = 1.0 / (1.0 + np.exp(-TEMPERATURE * (cos_q[..., None] - cos_n)))
    return pos.min(axis=-1)


def segment_relevancy(
    seg: np.ndarray,  # [H, W] int segment index, -1 = none
    values: np.ndarray,  # [M] relevancy of each segment
    fill: float = 0.0,
) -> np.ndarray:
    """[H, W] relevancy map painted from per-segment values (pixels of no segment get `fill`)."""
    values = np.append(np.asarray(values, dtype=np.float64), fill)
    return values[np.where(seg >= 0, seg, len(values) - 1)]


def level_maps(
    seg: Mapping[str, np.ndarray],  # level -> [H, W] int segment index, -1 = none
    features: Mapping[str, np.ndarray],  # level -> [M_level, D]
    query: np.ndarray,  # [D]
    negatives: np.ndarray,  # [K, D]
) -> dict[str, np.ndarray]:
    """level -> [H, W] relevancy map of one image: each segment's relevancy painted into its level's map."""
    return {level: segment_relevancy(seg[level], relevancy(features[level], query, negatives)) for level in seg}


def smooth(relevancy_map: np.ndarray, size: int) -> np.ndarray:
    """LangSplat's smoothing: the mean of the map and its size x size box filter."""
    if size <= 1:
        return relevancy_map.astype(np.float64)
    return 0.5 * (relevancy_map + uniform_filter(relevancy_map.astype(np.float64), size=size, mode="nearest"))


def normalise(relevancy_map: np.ndarray) -> np.ndarray:
    """Min-max normalise to [0, 1] (a constant map becomes all zeros)."""
    lo, hi = float(relevancy_map.min()), float(relevancy_map.max())
    if hi - lo < 1e-12:
        return np.zeros_like(relevancy_map, dtype=np.float64)
    return (relevancy_map - lo) / (hi - lo)


def choose_level(
    smoothed: Mapping[str, np.ndarray],  # level -> [H, W] smoothed relevancy, levels ordered finest to coarsest
    rule: str = "coarsest",
    margin: float = LEVEL_MARGIN,
) -> str:
    """The level that answers a prompt, by one of LEVEL_RULES:

    "max" (LangSplat): the level whose smoothed map has the highest maximum. With CLIP a whole object scores
    higher than a crop of it; with a colour model every pure-colour fragment scores as high as the whole object,
    and the s level, which has the purest fragments, wins (a patterned object answered by one stripe).
    "coarsest": the coarsest level whose maximum is within `margin` of the highest, as a share of that best
    map's contrast (maximum - median), so the same rule fits relevancies near 1 (palette) and CLIP's narrow
    0.5-0.7 range: a level that is about as sure as the best is preferred for being more whole.
    """
    peak = {level: float(m.max()) for level, m in smoothed.items()}
    best = max(peak, key=peak.get)
    if rule == "max":
        return best
    if rule != "coarsest":
        raise ValueError(f"unknown level rule {rule!r}; expected one of {LEVEL_RULES}")
    tolerance = margin * (peak[best] - float(np.median(smoothed[best])))
    return [level for level in smoothed if peak[level] >= peak[best] - tolerance][-1]


def best_level(
    maps: Mapping[str, np.ndarray],  # level -> [H, W] relevancy, levels ordered finest to coarsest
    smooth_size: int,
    rule: str = "coarsest",
) -> tuple[str, np.ndarray]:
    """The level chosen by `rule` (choose_level), and its smoothed map min-max normalised [H, W] in [0, 1]."""
    smoothed = {level: smooth(m, smooth_size) for level, m in maps.items()}
    level = choose_level(smoothed, rule)
    return level, normalise(smoothed[level])


def predict_mask(
    maps: Mapping[str, np.ndarray],  # level -> [H, W] relevancy, levels ordered finest to coarsest
    smooth_size: int,
    threshold: float = THRESHOLD,
    rule: str = "coarsest",
) -> tuple[np.ndarray, str]:
    """The prompt's predicted mask [H, W] bool and the level chosen by `rule` (choose_level)."""
    level, normalised = best_level(maps, smooth_size, rule)
    return normalised > threshold, level


def iou(pred: np.ndarray, gt: np.ndarray) -> float:
    """Intersection over union of two bool masks (1.0 when both are empty)."""
    union = np.logical_or(pred, gt).sum()
    return 1.0 if union == 0 else float(np.logical_and(pred, gt).sum() / union)


def localisation_hit(
    relevancy_map: np.ndarray,  # [H, W]
    boxes: np.ndarray,  # [B, 4] x0, y0, x1, y1 in pixels (inclusive-exclusive)
    size: int = 20,
) -> bool:
    """LERF localisation: the argmax of the box-filtered relevancy lies inside one of the prompt's boxes."""
    filtered = uniform_filter(relevancy_map.astype(np.float64), size=size, mode="nearest") if size > 1 else relevancy_map
    y, x = np.unravel_index(int(np.argmax(filtered)), filtered.shape)
    boxes = np.asarray(boxes).reshape(-1, 4)
    return bool(np.any((boxes[:, 0] <= x) & (x < boxes[:, 2]) & (boxes[:, 1] <= y) & (y < boxes[:, 3])))


def mask_box(mask: np.ndarray) -> np.ndarray:
    """[4] x0, y0, x1, y1 bounding box of a non-empty bool mask."""
    ys, xs = np.nonzero(mask)
    return np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1])
