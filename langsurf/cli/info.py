"""`langsurf info ARTIFACT`: what an artifact holds."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer

from langsurf.cli.common import JsonOpt, print_summary
from langsurf.errors import LangsurfError


def info(
    artifact: Annotated[Path, typer.Argument(help="An HDF5 artifact (scene.h5, hcam.h5, ...) or a PLY file.")],
    as_json: JsonOpt = False,
) -> None:
    """Print what an artifact holds: format and version, provenance, and the size of every array."""
    if not artifact.is_file():
        raise LangsurfError(f"{artifact}: file not found")
    with open(artifact, "rb") as f:
        magic = f.read(8)
    if magic.startswith(b"ply"):
        summary = _ply_info(artifact)
    elif magic == b"\x89HDF\r\n\x1a\n":
        summary = _h5_info(artifact)
    else:
        raise LangsurfError(f"{artifact}: neither an HDF5 artifact nor a PLY file")
    print_summary(str(artifact), summary, as_json)


def _h5_info(path: Path) -> dict[str, Any]:
    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise LangsurfError(f"{path}: not a readable HDF5 file; it may be truncated") from e
    out: dict[str, Any] = {}
    with f:
        for key in ("format", "format_version", "tool_version", "created"):
            if key in f.attrs:
                out[key] = _plain(f.attrs[key])
        for key in ("inputs", "options"):
            if key in f.attrs:
                out[key] = json.loads(f.attrs[key])
        arrays: dict[str, str] = {}

        def visit(name: str, obj: Any) -> None:
            if isinstance(obj, h5py.Dataset):
                arrays[name] = f"{obj.dtype} {list(obj.shape)}"

        f.visititems(visit)
        out["arrays"] = arrays
    return out


def _ply_info(path: Path) -> dict[str, Any]:
    elements: dict[str, Any] = {}
    fmt = ""
    current = None
    with open(path, "rb") as f:
        for raw in f:
            line = raw.decode("ascii", errors="replace").strip()
            if line.startswith("format"):
                fmt = line.split()[1]
            elif line.startswith("element"):
                _, name, count = line.split()
                current = elements.setdefault(name, {"count": int(count), "properties": []})
            elif line.startswith("property") and current is not None:
                current["properties"].append(line.split()[-1])
            elif line == "end_header":
                break
            elif not line.startswith(("ply", "comment", "obj_info")):
                raise LangsurfError(f"{path}: malformed PLY header line {line!r}")
        else:
            raise LangsurfError(f"{path}: PLY header has no end_header")
    return {"format": f"ply {fmt}", **{name: f"{e['count']} x [{', '.join(e['properties'])}]" for name, e in elements.items()}}


def _plain(value: Any) -> Any:
    return value.item() if hasattr(value, "item") else (value.decode() if isinstance(value, bytes) else value)
