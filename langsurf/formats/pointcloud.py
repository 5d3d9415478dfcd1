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
from langsurf.formats import ply

FORMAT_VERSION = 1


def write(
    path: str | os.PathLike,
    points: np.ndarray,  # [N, 3]
    rgb: np.ndarray,  # [N, 3] in [0, 1]
    relevancy: np.ndarray,  # [N]
) -> None:
    """Write atomically."""
    points = np.asarray(points, dtype=np.float32)
    colours = np.clip(np.round(np.asarray(rgb) * 255.0), 0, 255).astype(np.uint8)
    columns = {axis: points[:, i] for i, axis in enumerate("xyz")}
    columns.update({channel: colours[:, i] for i, channel in enumerate(("red", "green", "blue"))})
    columns["relevancy"] = np.asarray(relevancy, dtype=np.float32)
    ply.write(path, ply.vertex_array(columns))


def read_labelled(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """(points [N, 3] float64, labels [N] int64) of a PLY with x y z and an integer `label`."""
    path = Path(path)
    header = ply.read_header(path)
    vertex = header.element("vertex")
    props = dict(vertex.properties if vertex else [])
    missing = [p for p in ("x", "y", "z", "label") if p not in props]
    if missing:
        raise LangsurfError(f"{path}: a labelled point cloud needs vertex properties x y z label; missing {', '.join(missing)}")
    if props["label"][0] not in "iu":
        raise LangsurfError(f"{path}: property label is {props['label']}, not an integer type; write it as int or ushort")
    v = ply.read_vertices(path, header)
    points = np.stack([np.asarray(v[a], dtype=np.float64) for a in "xyz"], axis=1)
    return points, np.asarray(v["label"], dtype=np.int64)


def read(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(points [N, 3], rgb [N, 3] uint8, relevancy [N]) of a PLY this module wrote."""
    path = Path(path)
    header = ply.read_header(path)
    v = ply.read_vertices(path, header)
    try:
        return (np.stack([v[a] for a in "xyz"], 1), np.stack([v[c] for c in ("red", "green", "blue")], 1), np.asarray(v["relevancy"]))
    except ValueError as e:
        raise LangsurfError(f"{path}: not a langsurf query point cloud ({e})") from e
