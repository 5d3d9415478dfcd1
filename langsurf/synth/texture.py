"""Procedural solid textures: value noise in 3D and the albedo of each kind of surface.

Textures are functions of the world position of a surface point (no UV maps), so every view sees the same
albedo at the same point, which is what SfM and a 3DGS fit need. Object albedo keeps the hue and chroma of the
object's named colour and varies only its CIELAB lightness, so the colour name stays unambiguous.
"""

from __future__ import annotations

import numpy as np
from skimage.color import lab2rgb, rgb2lab


class ValueNoise:
    """Lattice value noise in 3D, smooth (smoothstep-interpolated), values in [0, 1]; seeded and deterministic."""

    def __init__(self, rng: np.random.Generator) -> None:
        perm = rng.permutation(256)
        self._perm = np.concatenate([perm, perm]).astype(np.int32)  # [512]
        self._values = rng.random(256).astype(np.float32)  # [256]

    def __call__(self, p: np.ndarray, frequency: float) -> np.ndarray:
        """p [N, 3] world points -> [N] float32 noise at `frequency` lattice cells per world unit."""
        q = p * frequency
        cell = np.floor(q)
        f = (q - cell).astype(np.float32)
        f = f * f * (3.0 - 2.0 * f)
        g = 1.0 - f
        i0 = cell.astype(np.int64).astype(np.int32) & 255  # [N, 3]
        i1 = (i0 + 1) & 255
        perm, values = self._perm, self._values
        hx = (perm[i0[:, 0]], perm[i1[:, 0]])
        out = np.zeros(len(p), np.float32)
        for dx in (0, 1):
            wx = f[:, 0] if dx else g[:, 0]
            for dy in (0, 1):
                wxy = wx * (f[:, 1] if dy else g[:, 1])
                hy = perm[hx[dx] + (i1[:, 1] if dy else i0[:, 1])]
                out += wxy * (g[:, 2] * values[perm[hy + i0[:, 2]]] + f[:, 2] * values[perm[hy + i1[:, 2]]])
        return out

    def fbm(self, p: np.ndarray, frequency: float, octaves: int, gain: float = 0.6) -> np.ndarray:
        """Sum of `octaves` octaves from `frequency` up (each doubling), [N] in about [-1, 1]."""
        total, amplitude, norm = np.zeros(len(p), np.float32), 1.0, 0.0
        for k in range(octaves):
            # A fixed irrational offset per octave keeps lattice points of different octaves from lining up.
            total += amplitude * (2.0 * self(p + 17.31 * (k + 1), frequency * 2**k) - 1.0)
            norm += amplitude
            amplitude *= gain
        return total / norm


def _smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _lab_to_srgb(L: np.ndarray, lab: np.ndarray) -> np.ndarray:
    """[N] lightness with a fixed [3] colour's a*, b* -> [N, 3] sRGB in [0, 1] (out-of-gamut values clipped)."""
    pts = np.empty((len(L), 3))
    pts[:, 0] = np.clip(L, 0.0, 100.0)
    pts[:, 1:] = lab[1:]
    return np.clip(lab2rgb(pts[None])[0], 0.0, 1.0)


def srgb_lab(rgb: tuple[int, int, int]) -> np.ndarray:
    """8-bit sRGB -> [3] CIELAB (D65)."""
    return rgb2lab(np.asarray(rgb, np.float64)[None, None] / 255.0)[0, 0]


def object_albedo(noise: ValueNoise, p: np.ndarray, rgb: tuple[int, int, int], offset: np.ndarray) -> np.ndarray:
    """Albedo [N, 3] sRGB of an object of named colour `rgb` at points p [N, 3].

    Multi-scale blotches plus darker speckles, lightness only (about -13..+7 L*), so that SIFT finds features
    at every scale while the hue stays the object's.
    """
    lab = srgb_lab(rgb)
    q = p + offset
    blotch = noise.fbm(q, 3.0, 5)  # 3..48 cycles per metre
    speckle = _smoothstep(0.62, 0.72, noise(q, 14.0))
    L = lab[0] + 9.0 * blotch - 6.0 * speckle
    return _lab_to_srgb(L, lab)


def floor_albedo(noise: ValueNoise, p: np.ndarray, lab: np.ndarray, tile: float) -> np.ndarray:
    """Tiled floor: square tiles of side `tile` with a lightness per tile, dark grout lines and stone-like noise."""
    ij = np.floor(p[:, :2] / tile)
    per_tile = noise(np.column_stack([ij, np.zeros(len(p))]), 1.0) - 0.5  # lattice value: one per tile
    local = p[:, :2] / tile - ij
    edge = np.minimum(local, 1.0 - local).min(axis=1) * tile
    grout = 1.0 - _smoothstep(0.006, 0.014, edge)
    L = lab[0] + 22.0 * per_tile + 10.0 * noise.fbm(p, 2.0, 5) - 25.0 * grout
    return _lab_to_srgb(L, lab)


def wall_albedo(noise: ValueNoise, p: np.ndarray, lab: np.ndarray, along: np.ndarray, bricks: bool) -> np.ndarray:
    """A wall: brick courses (a lightness per brick, mortar lines) or plaster with large stains, plus fine noise.

    `along` [3] is the wall's horizontal direction, so bricks run along it.
    """
    u, v = p @ along, p[:, 2]
    fine = noise.fbm(p, 3.0, 4)
    if bricks:
        bw, bh = 0.36, 0.16
        row = np.floor(v / bh)
        col = np.floor(u / bw + 0.5 * (row % 2))
        per_brick = noise(np.column_stack([col, row, np.full(len(p), 7.0)]), 1.0) - 0.5  # one per brick
        lu, lv = u / bw + 0.5 * (row % 2) - col, v / bh - row
        edge = np.minimum(np.minimum(lu, 1.0 - lu) * bw, np.minimum(lv, 1.0 - lv) * bh)
        mortar = 1.0 - _smoothstep(0.008, 0.016, edge)
        L = lab[0] + 26.0 * per_brick + 8.0 * fine - 22.0 * mortar
    else:
        stains = noise.fbm(p, 0.8, 3)
        L = lab[0] + 18.0 * stains + 10.0 * fine
    return _lab_to_srgb(L, lab)
