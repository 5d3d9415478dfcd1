"""Reading a synthetic scene's ground truth back, and scoring a reconstructed surface against it.

Surface scores (as in mesh benchmarks such as DTU/Tanks and Temples): with d_p the distance of each predicted
point to the nearest ground-truth point and d_g the reverse, Chamfer = (mean d_p + mean d_g) / 2, precision =
share of d_p <= tau, recall = share of d_g <= tau, F = 2PR / (P + R).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from langsurf.errors import LangsurfError

VISIBLE_TOLERANCE = 0.02  # a point is seen when its camera z is within this share of the ground-truth depth


@dataclass
class SurfacePoints:
    xyz: np.ndarray  # [P, 3] float32, world
    label: np.ndarray  # [P] int32 category id, -1 = room
    instance: np.ndarray  # [P] int32 instance id, -1 = room


def read_points(scene_dir: Path) -> SurfacePoints:
    """OUT/gt/points.ply of `langsurf synth OUT`."""
    path = scene_dir / "gt/points.ply"
    if not path.is_file():
        raise LangsurfError(f"{path}: not found; ground truth exists only for scenes made by `langsurf synth`")
    with open(path, "rb") as f:
        header = []
        while not header or header[-1] != "end_header":
            header.append(f.readline().decode("ascii").strip())
        body = f.read()
    n = int(next(h for h in header if h.startswith("element vertex")).split()[-1])
    dtype = [("xyz", "<f4", 3), ("n", "<f4", 3), ("rgb", "u1", 3), ("label", "<i4"), ("instance", "<i4")]
    v = np.frombuffer(body, dtype=dtype, count=n)
    return SurfacePoints(v["xyz"].copy(), v["label"].copy(), v["instance"].copy())


def visible(scene_dir: Path, xyz: np.ndarray, view_names: list[str]) -> np.ndarray:
    """[P] bool: the points that at least one of the named views (image names) sees, by its ground-truth depth."""
    meta = json.loads((scene_dir / "gt/scene.json").read_text())
    cam = meta["camera"]
    seen = np.zeros(len(xyz), dtype=bool)
    for view in meta["views"]:
        if view["name"] not in view_names:
            continue
        depth = np.load(scene_dir / "gt/depth" / f"{Path(view['name']).stem}.npy")
        c = xyz @ np.asarray(view["R"]).T + np.asarray(view["t"])
        z = np.maximum(c[:, 2], 1e-9)
        u = np.floor(cam["fx"] * c[:, 0] / z + cam["cx"]).astype(np.int64)
        v = np.floor(cam["fy"] * c[:, 1] / z + cam["cy"]).astype(np.int64)
        inside = (c[:, 2] > 0) & (u >= 0) & (u < cam["width"]) & (v >= 0) & (v < cam["height"])
        d = np.zeros(len(xyz))
        d[inside] = depth[v[inside], u[inside]]
        seen |= inside & (d > 0) & (np.abs(d - c[:, 2]) <= VISIBLE_TOLERANCE * d)
    return seen


FLOOR, WALLS, NO_SURFACE = -2, -3, -9  # surface_owners' labels besides the instance ids


def surface_owners(
    positions: np.ndarray,  # [N, 3] Gaussian centres
    points: SurfacePoints,
    tau: float,
) -> np.ndarray:
    """[N] int: the object (instance id) whose ground-truth points come nearest, when one lies within tau;
    otherwise FLOOR or WALLS when a room point lies within tau (the floor is the plane z = 0); else NO_SURFACE.

    Objects come first: a Gaussian within tau of an object's surface is that object's (the issue's "within tau
    of C's surface"), even where the floor it stands on is as near; the room is sampled 40x sparser than the
    objects, so the nearest sample alone would hand such Gaussians to the floor or to the object at random.
    Each Gaussian has one owner, so no share counts a Gaussian twice."""
    owner = np.full(len(positions), NO_SURFACE, dtype=np.int64)
    room = points.instance < 0
    for part, labels in ((room, np.where(points.xyz[room, 2] <= 1e-3, FLOOR, WALLS)), (~room, points.instance[~room])):
        if part.any():
            d, i = cKDTree(points.xyz[part]).query(positions)
            owner = np.where(d <= tau, labels[i], owner)  # objects last, so they win
    return owner


@dataclass
class SurfaceScores:
    chamfer: float  # mean of both directions' mean nearest distance
    precision: float
    recall: float
    fscore: float


def surface_scores(predicted: np.ndarray, ground_truth: np.ndarray, tau: float) -> SurfaceScores:
    """Scores of predicted surface points [P, 3] against ground-truth points [G, 3] (module docstring)."""
    if len(predicted) == 0 or len(ground_truth) == 0:
        raise LangsurfError(f"surface scores need points on both sides, got {len(predicted)} predicted and {len(ground_truth)} ground-truth")
    d_p, _ = cKDTree(ground_truth).query(predicted, k=1)
    d_g, _ = cKDTree(predicted).query(ground_truth, k=1)
    p, r = float(np.mean(d_p <= tau)), float(np.mean(d_g <= tau))
    return SurfaceScores(float(d_p.mean() + d_g.mean()) / 2, p, r, 0.0 if p + r == 0 else 2 * p * r / (p + r))
