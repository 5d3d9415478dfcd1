"""The built-in mask generator "classic": multi-scale classical segmentation, no weights.

s: Felzenszwalb's graph-based segmentation of the image (fine regions).
m, l: the s regions merged over their region adjacency graph (skimage.graph) by mean colour, with a small and a
large CIELAB threshold, so that m joins the parts of a surface and l approaches whole objects. Merging is done
on region means, which average out texture; lightness counts half, so shading across an object does not split
it. Every level is a partition of the image, so its masks are disjoint; regions smaller than `min_area` (a
fraction of the image) are left out.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter
from skimage import graph
from skimage.color import rgb2lab
from skimage.segmentation import felzenszwalb

from langsurf.models.base import fit_within


class ClassicMaskGenerator:
    """MaskGenerator: Felzenszwalb regions (s) merged by colour into m and l."""

    def __init__(
        self,
        scale: float = 250.0,
        sigma: float = 0.8,
        merge_m: float = 8.0,
        merge_l: float = 20.0,
        lightness_weight: float = 0.5,
        min_area: float = 0.0005,
        max_size: int = 400,
    ) -> None:
        """scale, sigma: Felzenszwalb's parameters at 320x240 (scale grows with the image area);
        merge_m, merge_l: CIELAB distances between adjacent region means below which they merge;
        lightness_weight: weight of L* in that distance; min_area: smallest mask kept, as a fraction of the image;
        max_size: larger images are segmented downscaled to this longest side and the labels scaled back up
        (nearest), which keeps the time per image about constant (~0.3 s)."""
        self.name = "classic"
        self.scale = scale
        self.sigma = sigma
        self.merge_m = merge_m
        self.merge_l = merge_l
        self.lightness_weight = lightness_weight
        self.min_area = min_area
        self.max_size = max_size

    def options(self) -> dict[str, float]:
        return {
            "scale": self.scale, "sigma": self.sigma, "merge_m": self.merge_m, "merge_l": self.merge_l,
            "lightness_weight": self.lightness_weight, "min_area": self.min_area, "max_size": self.max_size,
        }

    def generate(self, image: np.ndarray) -> dict[str, list[np.ndarray]]:
        """image [H, W, 3] uint8 -> {"s": [...], "m": [...], "l": [...]} bool [H, W] masks."""
        labels = self.label_maps(image)
        min_px = max(1, int(round(self.min_area * image.shape[0] * image.shape[1])))
        return {level: _masks(lab, min_px) for level, lab in labels.items()}

    def label_maps(self, image: np.ndarray) -> dict[str, np.ndarray]:
        """image [H, W, 3] uint8 -> {"s", "m", "l": [H, W] int labels}, each a partition of the image."""
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"expected an [H, W, 3] RGB image, got shape {image.shape}")
        full_h, full_w = image.shape[:2]
        image = fit_within(image, self.max_size)
        h, w = image.shape[:2]
        scale = self.scale * np.sqrt(h * w / (320 * 240))
        min_size = max(4, int(self.min_area * h * w))
        s = felzenszwalb(image, scale=scale, sigma=self.sigma, min_size=min_size)
        lab = rgb2lab(gaussian_filter(image.astype(np.float32) / 255.0, sigma=(1, 1, 0)))
        lab[..., 0] *= self.lightness_weight
        m = _merge(lab, s, self.merge_m)
        l = _merge(lab, m, self.merge_l)
        if (h, w) == (full_h, full_w):
            return {"s": s, "m": m, "l": l}
        rows = np.minimum((np.arange(full_h) + 0.5) * h / full_h, h - 1).astype(int)
        cols = np.minimum((np.arange(full_w) + 0.5) * w / full_w, w - 1).astype(int)
        return {level: labels[rows][:, cols] for level, labels in (("s", s), ("m", m), ("l", l))}


def _merge(lab: np.ndarray, labels: np.ndarray, threshold: float) -> np.ndarray:
    """Hierarchically merge adjacent regions whose mean colours are closer than `threshold`."""
    labels = np.unique(labels, return_inverse=True)[1].reshape(labels.shape)  # ids 0..R-1
    merged = graph.merge_hierarchical(
        labels, _rag(lab, labels), thresh=threshold, rag_copy=False, in_place_merge=True,
        merge_func=_merge_mean_color, weight_func=_weight_mean_color,
    )
    return merged


def _rag(lab: np.ndarray, labels: np.ndarray) -> graph.RAG:
    """The region adjacency graph of `labels` (ids 0..R-1) with mean colours, built with numpy.

    Same node and edge attributes as skimage.graph.rag_mean_color(mode="distance"), which walks the pixels
    in Python and takes ~0.3 s at 320x240.
    """
    n = int(labels.max()) + 1
    flat = labels.ravel()
    count = np.bincount(flat, minlength=n).astype(np.float64)
    total = np.stack([np.bincount(flat, weights=lab[..., c].ravel(), minlength=n) for c in range(3)], axis=1)
    pairs = np.concatenate([
        np.stack([labels[:, :-1].ravel(), labels[:, 1:].ravel()], axis=1),
        np.stack([labels[:-1, :].ravel(), labels[1:, :].ravel()], axis=1),
    ])
    pairs = np.sort(pairs[pairs[:, 0] != pairs[:, 1]], axis=1)
    keys = np.unique(pairs[:, 0].astype(np.int64) * n + pairs[:, 1])  # 1-d unique: 10x faster than axis=0
    pairs = np.stack([keys // n, keys % n], axis=1)
    rag = graph.RAG()
    for i in range(n):
        rag.add_node(i, labels=[i], **{"pixel count": count[i], "total color": total[i].copy(), "mean color": total[i] / count[i]})
    mean = total / count[:, None]
    weights = np.linalg.norm(mean[pairs[:, 0]] - mean[pairs[:, 1]], axis=1)
    for (a, b), wgt in zip(pairs.tolist(), weights.tolist()):
        rag.add_edge(a, b, weight=wgt)
    return rag


def _weight_mean_color(rag: graph.RAG, src: int, dst: int, n: int) -> dict[str, float]:
    diff = rag.nodes[dst]["mean color"] - rag.nodes[n]["mean color"]
    return {"weight": float(np.linalg.norm(diff))}


def _merge_mean_color(rag: graph.RAG, src: int, dst: int) -> None:
    node = rag.nodes[dst]
    node["total color"] += rag.nodes[src]["total color"]
    node["pixel count"] += rag.nodes[src]["pixel count"]
    node["mean color"] = node["total color"] / node["pixel count"]


def _masks(labels: np.ndarray, min_px: int) -> list[np.ndarray]:
    ids, counts = np.unique(labels, return_counts=True)
    return [labels == i for i, c in zip(ids, counts) if c >= min_px]
