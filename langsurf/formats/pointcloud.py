"""Point cloud PLY: the 3D answer of `query --out` and the labelled ground truth that `evaluate` reads.

Written: binary little-endian, one `vertex` element with `x y z` (float), `red green blue` (uchar) and
`relevancy` (float), the properties MeshLab, CloudCompare and Open3D read.
Read (labelled ground truth): any PLY with `x y z` and an integer `label` per vertex (ScanNet's
`*_vh_clean_2.labels.ply` layout), binary or ascii.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from langsurf.errors import LangsurfError
from langsurf.formats.common import atomic_path
from langsurf.formats.gaussians import _read_header, _read_vertices

FORMAT_VERSION = 1


def write(
    path: str | os.PathLike,
    points: np.ndarray,  # [N, 3]
    rgb: np.ndarray,  # [N, 3] in [0, 1]
    relevancy: np.ndarray,  # [N]
) -> None:
    """Write atomically."""
    n = len(points)
    table = np.empty(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("relevancy", "<f4")])
    for i, axis in enumerate("xyz"):
        table[axis] = points[:, i]
    colours = np.clip(np.round(np.asarray(rgb) * 255.0), 0, 255).astype(np.uint8)
    for i, channel in enumerate(("red", "green", "blue")):
        table[channel] = colours[:, i]
    table["relevancy"] = relevancy
    header = [
        "ply", "format binary_little_endian 1.0", f"element vertex {n}",
        "property float x", "property float y", "property float z",
        "property uchar red", "property uchar green", "property uchar blue", "property float relevancy", "end_header",
    ]
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(table.tobytes())


def read_labelled(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """(points [N, 3] float64, labels [N] int64) of a PLY with x y z and an integer `label`."""
    path = Path(path)
    header = _read_header(path)
    props = dict(next((p for name, _, p in header.elements if name == "vertex"), []))
    missing = [p for p in ("x", "y", "z", "label") if p not in props]
    if missing:
        raise LangsurfError(f"{path}: a labelled point cloud needs vertex properties x y z label; missing {', '.join(missing)}")
    if props["label"][0] not in "iu":
        raise LangsurfError(f"{path}: property label is {props['label']}, not an integer type; write it as int or ushort")
    v = _read_vertices(path, header)
    points = np.stack([np.asarray(v[a], dtype=np.float64) for a in "xyz"], axis=1)
    return points, np.asarray(v["label"], dtype=np.int64)


def read(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(points [N, 3], rgb [N, 3] uint8, relevancy [N]) of a PLY this module wrote."""
    path = Path(path)
    header = _read_header(path)
    v = _read_vertices(path, header)
    try:
        return (np.stack([v[a] for a in "xyz"], 1), np.stack([v[c] for c in ("red", "green", "blue")], 1), np.asarray(v["relevancy"]))
    except ValueError as e:
        raise LangsurfError(f"{path}: not a langsurf query point cloud ({e})") from e
