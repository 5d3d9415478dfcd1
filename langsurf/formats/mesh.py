"""Triangle mesh PLY (`langsurf export-mesh`): binary little-endian, readable by Open3D, MeshLab, CloudCompare.

    ply
    format binary_little_endian 1.0
    element vertex V      property float x, y, z; property uchar red, green, blue
    element face F        property list uchar int vertex_indices
    comment langsurf mesh FORMAT_VERSION
    end_header

(written by `formats/ply.py`: graphdeco's header order, which readers that take the count from line 3 need)

Coordinates are in the frame and units of the input poses. Provenance (inputs, options) goes into a JSON
sidecar `<name>.json` beside the PLY, not into header comments (RPly refuses header lines over 1 KB).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from langsurf.errors import LangsurfError
from langsurf.formats import ply
from langsurf.formats.common import atomic_path

FORMAT_VERSION = 1
_MAGIC = f"langsurf mesh {FORMAT_VERSION}"


@dataclass
class Mesh:
    vertices: np.ndarray  # [V, 3] float32
    colors: np.ndarray  # [V, 3] uint8
    triangles: np.ndarray  # [F, 3] int32
    provenance: dict[str, Any] = field(default_factory=dict)


def provenance_path(path: Path) -> Path:
    return path.with_suffix(".json")


def write(path: Path, mesh: Mesh) -> None:
    """Write `mesh` (and its provenance sidecar) atomically."""
    vertices = np.asarray(mesh.vertices, dtype=np.float32)
    colors = np.asarray(mesh.colors, dtype=np.uint8)
    columns = {axis: vertices[:, i] for i, axis in enumerate("xyz")}
    columns.update({channel: colors[:, i] for i, channel in enumerate(("red", "green", "blue"))})
    ply.write(path, ply.vertex_array(columns), faces=np.asarray(mesh.triangles), comments=[_MAGIC])
    with atomic_path(provenance_path(path)) as tmp:
        tmp.write_text(json.dumps({"format": "langsurf.mesh", "format_version": FORMAT_VERSION, **mesh.provenance}, indent=1, default=str))


def read(path: Path) -> Mesh:
    """A mesh this module wrote; anything else is a LangsurfError."""
    header = ply.read_header(path)
    vertex, face = header.element("vertex"), header.element("face")
    if _MAGIC not in header.comments or vertex is None or face is None:
        raise LangsurfError(f"{path}: not a langsurf mesh PLY of format version {FORMAT_VERSION}; rerun `langsurf export-mesh`")
    v = ply.read_vertices(path, header)
    tri = np.fromfile(path, dtype=[("n", "u1"), ("idx", "<i4", 3)], count=face.count, offset=header.data_offset + v.nbytes)
    side = provenance_path(path)
    provenance = json.loads(side.read_text()) if side.is_file() else {}
    xyz = np.stack([v[a] for a in "xyz"], axis=1).astype(np.float32)
    rgb = np.stack([v[c] for c in ("red", "green", "blue")], axis=1).astype(np.uint8)
    return Mesh(xyz, rgb, tri["idx"].copy(), provenance)
