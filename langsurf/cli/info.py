"""`langsurf info ARTIFACT`: what an artifact holds."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Annotated, Any

import typer

from langsurf.cli.common import JsonOpt, print_summary
from langsurf.errors import LangsurfError

_MAGIC = {b"ply": "ply", b"\x89HDF\r\n\x1a\n": "h5", b"PK\x03\x04": "ckpt"}


def info(
    artifact: Annotated[Path, typer.Argument(help="An HDF5 artifact (scene.h5, hcam.h5, ...), a PLY file or a training checkpoint (.ckpt).")],
    as_json: JsonOpt = False,
) -> None:
    """Print what an artifact holds: format and version, provenance, conventions, and the size of every array."""
    if not artifact.is_file():
        raise LangsurfError(f"{artifact}: file not found")
    with open(artifact, "rb") as f:
        magic = f.read(8)
    kind = next((k for m, k in _MAGIC.items() if magic.startswith(m)), None)
    if kind is None:
        raise LangsurfError(f"{artifact}: neither an HDF5 artifact, a PLY file nor a training checkpoint")
    summary = {"ply": _ply_info, "h5": _h5_info, "ckpt": _ckpt_info}[kind](artifact)
    if as_json:
        print_summary(str(artifact), summary, as_json)
        return
    arrays = summary.pop("arrays", {})
    print_summary(str(artifact), {k: json.dumps(v, sort_keys=True) if isinstance(v, (dict, list)) else v for k, v in summary.items()}, False)
    if arrays:
        print("  arrays")
        width = max(len(k) for k in arrays)
        for name, a in arrays.items():
            print(f"    {name:<{width}}  {a['type']}" + (f"  {a['convention']}" if "convention" in a else "") + (f" [{a['units']}]" if "units" in a else ""))


def _h5_info(path: Path) -> dict[str, Any]:
    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise LangsurfError(f"{path}: not a readable HDF5 file; it may be truncated") from e
    out: dict[str, Any] = {}
    with f:
        for key, value in f.attrs.items():
            value = _plain(value)
            if key in ("inputs", "options") and isinstance(value, str):
                value = json.loads(value)
            out[key] = value
        arrays: dict[str, dict[str, Any]] = {}

        def visit(name: str, obj: Any) -> None:
            if isinstance(obj, h5py.Group):  # a group's own attributes (normalization's centre and scale), not per image
                if obj.attrs and not re.search(r"(^|/)\d+$", name):
                    out[name] = {k: _plain(v) for k, v in obj.attrs.items()}
                return
            # Per-image groups (images/00000/seg_s, ...) are listed once, as images/*/seg_s x N.
            key = re.sub(r"(^|/)\d+(?=/)", r"\1*", name)
            entry = arrays.setdefault(key, {"count": 0, "shapes": set(), "dtype": str(obj.dtype)})
            entry["count"] += 1
            entry["shapes"].add(tuple(obj.shape))
            entry.update({k: _plain(v) for k, v in obj.attrs.items() if k in ("convention", "units")})

        f.visititems(visit)
    out["arrays"] = {name: {"type": _array_type(e), **{k: e[k] for k in ("convention", "units") if k in e}} for name, e in arrays.items()}
    return out


def _array_type(entry: dict[str, Any]) -> str:
    """dtype and shape, a * where the datasets listed under one name differ in that dimension, and how many."""
    shapes = entry["shapes"]
    if len({len(s) for s in shapes}) > 1:
        shape = "(shapes vary)"
    else:
        dims = [{s[i] for s in shapes} for i in range(len(next(iter(shapes))))]
        shape = "[" + ", ".join(str(next(iter(d))) if len(d) == 1 else "*" for d in dims) + "]"
    return f"{entry['dtype']} {shape}" + (f" x {entry['count']}" if entry["count"] > 1 else "")


def _ply_info(path: Path) -> dict[str, Any]:
    from langsurf.formats import gaussians, ply

    header = ply.read_header(path)
    ply.check_complete(path, header)
    out: dict[str, Any] = {"format": f"ply {header.fmt}"}
    for e in header.elements:
        out[e.name] = f"{e.count} x [{_compact([p for p, _ in e.properties])}]"
    if header.comments:
        out["comments"] = header.comments
    vertex = header.element("vertex")
    names = {p for p, _ in vertex.properties} if vertex else set()
    if {"f_dc_0", "opacity", "scale_0", "rot_0"} <= names:
        out["gaussians"] = vertex.count
        degree = gaussians.sh_degree_of(header)
        out["sh_degree"] = "f_rest properties form no SH degree" if degree is None else degree
        out["features"] = {f: len(cols) for f in gaussians.FEATURES if (cols := gaussians.feature_columns_in(names, f))}
        prov = gaussians.read_provenance(path)
        out["provenance"] = prov if prov else f"unknown (no matching {gaussians.provenance_path(path).name} beside it)"
    return out


def _compact(names: list[str]) -> str:
    """Property names with numbered runs shortened: f_rest_0..44."""
    runs: list[list[Any]] = []  # [stem, first, last]; first is None for a name without a number
    for name in names:
        m = re.fullmatch(r"(.*_)(\d+)", name)
        if m and runs and runs[-1][0] == m[1] and runs[-1][2] is not None and int(m[2]) == runs[-1][2] + 1:
            runs[-1][2] += 1
        else:
            runs.append([m[1], int(m[2]), int(m[2])] if m else [name, None, None])
    return ", ".join(stem if first is None else f"{stem}{first}" if first == last else f"{stem}{first}..{last}" for stem, first, last in runs)


def _ckpt_info(path: Path) -> dict[str, Any]:
    from langsurf.formats import checkpoint

    s = checkpoint.summary(path)
    s["arrays"] = {name: {"type": t} for name, t in s["arrays"].items()}
    return s


def _plain(value: Any) -> Any:
    if hasattr(value, "tolist") and getattr(value, "ndim", 0):
        return value.tolist()
    return value.item() if hasattr(value, "item") else (value.decode() if isinstance(value, bytes) else value)
