"""The built-in mask generator "classic": multi-scale classical segmentation, no weights.

s: Felzenszwalb's graph-based segmentation of the image in CIELAB, lightness at half weight (fine regions):
   texture and shading mostly change lightness, object edges change hue. (On RGB it joined objects of different
   colours: a yellow cylinder and the orange sphere behind it became one s region.)
m, l: the s regions merged over their region adjacency graph (skimage.graph) by mean colour, with a small and a
   large CIELAB threshold, so that m joins the parts of a surface and l approaches whole objects. Merging is done
   on region means, which average out texture; lightness counts half, so shading across an object does not split
   it. A region the palette names black or white is never merged with one it names otherwise; that name is the
   region's, not its pixels': its mean chromaticity at its median luminance, so highlights and a lighter pattern
   do not make a black object grey, and a region is black only when it is darker than a cast shadow explains
   (`_LightnessNamer`).
l, then: colour cannot tell touching objects of one colour apart (on the synthetic scenes the image gradient on
   their boundary is hardly stronger than inside their texture), so l regions whose shape is clearly two convex
   blobs are split (see `_split_blobs`): at the narrow places of the region (watershed of its distance
   transform), or along the straight line between two concavities of its outline, which also finds an object
   standing behind another of its width, where the region has no narrow place.
Every level is a partition of the image, so its masks are disjoint; regions smaller than `min_area` (a fraction
of the image) are left out.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage as ndi
from scipy.ndimage import gaussian_filter
from skimage import graph
from skimage.color import rgb2lab
from skimage.morphology import convex_hull_image, h_maxima
from skimage.segmentation import felzenszwalb, watershed

from langsurf.models.base import fit_within
from langsurf.models.palette import PaletteEncoder, linear_image, luminance, scene_reference

# Splitting l regions; hull deficiency = area of a region's convex hull that the region does not cover:
SPLIT_AREA = (0.003, 0.2)  # only regions of this share of the image are tried; larger ones are background
SPLIT_MIN_DEFICIENCY = 0.02  # regions whose deficiency is below this share of their area are not tried
SPLIT_CONVEX = 0.1  # a region (or a union of parts) whose deficiency is below this share of its area is convex
SPLIT_DEPTH = 2.0  # concavities of a region's outline at least this deep (pixels) are ends of candidate cuts
SPLIT_GAIN = 0.5  # the parts' total hull deficiency must be at most this share of the region's
SPLIT_OCCLUDED = 0.5  # at most this share of the region's hull deficiency may lie on other object-sized regions
NAME_AGREE = 0.5  # adjacent m regions whose mean colours give one chromatic name this share or more join in l
NEUTRAL_AGREE = 0.4  # regions whose top name is black or white with this share are kept apart from the rest (the
# neutral names' lightness bands are soft: the shaded face of a white object scores ~0.45 white)
NAME_MIN_AREA = 0.008  # regions under this share of the image are not kept apart by their black / white name
ANY_NAME = -2
LIGHTNESS_BINS = (-14.0, 0.25)  # log2 luminance of the first bin's lower edge, bin width: region histograms
SHADOW_STOPS = 2.0  # a region is named black only if its median luminance is this many stops below the image's
# (a cast shadow under ambient 0.3 of 1.05 is 1.8 stops; black paint is 2.4 stops below a dark grey floor)
_N_BINS = int(-LIGHTNESS_BINS[0] / LIGHTNESS_BINS[1])


class ClassicMaskGenerator:
    """MaskGenerator: Felzenszwalb regions (s) merged by colour into m and l; two-blob l regions split."""

    def __init__(
        self,
        scale: float = 100.0,
        sigma: float = 0.5,
        merge_m: float = 8.0,
        merge_l: float = 20.0,
        lightness_weight: float = 0.5,
        merge_names: bool = True,
        split_l: bool = True,
        min_area: float = 0.0005,
        max_size: int = 400,
    ) -> None:
        """scale, sigma: Felzenszwalb's parameters at 320x240 on CIELAB / 100 (scale grows with the image area);
        merge_m, merge_l: CIELAB distances between adjacent region means below which they merge;
        lightness_weight: weight of L* in segmentation and in that distance; merge_names: before that merge, join
        adjacent m regions that the palette names the same chromatic colour (a checkered or striped object, a
        lit and a shaded face); split_l: split l regions that are two convex blobs; min_area: smallest mask kept, as a fraction of the image;
        max_size: larger images are segmented downscaled to this longest side and the labels scaled back up
        (nearest), which keeps the time per image about constant (~0.15 s)."""
        self.name = "classic"
        self.scale = scale
        self.sigma = sigma
        self.merge_m = merge_m
        self.merge_l = merge_l
        self.lightness_weight = lightness_weight
        self.merge_names = merge_names
        self.split_l = split_l
        self._palette = PaletteEncoder()
        self.min_area = min_area
        self.max_size = max_size

    def options(self) -> dict[str, float | bool]:
        return {
            "scale": self.scale, "sigma": self.sigma, "merge_m": self.merge_m, "merge_l": self.merge_l,
            "lightness_weight": self.lightness_weight, "merge_names": self.merge_names, "split_l": self.split_l, "min_area": self.min_area,
            "max_size": self.max_size,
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
        lab = rgb2lab(image)
        lab[..., 0] *= self.lightness_weight
        s = felzenszwalb(lab / 100.0, scale=scale, sigma=self.sigma, min_size=min_size)
        smooth = gaussian_filter(lab, sigma=(1, 1, 0))
        if self.merge_names:
            namer = _LightnessNamer(self._palette, linear_image(image), int(NAME_MIN_AREA * h * w))
            m = _merge(smooth, s, self.merge_m, namer)
            l = _merge(smooth, _join_named(m, namer), self.merge_l, namer)
        else:
            m = _merge(smooth, s, self.merge_m)
            l = _merge(smooth, m, self.merge_l)
        if self.split_l:
            l = _split_blobs(l, int(SPLIT_AREA[0] * h * w), int(SPLIT_AREA[1] * h * w))
        if (h, w) == (full_h, full_w):
            return {"s": s, "m": m, "l": l}
        rows = np.minimum((np.arange(full_h) + 0.5) * h / full_h, h - 1).astype(int)
        cols = np.minimum((np.arange(full_w) + 0.5) * w / full_w, w - 1).astype(int)
        return {level: labels[rows][:, cols] for level, labels in (("s", s), ("m", m), ("l", l))}


def _merge(
    lab: np.ndarray,  # [H, W, 3] weighted CIELAB
    labels: np.ndarray,  # [H, W] int
    threshold: float,
    namer: _LightnessNamer | None = None,
) -> np.ndarray:
    """Hierarchically merge adjacent regions whose mean colours are closer than `threshold`; with `namer`, never
    a region named black or white with one named otherwise (their mean colours can be close in a dark room)."""
    labels = np.unique(labels, return_inverse=True)[1].reshape(labels.shape)  # ids 0..R-1
    merged = graph.merge_hierarchical(
        labels, _rag(lab, labels, namer), thresh=threshold, rag_copy=False, in_place_merge=True,
        merge_func=lambda g, src, dst: _merge_mean_color(g, src, dst, namer), weight_func=_weight_mean_color,
    )
    return merged


class _LightnessNamer:
    """Region statistics -> the name id of black or white where it is the palette's top name (with a share of
    NEUTRAL_AGREE), -1 for any other name, ANY_NAME for regions under `min_px` pixels. Black and white are told from grey by lightness
    relative to the scene, which mean colour distances, half-weighted on lightness, do not see; a small region (a
    dark spot of the floor, a highlight or a lighter stripe on a black object) is not sure enough of its name to
    keep it apart.

    A region is named as one colour: its mean chromaticity at its median luminance (`colours`). The mean of
    linear RGB is what a few highlights or a lighter pattern pull up (a glossy black sphere's mean reads grey);
    the median is the luminance of most of the region. A region's statistics are its linear RGB total and a
    histogram of its pixels' log2 luminance (LIGHTNESS_BINS), both of which add up when regions merge."""

    def __init__(self, palette: PaletteEncoder, linear: np.ndarray, min_px: int) -> None:  # linear [H, W, 3]
        self.palette, self.min_px = palette, min_px
        self.reference = scene_reference(linear)
        self.black, self.grey = palette.names.index("black"), palette.names.index("grey")
        self.neutral = np.array([self.black, palette.names.index("white")])
        self.linear = linear
        log_y = np.log2(np.maximum(luminance(linear), 2.0 ** LIGHTNESS_BINS[0]))
        self.bins = np.minimum(((log_y - LIGHTNESS_BINS[0]) / LIGHTNESS_BINS[1]).astype(np.int64), _N_BINS - 1)  # [H, W]

    def stats(self, labels: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
        """labels [H, W] ids 0..n-1 -> per region the linear RGB total [n, 3] and luminance histogram [n, B]."""
        flat = labels.ravel()
        total = np.stack([np.bincount(flat, weights=self.linear[..., c].ravel(), minlength=n) for c in range(3)], axis=1)
        hist = np.bincount(flat * _N_BINS + self.bins.ravel(), minlength=n * _N_BINS).reshape(n, _N_BINS)
        return total, hist.astype(np.float64)

    @staticmethod
    def colours(total: np.ndarray, hist: np.ndarray) -> np.ndarray:
        """[R, 3] linear RGB totals, [R, B] histograms -> [R, 3] each region's mean chromaticity at its median
        luminance."""
        count = hist.sum(axis=1)
        mean = total / count[:, None]
        median_bin = (np.cumsum(hist, axis=1) < 0.5 * count[:, None]).sum(axis=1)
        median_y = 2.0 ** (LIGHTNESS_BINS[0] + (median_bin + 0.5) * LIGHTNESS_BINS[1])
        return mean * (median_y / np.maximum(luminance(mean), 1e-12))[:, None]

    def top_names(self, total: np.ndarray, hist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """[R, 3], [R, B] -> each region's top name [R] and its share [R]; a region is black only where it is
        more than SHADOW_STOPS below the scene's median luminance (else grey): a cast shadow on the floor is
        dark, but not that dark."""
        colours = self.colours(total, hist)
        p = self.palette.assign(colours, self.reference)
        top = p.argmax(axis=1)
        shadow = (top == self.black) & (luminance(colours) > self.reference * 2.0 ** -SHADOW_STOPS)
        return np.where(shadow, self.grey, top), p.max(axis=1)

    def __call__(self, total: np.ndarray, hist: np.ndarray) -> np.ndarray:  # [R, 3], [R, B] -> [R] int
        top, share = self.top_names(total, hist)
        name = np.where(np.isin(top, self.neutral) & (share >= NEUTRAL_AGREE), top, -1)
        return np.where(hist.sum(axis=1) >= self.min_px, name, ANY_NAME)

    @staticmethod
    def apart(a: np.ndarray | int, b: np.ndarray | int) -> np.ndarray | bool:
        """Whether regions named a and b must not merge by mean colour."""
        return (a != b) & (a != ANY_NAME) & (b != ANY_NAME)

    def names(self, total: np.ndarray, hist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """[R, 3], [R, B] -> the top name [R] and whether it is sure and chromatic or black or white [R] bool."""
        top, share = self.top_names(total, hist)
        return top, (share >= NAME_AGREE) & (top != self.grey)


def _join_named(labels: np.ndarray, namer: _LightnessNamer) -> np.ndarray:
    """labels [H, W] int -> ids 0..R'-1: adjacent regions whose colours (`_LightnessNamer.colours`) get the same
    name, not grey, with a share of at least NAME_AGREE each are joined (union-find over the adjacent pairs).

    Mean colours that are close (what `_merge` joins) miss the two shades of a pattern and a lit and a shaded
    face; their names agree, since the palette names chroma and allows for shading. Grey is not joined this
    way: it is the name of most of a room.
    """
    labels = np.unique(labels, return_inverse=True)[1].reshape(labels.shape)
    n = int(labels.max()) + 1
    top, named = namer.names(*namer.stats(labels, n))
    parent = np.arange(n)

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for a, b in _adjacent_pairs(labels).tolist():
        if named[a] and named[b] and top[a] == top[b]:
            parent[root(a)] = root(b)
    roots = np.array([root(i) for i in range(n)])
    return np.unique(roots, return_inverse=True)[1][labels]


def _adjacent_pairs(labels: np.ndarray) -> np.ndarray:
    """[P, 2] sorted id pairs (a < b) of the regions of `labels` (ids 0..R-1) that touch (4-neighbours)."""
    n = int(labels.max()) + 1
    pairs = np.concatenate([
        np.stack([labels[:, :-1].ravel(), labels[:, 1:].ravel()], axis=1),
        np.stack([labels[:-1, :].ravel(), labels[1:, :].ravel()], axis=1),
    ])
    pairs = np.sort(pairs[pairs[:, 0] != pairs[:, 1]], axis=1)
    keys = np.unique(pairs[:, 0].astype(np.int64) * n + pairs[:, 1])  # 1-d unique: 10x faster than axis=0
    return np.stack([keys // n, keys % n], axis=1)


def _rag(lab: np.ndarray, labels: np.ndarray, namer: _LightnessNamer | None = None) -> graph.RAG:
    """The region adjacency graph of `labels` (ids 0..R-1) with mean colours, built with numpy; with `namer`,
    nodes also hold their linear colour total, luminance histogram and black / white name (`_LightnessNamer`).

    Same node and edge attributes as skimage.graph.rag_mean_color(mode="distance"), which walks the pixels
    in Python and takes ~0.3 s at 320x240.
    """
    n = int(labels.max()) + 1
    flat = labels.ravel()
    count = np.bincount(flat, minlength=n).astype(np.float64)
    total = np.stack([np.bincount(flat, weights=lab[..., c].ravel(), minlength=n) for c in range(3)], axis=1)
    named = namer is not None
    if named:
        total_linear, hist = namer.stats(labels, n)
        name = namer(total_linear, hist)
    pairs = _adjacent_pairs(labels)
    rag = graph.RAG()
    for i in range(n):
        extra = {"total linear": total_linear[i].copy(), "histogram": hist[i].copy(), "name": int(name[i])} if named else {"name": ANY_NAME}
        rag.add_node(i, labels=[i], **{"pixel count": count[i], "total color": total[i].copy(), "mean color": total[i] / count[i]}, **extra)
    mean = total / count[:, None]
    weights = np.linalg.norm(mean[pairs[:, 0]] - mean[pairs[:, 1]], axis=1)
    if named:
        weights = np.where(namer.apart(name[pairs[:, 0]], name[pairs[:, 1]]), np.inf, weights)
    for (a, b), wgt in zip(pairs.tolist(), weights.tolist()):
        rag.add_edge(a, b, weight=wgt)
    return rag


def _weight_mean_color(rag: graph.RAG, src: int, dst: int, n: int) -> dict[str, float]:
    a, b = rag.nodes[dst], rag.nodes[n]
    if _LightnessNamer.apart(a["name"], b["name"]):
        return {"weight": np.inf}
    return {"weight": float(np.linalg.norm(a["mean color"] - b["mean color"]))}


def _merge_mean_color(rag: graph.RAG, src: int, dst: int, namer: _LightnessNamer | None = None) -> None:
    node = rag.nodes[dst]
    node["total color"] += rag.nodes[src]["total color"]
    node["pixel count"] += rag.nodes[src]["pixel count"]
    node["mean color"] = node["total color"] / node["pixel count"]
    if namer is not None:
        node["total linear"] += rag.nodes[src]["total linear"]
        node["histogram"] += rag.nodes[src]["histogram"]
        names = {node["name"], rag.nodes[src]["name"]} - {ANY_NAME}
        if len(names) == 1 and ANY_NAME in (node["name"], rag.nodes[src]["name"]):
            node["name"] = names.pop()  # a small region does not change the name of the one it joins
        else:
            node["name"] = int(namer(node["total linear"][None], node["histogram"][None])[0])


def _split_blobs(labels: np.ndarray, min_px: int, max_px: int) -> np.ndarray:
    """labels [H, W] int -> the same partition with two-blob regions split into their convex parts.

    The objects this generator is for (and most objects) look convex, so a region that is clearly not convex
    but falls into convex parts when cut is most likely several objects. Each region of `min_px` to `max_px`
    pixels whose convex-hull deficiency is at least SPLIT_MIN_DEFICIENCY of its area gets two candidate cuts:
    along the straight line between two concavities of its outline at least SPLIT_DEPTH deep (the pair whose
    two sides are the most convex; an object behind another of about its width, where the region has no narrow
    place), and, where the deficiency is at least SPLIT_CONVEX of the area, into the watershed basins of its
    distance transform (one per maximum of height >= 1 px), adjacent basins merged back while their union stays
    convex (several blobs joined at narrow places). The candidate with the lower total deficiency is kept if
    every part has at least `min_px` pixels and the cut removes at least 1 - SPLIT_GAIN of the deficiency. An
    object partly hidden behind another looks the same, but there the missing part of its hull is covered by the
    object in front: a cut is dropped when more than SPLIT_OCCLUDED of the deficiency lies on other regions of
    object size (the floor or a wall around two touching objects is larger than `max_px`).
    """
    out = labels.copy()
    next_id = int(labels.max()) + 1
    sizes = np.bincount(labels.ravel())
    for r, box in enumerate(ndi.find_objects(labels + 1)):
        if box is None or not min_px <= sizes[r] <= max_px:
            continue
        region = np.pad(labels[box] == r, 1)  # [h + 2, w + 2]: the image border counts as the region's edge
        deficiency = _deficiency(region)
        if deficiency < SPLIT_MIN_DEFICIENCY * sizes[r]:
            continue
        candidates = [_concavity_cut(region, min_px)]
        if deficiency >= SPLIT_CONVEX * sizes[r]:
            candidates.append(_convex_parts(region))
        best, best_deficiency = None, SPLIT_GAIN * deficiency
        for parts in candidates:  # [h + 2, w + 2] ids 0..K-1, -1 outside; or None
            if parts is None or parts.max() < 1 or np.bincount(parts[region]).min() < min_px:
                continue
            total = sum(_deficiency(parts == i) for i in range(parts.max() + 1))
            if total <= best_deficiency:
                best, best_deficiency = parts, total
        if best is None:
            continue
        gap = convex_hull_image(region[1:-1, 1:-1]) & ~region[1:-1, 1:-1]
        around = labels[box][gap]
        object_sized = (sizes[around] >= min_px) & (sizes[around] <= max_px)
        if object_sized.sum() > SPLIT_OCCLUDED * gap.sum():
            continue
        view = out[box]
        best = best[1:-1, 1:-1]
        for i in range(1, best.max() + 1):
            view[best == i] = next_id
            next_id += 1
    return out


def _concavity_cut(region: np.ndarray, min_px: int) -> np.ndarray | None:
    """region [h, w] bool (False on its border) -> [h, w] int: 0 and 1 on the two sides of the best straight cut
    between two concavities of its outline (SPLIT_DEPTH deep or more), -1 outside; None if there is no such cut.

    A cut must run inside the region (90% of its pixels) and leave two pieces of at least `min_px` pixels; of
    those, the one whose sides have the least total hull deficiency is returned. The pixels of the cut line (and
    any crumbs it cuts off) go to the nearest of the two pieces.
    """
    contours, _ = cv2.findContours(region.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    contour = max(contours, key=cv2.contourArea)  # [N, 1, 2] (x, y)
    if len(contour) < 8:
        return None
    try:
        defects = cv2.convexityDefects(contour, cv2.convexHull(contour, returnPoints=False))
    except cv2.error:  # a self-touching outline
        return None
    if defects is None:
        return None
    defects = defects.reshape(-1, 4)  # [D, 4] start, end, farthest point (contour indices), depth * 256
    points = contour[defects[defects[:, 3] >= SPLIT_DEPTH * 256, 2], 0]  # [D', 2] the concavities (x, y)
    best, best_deficiency = None, np.inf
    for i in range(len(points)):
        for j in range(i + 1, len(points)):
            line = np.zeros(region.shape, np.uint8)
            cv2.line(line, tuple(points[i].tolist()), tuple(points[j].tolist()), 1, 1)
            line = line.astype(bool)
            if (line & region).sum() < 0.9 * line.sum():
                continue
            pieces, n = ndi.label(region & ~line)  # 4-connected: an 8-connected line separates them
            if n < 2:
                continue
            big = np.argsort(np.bincount(pieces.ravel())[1:])[::-1][:2] + 1  # the two largest pieces
            if (pieces == big[1]).sum() < min_px:
                continue
            seeds = np.where(pieces == big[0], 1, np.where(pieces == big[1], 2, 0))
            nearest = ndi.distance_transform_edt(seeds == 0, return_distances=False, return_indices=True)
            parts = np.where(region, seeds[nearest[0], nearest[1]] - 1, -1)
            total = _deficiency(parts == 0) + _deficiency(parts == 1)
            if total < best_deficiency:
                best, best_deficiency = parts, total
    return best


def _convex_parts(region: np.ndarray) -> np.ndarray:
    """region [h, w] bool (False on its border) -> [h, w] int: ids 0..K-1 of convex parts, -1 outside."""
    dist = ndi.distance_transform_edt(region)
    markers, n = ndi.label(h_maxima(dist, 1.0))
    if n < 2:
        return np.where(region, 0, -1)
    basins = watershed(-dist, markers, mask=region) - 1  # ids 0..n-1, -1 outside
    rag = graph.RAG()
    for i in range(n):
        part = basins == i
        rag.add_node(i, labels=[i], hull=_hull(part), **{"pixel count": float(part.sum())})
    for a, b in _adjacent_pairs(basins + 1).tolist():
        if a > 0:  # 0 is the outside
            rag.add_edge(a - 1, b - 1, weight=_union_deficiency(rag, a - 1, b - 1))
    merged = graph.merge_hierarchical(
        np.maximum(basins, 0), rag, thresh=SPLIT_CONVEX, rag_copy=False, in_place_merge=True,
        merge_func=_merge_hulls, weight_func=lambda g, src, dst, n: {"weight": _union_deficiency(g, dst, n)},
    )
    return np.where(region, merged, -1)


def _hull(mask: np.ndarray) -> np.ndarray:
    """[K, 1, 2] float32: convex hull (x, y) of the pixel squares of `mask`'s boundary pixels."""
    edge = mask & ~ndi.binary_erosion(mask)
    ys, xs = np.nonzero(edge)
    corners = np.stack([xs, ys], axis=1).astype(np.float32)[:, None, :] + np.float32([[0, 0], [1, 0], [0, 1], [1, 1]])
    return cv2.convexHull(corners.reshape(-1, 1, 2))


def _deficiency(mask: np.ndarray) -> float:
    """Area of the convex hull of `mask`'s pixel squares that `mask` does not cover, in pixels."""
    return cv2.contourArea(_hull(mask)) - float(mask.sum())


def _union_deficiency(rag: graph.RAG, a: int, b: int) -> float:
    """Hull deficiency of the union of parts a and b, as a share of its area."""
    na, nb = rag.nodes[a], rag.nodes[b]
    area = na["pixel count"] + nb["pixel count"]
    return (cv2.contourArea(cv2.convexHull(np.concatenate([na["hull"], nb["hull"]]))) - area) / area


def _merge_hulls(rag: graph.RAG, src: int, dst: int) -> None:
    node = rag.nodes[dst]
    node["hull"] = cv2.convexHull(np.concatenate([node["hull"], rag.nodes[src]["hull"]]))
    node["pixel count"] += rag.nodes[src]["pixel count"]


def _masks(labels: np.ndarray, min_px: int) -> list[np.ndarray]:
    ids, counts = np.unique(labels, return_counts=True)
    return [labels == i for i, c in zip(ids, counts) if c >= min_px]
