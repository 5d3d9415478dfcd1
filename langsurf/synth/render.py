"""Ray casting of a layout with open3d's RaycastingScene (headless): colour, z-depth, normals, instances.

Shading is albedo x (ambient + sun x cos(normal, light), the sun's part zero in cast shadows), view-independent,
so a Gaussian fit without view-dependent colour can reproduce the images exactly; with `specular` > 0, glossy
objects also get white Blinn-Phong highlights where the sun reaches them, which depend on the view. Pixel (i, j) covers [i, i+1] x [j, j+1] in COLMAP's
convention; colour averages `supersample`^2 rays spread over the pixel, ground truth uses the centre ray.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from langsurf.synth.layout import PATTERN_SIZE, Layout
from langsurf.synth.texture import ValueNoise, floor_albedo, object_albedo, srgb_to_lab, wall_albedo

SHININESS = 40.0  # Blinn-Phong exponent of the highlights
_SHADOW_OFFSET = 1e-3  # metres along the normal before a shadow ray starts (avoids self-hits)


@dataclass
class ViewRender:
    color: np.ndarray  # [H, W, 3] uint8 sRGB
    depth: np.ndarray  # [H, W] float32 camera z of the centre ray's hit, 0 where nothing is hit
    normal: np.ndarray  # [H, W, 3] float32 unit camera-space normal facing the camera, 0 where nothing is hit
    instance: np.ndarray  # [H, W] int16 instance id, -1 for the room and where nothing is hit
    surface: np.ndarray  # [H, W] int16 index into Layout.surfaces, -1 where nothing is hit


class Renderer:
    """Casts rays into one layout; holds the acceleration structure and the texture noise."""

    def __init__(self, layout: Layout) -> None:
        self.layout = layout
        self._scene = o3d.t.geometry.RaycastingScene()
        ids = [self._scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(s.mesh)) for s in layout.surfaces]
        self._surface_of_geometry = np.full(max(ids) + 2, -1, np.int64)
        self._surface_of_geometry[ids] = np.arange(len(ids))
        # geometry id INVALID_ID (2**32 - 1) for a miss maps to the last slot, -1
        self._invalid = o3d.t.geometry.RaycastingScene.INVALID_ID
        self._noise = ValueNoise(np.random.default_rng([layout.config.seed, 1]))
        # per surface: a shift of the texture coordinates, so no two surfaces look alike
        self._offsets = np.random.default_rng([layout.config.seed, 2]).uniform(-50, 50, (len(layout.surfaces), 3))
        self._object_lab = [srgb_to_lab(i.rgb) for i in layout.instances]

    def render(self, R: np.ndarray, t: np.ndarray) -> ViewRender:
        """One view with world-to-camera pose R [3, 3], t [3] and the layout's intrinsics and size."""
        cfg = self.layout.config
        W, H, ss = cfg.width, cfg.height, cfg.supersample
        centre = -R.T @ t
        sub = (np.arange(ss) + 0.5) / ss
        u = (np.arange(W)[:, None] + sub[None, :]).reshape(-1)  # [W * ss]
        v = (np.arange(H)[:, None] + sub[None, :]).reshape(-1)  # [H * ss]
        rgb = self.shade_rays(centre, self._directions(R, u, v))
        color = rgb.reshape(H, ss, W, ss, 3).mean(axis=(1, 3))
        color = np.round(255.0 * np.clip(color, 0.0, 1.0)).astype(np.uint8)

        dirs = self._directions(R, np.arange(W) + 0.5, np.arange(H) + 0.5)  # [H * W, 3], camera z component 1
        hit = self._cast(centre, dirs)
        valid = hit["surface"] >= 0
        depth = np.where(valid, hit["t"], 0.0)  # z-depth, since each direction has unit camera z
        normal = np.where(valid[:, None], hit["normal"] @ R.T, 0.0)
        instance = np.where(valid, self._instance_of(hit["surface"]), -1)
        return ViewRender(
            color=color,
            depth=depth.reshape(H, W).astype(np.float32),
            normal=normal.reshape(H, W, 3).astype(np.float32),
            instance=instance.reshape(H, W).astype(np.int16),
            surface=hit["surface"].reshape(H, W).astype(np.int16),
        )

    def _directions(self, R: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Pixel coordinates u [W'], v [H'] -> world ray directions [H' * W', 3] (row-major), camera z = 1."""
        K = self.layout.K
        cam = np.ones((len(v), len(u), 3))
        cam[:, :, 0] = (u - K[0, 2]) / K[0, 0]
        cam[:, :, 1] = ((v - K[1, 2]) / K[1, 1])[:, None]
        return cam.reshape(-1, 3) @ R  # rows: R^T @ (K^-1 [u, v, 1])

    def _instance_of(self, surface: np.ndarray) -> np.ndarray:
        table = np.array([s.instance for s in self.layout.surfaces] + [-1])
        return table[surface]

    def _cast(self, origin: np.ndarray, dirs: np.ndarray) -> dict[str, np.ndarray]:
        """Rays from one origin -> t [N] (in units of |dir|), surface [N] (-1: miss), points [N, 3] and unit
        normals [N, 3] oriented against the ray."""
        rays = np.concatenate([np.broadcast_to(origin, dirs.shape), dirs], axis=1).astype(np.float32)
        ans = self._scene.cast_rays(o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy().astype(np.float64)
        gid = ans["geometry_ids"].numpy().astype(np.int64)
        surface = np.where(gid == self._invalid, -1, self._surface_of_geometry[np.minimum(gid, len(self._surface_of_geometry) - 1)])
        t = np.where(surface >= 0, t, 0.0)
        points = origin + t[:, None] * dirs
        face = ans["primitive_normals"].numpy().astype(np.float64)
        face = np.where((np.sum(face * dirs, axis=1) > 0)[:, None], -face, face)
        normal = self.surface_normals(points, surface, face)
        # Room planes are seen from inside (flip towards the ray); at grazing rays the analytic normal of a
        # sphere or cylinder can face away from the camera: the face normal stands in there.
        normal = np.where((np.sum(normal * dirs, axis=1) > 0)[:, None], face, normal)
        return {"t": t, "surface": surface, "points": points, "normal": normal}

    def surface_normals(self, points: np.ndarray, surface: np.ndarray, face: np.ndarray) -> np.ndarray:
        """The true surface normal: analytic on spheres and cylinder sides, the face normal on flat faces."""
        normal = face.copy()
        for s, surf in enumerate(self.layout.surfaces):
            if surf.kind not in ("sphere", "cylinder"):
                continue
            m = surface == s
            c = np.asarray(self.layout.instances[surf.instance].center)
            d = points[m] - c
            if surf.kind == "cylinder":
                side = np.abs(face[m, 2]) < 0.5
                d = np.where(side[:, None], d * [1.0, 1.0, 0.0], face[m])
            normal[m] = d / np.linalg.norm(d, axis=1, keepdims=True)
        return normal

    def shade_rays(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Rays from one origin -> sRGB [N, 3] in [0, 1]; misses are black."""
        hit = self._cast(origin, dirs)
        return self.shade_points(hit["points"], hit["normal"], hit["surface"], view=origin)

    def shade_points(self, points: np.ndarray, normals: np.ndarray, surface: np.ndarray, view: np.ndarray | None = None) -> np.ndarray:
        """Surface points [N, 3] with unit normals [N, 3] (facing the viewer) on surfaces [N] -> sRGB [N, 3];
        `view` [3], the eye, adds the specular highlights (None: the view-independent colour)."""
        albedo = np.zeros((len(points), 3), np.float32)  # linear RGB
        lay = self.layout
        points32 = points.astype(np.float32)  # texture coordinates: float32 is precise enough and faster
        for s, surf in enumerate(lay.surfaces):
            m = surface == s
            if not m.any():
                continue
            p, shift = points32[m], self._offsets[s].astype(np.float32)
            if surf.instance >= 0:
                inst = lay.instances[surf.instance]
                albedo[m] = object_albedo(self._noise, p + shift, self._object_lab[surf.instance], inst.pattern, inst.pattern_shade, PATTERN_SIZE)
            elif surf.kind == "floor":
                albedo[m] = floor_albedo(self._noise, p[:, :2], surf.lab, tile=0.5)
            else:
                albedo[m] = wall_albedo(self._noise, np.stack([p @ surf.along, p[:, 2]], axis=1) + shift[:2], surf.lab, surf.bricks)
        lit = np.clip(normals @ lay.light, 0.0, None)
        front = (surface >= 0) & (lit > 0)
        rays = np.concatenate([points[front] + _SHADOW_OFFSET * normals[front], np.broadcast_to(lay.light, (front.sum(), 3))], axis=1)
        occluded = self._scene.test_occlusions(o3d.core.Tensor(rays.astype(np.float32))).numpy()
        lit[np.flatnonzero(front)[occluded]] = 0.0
        shade = lay.config.ambient + lay.config.sun * lit
        linear = albedo * shade[:, None].astype(np.float32)
        if view is not None and lay.config.specular > 0:
            linear += lay.config.specular * self._highlight(points, normals, surface, view, lit > 0)[:, None]
        return np.where((surface >= 0)[:, None], _linear_to_srgb(linear), 0.0)


    def _highlight(self, points: np.ndarray, normals: np.ndarray, surface: np.ndarray, view: np.ndarray, sunlit: np.ndarray) -> np.ndarray:
        """[N] Blinn-Phong highlight cos(normal, half vector)^SHININESS on sunlit points of glossy objects."""
        glossy = np.array([s.instance >= 0 and self.layout.instances[s.instance].glossy for s in self.layout.surfaces] + [False])
        on = sunlit & glossy[surface]
        out = np.zeros(len(points), np.float32)
        eye = view - points[on]
        half = eye / np.linalg.norm(eye, axis=1, keepdims=True) + self.layout.light
        half /= np.linalg.norm(half, axis=1, keepdims=True)
        out[on] = np.clip(np.sum(normals[on] * half, axis=1), 0.0, None) ** SHININESS
        return out


def _linear_to_srgb(c: np.ndarray) -> np.ndarray:
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * np.power(np.clip(c, 0.0031308, None), 1 / 2.4) - 0.055)
