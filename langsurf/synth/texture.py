"""Procedural textures: value noise and the albedo of each kind of surface.

Textures are functions of the world position of a surface point (no UV maps), so every view sees the same
albedo at the same point, which is what SfM and a 3DGS fit need. Room surfaces are flat and use 2D noise in
their own plane; objects use solid (3D) noise. Object albedo keeps the a*, b* of the object's named colour and
varies only its CIELAB lightness, so the colour name stays unambiguous. Albedos are returned in linear RGB.
"""

from __future__ import annotations

import numpy as np

_T2, _T3 = 256, 64  # periods (lattice cells) of the 2D and 3D value tables
_XYZ_TO_LINEAR_RGB = np.array([[3.2404542, -1.5371385, -0.4985314], [-0.9692660, 1.8760108, 0.0415560], [0.0556434, -0.2040259, 1.0572252]], np.float32)
_WHITE_D65 = np.array([0.95047, 1.0, 1.08883], np.float32)


class ValueNoise:
    """Lattice value noise from seeded random tables, smoothstep-interpolated, values in [0, 1]."""

    def __init__(self, rng: np.random.Generator) -> None:
        self._table2 = rng.random(_T2 * _T2).astype(np.float32)  # [T2 * T2]
        self._table3 = rng.random(_T3**3).astype(np.float32)  # [T3 ** 3]

    def cell(self, ij: np.ndarray) -> np.ndarray:
        """Integer 2D cells ij [N, 2] -> [N] one random value in [0, 1) per cell (a tile, a brick)."""
        i = ij.astype(np.int32) & (_T2 - 1)
        return self._table2[i[:, 0] * _T2 + i[:, 1]]

    def noise2(self, uv: np.ndarray, frequency: float) -> np.ndarray:
        """uv [N, 2] -> [N] float32 noise at `frequency` lattice cells per world unit."""
        q = uv * frequency
        c = np.floor(q)
        f = (q - c).astype(np.float32)
        f = f * f * (3.0 - 2.0 * f)
        i0 = c.astype(np.int32) & (_T2 - 1)  # the periods are powers of two: & wraps negatives too
        i1 = (i0 + 1) & (_T2 - 1)
        t = self._table2
        r0, r1 = i0[:, 0] * _T2, i1[:, 0] * _T2
        a = t[r0 + i0[:, 1]] + f[:, 1] * (t[r0 + i1[:, 1]] - t[r0 + i0[:, 1]])
        b = t[r1 + i0[:, 1]] + f[:, 1] * (t[r1 + i1[:, 1]] - t[r1 + i0[:, 1]])
        return a + f[:, 0] * (b - a)

    def noise3(self, p: np.ndarray, frequency: float) -> np.ndarray:
        """p [N, 3] -> [N] float32 noise at `frequency` lattice cells per world unit."""
        q = p * frequency
        c = np.floor(q)
        f = (q - c).astype(np.float32)
        f = f * f * (3.0 - 2.0 * f)
        i0 = c.astype(np.int32) & (_T3 - 1)
        i1 = (i0 + 1) & (_T3 - 1)
        t = self._table3
        out = np.zeros(len(p), np.float32)
        for ix, wx in ((i0[:, 0], 1.0 - f[:, 0]), (i1[:, 0], f[:, 0])):
            for iy, wy in ((i0[:, 1], 1.0 - f[:, 1]), (i1[:, 1], f[:, 1])):
                row = (ix * _T3 + iy) * _T3
                out += wx * wy * (t[row + i0[:, 2]] + f[:, 2] * (t[row + i1[:, 2]] - t[row + i0[:, 2]]))
        return out

    def fbm(self, x: np.ndarray, frequency: float, octaves: int, gain: float = 0.6) -> np.ndarray:
        """Octaves from `frequency` up (each doubling) of noise2 (x [N, 2]) or noise3 (x [N, 3]), [N] in about
        [-1, 1]."""
        noise = self.noise2 if x.shape[1] == 2 else self.noise3
        total, amplitude, norm = np.zeros(len(x), np.float32), 1.0, 0.0
        for k in range(octaves):
            # An irrational offset per octave keeps the lattices of different octaves from lining up.
            total += amplitude * (2.0 * noise(x + 17.31 * (k + 1), frequency * 2**k) - 1.0)
            norm += amplitude
            amplitude *= gain
        return total / norm


def _smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def spots(noise: ValueNoise, x: np.ndarray, frequency: float, coverage: float) -> np.ndarray:
    """[N] in [0, 1]: blobs of about 1/frequency covering roughly `coverage` of the surface (SIFT's blobs)."""
    n = noise.noise2(x, frequency) if x.shape[1] == 2 else noise.noise3(x, frequency)
    edge = 1.0 - 0.55 * coverage - 0.25
    return _smoothstep(edge - 0.06, edge + 0.06, n)


