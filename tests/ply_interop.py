"""Checks that other tools open a PLY langsurf wrote: Open3D (RPly, also CloudCompare's reader), plyfile
(graphdeco's reader) and the header limits of graphdeco's SIBR viewer and the web viewers.

Open3D runs in a child process: RPly aborts the process (exit 134) on a header it refuses.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

_OPEN3D = """
import json, sys
import open3d as o3d
out = {}
for path, mesh in json.loads(sys.argv[1]):
    if mesh:
        m = o3d.io.read_triangle_mesh(path)
        out[path] = [len(m.vertices), len(m.triangles)]
    else:
        out[path] = [len(o3d.io.read_point_cloud(path).points), 0]
print(json.dumps(out))
"""


def check_header(path: Path, vertices: int) -> list[str]:
    """The header's lines; asserts graphdeco's first three lines and RPly's / the web viewers' size limits."""
    raw = path.read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    lines = raw[:end].decode("ascii").splitlines()
    assert lines[0] == "ply" and lines[1].startswith("format ") and lines[2] == f"element vertex {vertices}", lines[:3]
    assert max(len(line) + 1 for line in lines) <= 1024, "a header line over 1 KB (RPly refuses it)"
    assert end <= 10 * 1024, f"header of {end} bytes (web viewers read 10 KB)"
    return lines


def check_readers(files: dict[Path, tuple[int, int]]) -> None:
    """Every file {path: (vertices, faces)} passes check_header and is read with those counts by plyfile and Open3D."""
    import plyfile

    for path, (vertices, faces) in files.items():
        check_header(path, vertices)
        data = plyfile.PlyData.read(str(path))
        assert len(data["vertex"]) == vertices
        if faces:
            assert len(data["face"]) == faces
    arg = json.dumps([[str(p), bool(f)] for p, (_, f) in files.items()])
    r = subprocess.run([sys.executable, "-c", _OPEN3D, arg], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, f"Open3D failed (exit {r.returncode}): {r.stderr[-500:]}"
    counts = json.loads(r.stdout.splitlines()[-1])
    assert {Path(p): tuple(c) for p, c in counts.items()} == {p: (v, f) for p, (v, f) in files.items()}
