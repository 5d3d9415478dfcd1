"""PLY files: the one header reader and the one writer behind every PLY langsurf reads or writes.

The writer lays the header out as graphdeco-inria/gaussian-splatting does::

    ply
    format binary_little_endian 1.0
    element vertex N
    property float x
    ...
    [element face F / property list uchar int vertex_indices]
    [comment ...]           short comments only, after the elements
    end_header

because readers depend on it: graphdeco's SIBR viewer takes the vertex count from line 3, Open3D's and
CloudCompare's RPly abort on a header line over 1 KB, and the antimatter15-style web viewers read only the
first 10 KB. `write` refuses a header that breaks these limits (MAX_LINE, MAX_HEADER) instead of writing a file
other tools cannot open. The reader accepts any PLY (ascii or binary of either endianness, any scalar types,
comments anywhere, elements in any order) but reads vertex data only.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from langsurf.errors import LangsurfError
from langsurf.formats.common import atomic_path

MAX_LINE = 1000  # bytes per header line (RPly's limit is 1024 with the newline)
MAX_HEADER = 10_000  # bytes of header in all (web viewers read 10 KB)
_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_NAMES = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int", "u4": "uint", "f4": "float", "f8": "double"}


@dataclass
class Element:
    name: str
    count: int
    properties: list[tuple[str, str]]  # (name, numpy type such as "f4"); a list property has type "list"


@dataclass
class Header:
    fmt: str  # ascii, binary_little_endian or binary_big_endian
    comments: list[str]
    elements: list[Element]
    data_offset: int  # bytes from the start of the file to the first element's data

    def element(self, name: str) -> Element | None:
        return next((e for e in self.elements if e.name == name), None)


def read_header(path: str | os.PathLike) -> Header:
    """Parse a PLY header; anything that is not one is a LangsurfError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise LangsurfError(f"{path}: file not found")
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply":
            raise LangsurfError(f"{path}: not a PLY file")
        fmt, comments, elements = "", [], []
        while True:
            raw = f.readline()
            if not raw:
                raise LangsurfError(f"{path}: PLY header has no end_header (truncated?)")
            line = raw.decode("ascii", errors="replace").strip()
            words = line.split()
            if not words or words[0] == "obj_info":
                continue
            if words[0] == "end_header":
                return Header(fmt, comments, elements, f.tell())
            if words[0] == "format" and len(words) >= 2:
                fmt = words[1]
            elif words[0] == "comment":
                comments.append(line[len("comment "):])
            elif words[0] == "element" and len(words) == 3 and words[2].isdigit():
                elements.append(Element(words[1], int(words[2]), []))
            elif words[0] == "property" and elements and len(words) == 3 and words[1] in _TYPES:
                elements[-1].properties.append((words[2], _TYPES[words[1]]))
            elif words[0] == "property" and elements and len(words) == 5 and words[1] == "list":
                elements[-1].properties.append((words[4], "list"))
            else:
                raise LangsurfError(f"{path}: malformed PLY header line {line!r}")


def read_vertices(path: str | os.PathLike, header: Header) -> np.ndarray:
    """The vertex element as a structured array (fields named and typed as in the header)."""
    path = Path(path)
    endian = {"binary_little_endian": "<", "binary_big_endian": ">", "ascii": "<"}.get(header.fmt)
    if endian is None:
        raise LangsurfError(f"{path}: unknown PLY format {header.fmt!r}")
    offset = header.data_offset
    for element in header.elements:
        if any(t == "list" for _, t in element.properties):  # its size is unknown without reading it
            raise LangsurfError(f"{path}: list properties before or in the vertex element are not supported")
        dtype = np.dtype([(p, endian + t) for p, t in element.properties])
        if element.name == "vertex":
            return _ascii_vertices(path, offset, element, dtype) if header.fmt == "ascii" else _binary_vertices(path, offset, element, dtype)
        if header.fmt == "ascii":
            raise LangsurfError(f"{path}: ASCII PLY with elements before the vertex element is not supported")
        offset += dtype.itemsize * element.count
    raise LangsurfError(f"{path}: PLY has no vertex element")