def lab_to_linear(L: np.ndarray, lab: np.ndarray) -> np.ndarray:
    """Lightness [N] with the a*, b* of a fixed CIELAB colour lab [3] -> linear RGB [N, 3] clipped to [0, 1]."""
    fy = (np.clip(L, 0.0, 100.0).astype(np.float32) + 16.0) / 116.0
    f = np.stack([fy + np.float32(lab[1] / 500.0), fy, fy - np.float32(lab[2] / 200.0)], axis=1)
    xyz = np.where(f > 6 / 29, f * f * f, np.float32(3 * (6 / 29) ** 2) * (f - np.float32(4 / 29))) * _WHITE_D65
    return np.clip(xyz @ _XYZ_TO_LINEAR_RGB.T, 0.0, 1.0)


def srgb_to_lab(rgb: tuple[int, int, int]) -> np.ndarray:
    """8-bit sRGB -> [3] CIELAB (D65)."""
    c = np.asarray(rgb, np.float64) / 255.0
    linear = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    xyz = np.linalg.solve(_XYZ_TO_LINEAR_RGB.astype(np.float64), linear) / _WHITE_D65
    f = np.where(xyz > (6 / 29) ** 3, np.cbrt(xyz), xyz / (3 * (6 / 29) ** 2) + 4 / 29)
    return np.array([116 * f[1] - 16, 500 * (f[0] - f[1]), 200 * (f[1] - f[2])])


def object_albedo(noise: ValueNoise, p: np.ndarray, lab: np.ndarray, pattern: str = "plain", shade: float = 0.0, size: float = 0.09) -> np.ndarray:
    """Linear albedo [N, 3] of an object of CIELAB base colour lab [3] at (offset) points p [N, 3]:
    multi-scale blotches and darker speckles, lightness only (about -22..+10 L*), and a pattern painted in a
    second shade (L* + `shade`, same a*, b*): "checker" (solid cubes of side `size`), "stripes" (horizontal
    bands `size` wide), "blotches" (noise blobs of about `size`) or "plain" (none)."""
    L = lab[0] + 10.0 * noise.fbm(p, 3.0, 4) - 10.0 * spots(noise, p, 11.0, 0.3) - 7.0 * spots(noise, p + 5.3, 18.0, 0.3)
    if pattern == "checker":
        L = L + shade * (np.floor(p / size).astype(np.int64).sum(axis=1) % 2)
    elif pattern == "stripes":
        L = L + shade * (np.floor(p[:, 2] / size).astype(np.int64) % 2)
    elif pattern == "blotches":
        L = L + shade * spots(noise, p + 2.9, 1.0 / size, 0.45)
    return lab_to_linear(L, lab)


def floor_albedo(noise: ValueNoise, xy: np.ndarray, lab: np.ndarray, tile: float) -> np.ndarray:
    """Terrazzo tiles: square tiles of side `tile` with a lightness each, dark grout lines, dark and light chips
    and a stone-like mottling. xy [N, 2] floor coordinates."""
    ij = np.floor(xy / tile)
    local = xy / tile - ij
    edge = np.minimum(local, 1.0 - local).min(axis=1) * tile
    grout = 1.0 - _smoothstep(0.008, 0.02, edge)
    L = (lab[0] + 16.0 * (noise.cell(ij) - 0.5) + 8.0 * noise.fbm(xy, 2.0, 4) - 18.0 * grout
         - 18.0 * spots(noise, xy, 14.0, 0.25) + 14.0 * spots(noise, xy + 3.7, 10.0, 0.2))
    return lab_to_linear(L, lab)


def wall_albedo(noise: ValueNoise, uz: np.ndarray, lab: np.ndarray, bricks: bool) -> np.ndarray:
    """A wall, uz [N, 2] (horizontal position along the wall, height): brick courses (a lightness per brick,
    mortar lines) or plaster with large stains, both with spots and fine noise."""
    u, z = uz[:, 0], uz[:, 1]
    detail = 7.0 * noise.fbm(uz, 3.0, 4) - 16.0 * spots(noise, uz, 12.0, 0.25)
    if bricks:
        bw, bh = 0.36, 0.16
        row = np.floor(z / bh)
        shifted = u / bw + 0.5 * (row % 2)
        col = np.floor(shifted)
        lu, lz = shifted - col, z / bh - row
        edge = np.minimum(np.minimum(lu, 1.0 - lu) * bw, np.minimum(lz, 1.0 - lz) * bh)
        mortar = 1.0 - _smoothstep(0.008, 0.016, edge)
        L = lab[0] + 28.0 * (noise.cell(np.stack([col, row], axis=1)) - 0.5) - 22.0 * mortar + detail
    else:
        L = lab[0] + 18.0 * noise.fbm(uz, 0.8, 3) + 12.0 * spots(noise, uz + 9.1, 6.0, 0.3) + detail
    return lab_to_linear(L, lab)
