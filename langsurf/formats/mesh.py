"""Triangle mesh PLY (`langsurf export-mesh`): binary little-endian, readable by Open3D, MeshLab, CloudCompare.

    ply
    format binary_little_endian 1.0
    comment langsurf mesh FORMAT_VERSION
    element vertex V      property float x, y, z; property uchar red, green, blue
    element face F        property list uchar int vertex_indices
    end_header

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
from langsurf.formats.common import atomic_path

FORMAT_VERSION = 1
_MAGIC = f"comment langsurf mesh {FORMAT_VERSION}"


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
    v, f = len(mesh.vertices), len(mesh.triangles)
    header = ["ply", "format binary_little_endian 1.0", _MAGIC, f"element vertex {v}",
              "property float x", "property float y", "property float z",
              "property uchar red", "property uchar green", "property uchar blue",
              f"element face {f}", "property list uchar int vertex_indices", "end_header"]  # fmt: skip
    vertex = np.empty(v, dtype=[("xyz", "<f4", 3), ("rgb", "u1", 3)])
    vertex["xyz"], vertex["rgb"] = mesh.vertices, mesh.colors
    face = np.empty(f, dtype=[("n", "u1"), ("idx", "<i4", 3)])
    face["n"], face["idx"] = 3, mesh.triangles
    with atomic_path(path) as tmp, open(tmp, "wb") as out:
        out.write(("\n".join(header) + "\n").encode("ascii"))
        out.write(vertex.tobytes())
        out.write(face.tobytes())
    with atomic_path(provenance_path(path)) as tmp:
        tmp.write_text(json.dumps({"format": "langsurf.mesh", "format_version": FORMAT_VERSION, **mesh.provenance}, indent=1, default=str))


def read(path: Path) -> Mesh:
    """A mesh this module wrote; anything else is a LangsurfError."""
    with open(path, "rb") as f:
        lines = []
        while not lines or lines[-1] != "end_header":
            line = f.readline()
            if not line or len(lines) > 20:
                raise LangsurfError(f"{path}: not a langsurf mesh PLY (no end_header)")
            lines.append(line.decode("ascii", "replace").strip())
        body = f.read()
    if len(lines) < 4 or lines[2] != _MAGIC:
        raise LangsurfError(f"{path}: not a langsurf mesh PLY of format version {FORMAT_VERSION}; rerun `langsurf export-mesh`")
    v, n = int(lines[3].split()[-1]), int(next(x for x in lines if x.startswith("element face")).split()[-1])
    vertex = np.frombuffer(body, dtype=[("xyz", "<f4", 3), ("rgb", "u1", 3)], count=v)
    face = np.frombuffer(body, dtype=[("n", "u1"), ("idx", "<i4", 3)], count=n, offset=vertex.nbytes)
    side = provenance_path(path)
    provenance = json.loads(side.read_text()) if side.is_file() else {}
    return Mesh(vertex["xyz"].copy(), vertex["rgb"].copy(), face["idx"].copy(), provenance)