def check_complete(path: str | os.PathLike, header: Header) -> None:
    """A LangsurfError when a binary PLY's file is shorter than its elements before any list property need."""
    if header.fmt == "ascii":
        return
    needed = header.data_offset
    for element in header.elements:
        if any(t == "list" for _, t in element.properties):
            break
        needed += np.dtype([(p, t) for p, t in element.properties]).itemsize * element.count
    if Path(path).stat().st_size < needed:
        raise LangsurfError(f"{path}: PLY is truncated: its header promises {needed} bytes, the file has {Path(path).stat().st_size}")


def _binary_vertices(path: Path, offset: int, element: Element, dtype: np.dtype) -> np.ndarray:
    needed = dtype.itemsize * element.count
    if path.stat().st_size - offset < needed:
        raise LangsurfError(f"{path}: PLY is truncated: {element.count} vertices need {needed} bytes of data")
    return np.fromfile(path, dtype=dtype, count=element.count, offset=offset)


def _ascii_vertices(path: Path, offset: int, element: Element, dtype: np.dtype) -> np.ndarray:
    with open(path, "rb") as f:
        f.seek(offset)
        lines = [f.readline() for _ in range(element.count)]
    try:
        values = np.loadtxt(lines, dtype=np.float64, ndmin=2)
    except ValueError as e:
        raise LangsurfError(f"{path}: unreadable ASCII vertex data ({e})") from e
    if values.shape != (element.count, len(element.properties)):
        raise LangsurfError(f"{path}: PLY is truncated: expected {element.count} vertices of {len(element.properties)} values")
    out = np.empty(element.count, dtype=dtype)
    for j, (p, _) in enumerate(element.properties):
        out[p] = values[:, j]
    return out


def write(
    path: str | os.PathLike,
    vertices: np.ndarray,  # [N] structured array: one field per property, in file order
    faces: np.ndarray | None = None,  # [F, 3] vertex indices of triangles
    comments: Sequence[str] = (),
) -> None:
    """Write a binary little-endian PLY atomically, its header laid out as the module docstring says."""
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(vertices)}"]
    fields = []
    for name in vertices.dtype.names or ():
        kind = vertices.dtype[name].base.str[1:]
        if kind not in _NAMES or vertices.dtype[name].shape:
            raise ValueError(f"PLY property {name} has type {vertices.dtype[name]}, not a scalar PLY type")
        header.append(f"property {_NAMES[kind]} {name}")
        fields.append((name, "<" + kind))
    if faces is not None:
        header += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    header += [f"comment {c}" for c in comments]
    header.append("end_header")
    text = ("\n".join(header) + "\n").encode("ascii")
    if any("\n" in c for c in comments) or max(map(len, header)) > MAX_LINE or len(text) > MAX_HEADER:
        raise ValueError(f"PLY header for {path} breaks the limits other readers have (lines <= {MAX_LINE} B, all <= {MAX_HEADER} B)")
    body = np.ascontiguousarray(vertices.astype(np.dtype(fields), copy=False))
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(text)
        f.write(body.view(np.uint8))  # the array's own bytes, not a copy of them
        if faces is not None:
            tri = np.empty(len(faces), dtype=[("n", "u1"), ("v", "<i4", (3,))])
            tri["n"], tri["v"] = 3, np.asarray(faces).reshape(-1, 3)
            f.write(tri.view(np.uint8))


def vertex_array(columns: dict[str, np.ndarray]) -> np.ndarray:
    """[N] structured array from named [N] columns (each keeps its dtype), in the given order."""
    n = len(next(iter(columns.values())))
    out = np.empty(n, dtype=[(name, np.asarray(col).dtype) for name, col in columns.items()])
    for name, col in columns.items():
        out[name] = col
    return out
