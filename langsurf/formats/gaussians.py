"""Gaussian PLY: the standard 3DGS layout (graphdeco-inria/gaussian-splatting), so other viewers open it.

One `vertex` element, binary little-endian float32 properties, in this order:
    x y z                  position, world frame and units of the input poses
    nx ny nz               zeros (3DGS writes them; nothing reads them)
    f_dc_0..2              SH degree-0 coefficient per colour channel
    f_rest_0..3(K-1)-1     higher SH coefficients, channel-major: f_rest[c * (K-1) + k], K = (degree+1)^2
    opacity                logit of the opacity
    scale_0..2             log of the standard deviations
    rot_0..3               rotation quaternion w x y z (not necessarily normalised)
    lang_s_0..2, lang_m_0..2, lang_l_0..2   stage 2: the 3-d language latent per level s, m, l (other widths: lang_0..C-1)
    ins_0..C-1             stage 3: instance features, any width C; widths are read from the header
Header comments carry `langsurf_format_version N` and `langsurf_provenance {json}`.

The reader accepts any PLY with the graphdeco properties (binary either endianness or ascii, any scalar
types, extra properties ignored) so a scene trained elsewhere can enter stages 2 and 3.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from langsurf.errors import LangsurfError
from langsurf.formats.common import atomic_path
from langsurf.formats.hcam import LATENT_DIM
from langsurf.models.base import LEVELS

FORMAT_VERSION = 1
FEATURES = ("lang", "ins")
_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


@dataclass
class GaussianData:
    """Raw (pre-activation) Gaussian parameters as stored in the PLY."""

    means: np.ndarray  # [N, 3] float32
    sh_dc: np.ndarray  # [N, 3]
    sh_rest: np.ndarray  # [N, K-1, 3]
    opacity_logits: np.ndarray  # [N]
    log_scales: np.ndarray  # [N, 3]
    quats: np.ndarray  # [N, 4] wxyz
    features: dict[str, np.ndarray] = field(default_factory=dict)  # "lang"/"ins" -> [N, C]
    provenance: dict[str, Any] = field(default_factory=dict)  # inputs, options, ... (JSON-serialisable)

    def __len__(self) -> int:
        return len(self.means)

    @property
    def sh_degree(self) -> int:
        return int(round(np.sqrt(self.sh_rest.shape[1] + 1))) - 1

    def validate(self, source: str) -> None:
        n = len(self.means)
        shapes = {
            "means": (self.means, (n, 3)), "sh_dc": (self.sh_dc, (n, 3)), "opacity": (self.opacity_logits, (n,)),
            "scales": (self.log_scales, (n, 3)), "quats": (self.quats, (n, 4)),
        }
        for name, (arr, shape) in shapes.items():
            if arr.shape != shape:
                raise LangsurfError(f"{source}: Gaussian {name} has shape {arr.shape}, expected {shape}")
        k = self.sh_rest.shape[1] + 1 if self.sh_rest.ndim == 3 else 0
        if self.sh_rest.ndim != 3 or self.sh_rest.shape[0] != n or self.sh_rest.shape[2] != 3 or (self.sh_degree + 1) ** 2 != k:
            raise LangsurfError(f"{source}: SH coefficients of shape {self.sh_rest.shape} are not [N, (d+1)^2-1, 3]")
        for name, arr in self.features.items():
            if name not in FEATURES or arr.ndim != 2 or arr.shape[0] != n or arr.shape[1] < 1:
                raise LangsurfError(f"{source}: feature {name} of shape {arr.shape} is not one of {FEATURES} with shape [N, C]")


def _property_names(k_rest: int, features: dict[str, int]) -> list[str]:
    """The PLY property names for `k_rest` higher SH coefficients and {feature: width}."""
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    names += [f"f_rest_{i}" for i in range(3 * k_rest)]
    names += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    for feat, width in features.items():
        names += feature_columns(feat, width)
    return names


def feature_columns(feat: str, width: int) -> list[str]:
    """The PLY property names of a feature's columns: language latents of 3 per level as lang_s_0..2, lang_m_0..2,
    lang_l_0..2 (levels s, m, l side by side); any other feature or width as feat_0 .. feat_<width-1>."""
    if feat == "lang" and width == LATENT_DIM * len(LEVELS):
        return [f"lang_{level}_{i}" for level in LEVELS for i in range(LATENT_DIM)]
    return [f"{feat}_{i}" for i in range(width)]


def _present_columns(present: set[str], feat: str) -> list[str]:
    """The columns of `feat` in a header's properties `present` (none: [])."""
    levelled = feature_columns(feat, LATENT_DIM * len(LEVELS))
    if feat == "lang" and all(name in present for name in levelled):
        return levelled
    return [f"{feat}_{i}" for i in range(_numbered(present, feat))]


def _numbered(present: set[str], prefix: str) -> int:
    """How many of prefix_0, prefix_1, ... are consecutively present."""
    count = 0
    while f"{prefix}_{count}" in present:
        count += 1
    return count


def write(path: str | os.PathLike, data: GaussianData) -> None:
    """Validate `data` and write it atomically as a binary little-endian 3DGS PLY."""
    data.validate(str(path))
    n, k_rest = len(data), data.sh_rest.shape[1]
    features = [f for f in FEATURES if f in data.features]
    columns = [
        data.means, np.zeros((n, 3)), data.sh_dc,
        np.transpose(data.sh_rest, (0, 2, 1)).reshape(n, 3 * k_rest),  # channel-major, as graphdeco
        data.opacity_logits[:, None], data.log_scales, data.quats,
    ] + [data.features[f] for f in features]
    table = np.concatenate([np.asarray(c, dtype=np.float32).reshape(n, -1) for c in columns], axis=1)
    names = _property_names(k_rest, {f: data.features[f].shape[1] for f in features})
    header = ["ply", "format binary_little_endian 1.0", f"comment langsurf_format_version {FORMAT_VERSION}"]
    header.append("comment langsurf_provenance " + json.dumps(data.provenance, sort_keys=True, default=str))
    header.append(f"element vertex {n}")
    header += [f"property float {name}" for name in names]
    header.append("end_header")
    if any("\n" in line for line in header):
        raise ValueError("PLY header line contains a newline")
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii", errors="backslashreplace"))
        f.write(np.ascontiguousarray(table, dtype="<f4").tobytes())


@dataclass
class _Header:
    fmt: str
    comments: list[str]
    elements: list[tuple[str, int, list[tuple[str, str]]]]  # name, count, [(property, numpy type)]
    data_offset: int


def _read_header(path: Path) -> _Header:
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
                return _Header(fmt, comments, elements, f.tell())
            if words[0] == "format" and len(words) >= 2:
                fmt = words[1]
            elif words[0] == "comment":
                comments.append(line[len("comment "):])
            elif words[0] == "element" and len(words) == 3:
                elements.append((words[1], int(words[2]), []))
            elif words[0] == "property" and elements and len(words) == 3 and words[1] in _PLY_TYPES:
                elements[-1][2].append((words[2], _PLY_TYPES[words[1]]))
            elif words[0] == "property" and elements and words[1] == "list":
                if elements[-1][0] == "vertex" or not any(e[0] == "vertex" for e in elements):
                    raise LangsurfError(f"{path}: list properties before or in the vertex element are not supported")
            else:
                raise LangsurfError(f"{path}: malformed PLY header line {line!r}")


def _read_vertices(path: Path, header: _Header) -> np.ndarray:
    """The vertex element as a structured array."""
    endian = {"binary_little_endian": "<", "binary_big_endian": ">", "ascii": "<"}.get(header.fmt)
    if endian is None:
        raise LangsurfError(f"{path}: unknown PLY format {header.fmt!r}")
    offset = header.data_offset
    for name, count, props in header.elements:
        dtype = np.dtype([(p, endian + t) for p, t in props])
        if name == "vertex":
            if header.fmt == "ascii":
                with open(path, "rb") as f:
                    f.seek(offset)
                    lines = [f.readline() for _ in range(count)]
                try:
                    values = np.loadtxt(lines, dtype=np.float64, ndmin=2)
                except ValueError as e:
                    raise LangsurfError(f"{path}: unreadable ASCII vertex data ({e})") from e
                if values.shape != (count, len(props)):
                    raise LangsurfError(f"{path}: PLY is truncated: expected {count} vertices of {len(props)} values")
                out = np.empty(count, dtype=dtype)
                for j, (p, _) in enumerate(props):
                    out[p] = values[:, j]
                return out
            needed = dtype.itemsize * count
            if path.stat().st_size - offset < needed:
                raise LangsurfError(f"{path}: PLY is truncated: {count} vertices need {needed} bytes of data")
            return np.fromfile(path, dtype=dtype, count=count, offset=offset)
        if header.fmt == "ascii":
            raise LangsurfError(f"{path}: ASCII PLY with elements before the vertex element is not supported")
        offset += dtype.itemsize * count
    raise LangsurfError(f"{path}: PLY has no vertex element")


def read_provenance(path: str | os.PathLike) -> dict[str, Any]:
    """The langsurf provenance of a Gaussian PLY from its header alone ({} if none)."""
    for comment in _read_header(Path(path)).comments:
        if comment.startswith("langsurf_provenance "):
            try:
                return json.loads(comment[len("langsurf_provenance "):])
            except json.JSONDecodeError:
                return {}
    return {}


def read(path: str | os.PathLike) -> GaussianData:
    """Read a 3DGS PLY (graphdeco layout); missing properties are a LangsurfError that names them."""
    path = Path(path)
    header = _read_header(path)
    for comment in header.comments:
        if comment.startswith("langsurf_format_version "):
            version = int(comment.split()[1])
            if version > FORMAT_VERSION:
                raise LangsurfError(f"{path}: Gaussian PLY format version {version} is newer than this langsurf supports ({FORMAT_VERSION})")
    vertex_props = next((props for name, _, props in header.elements if name == "vertex"), None)
    if vertex_props is None:
        raise LangsurfError(f"{path}: PLY has no vertex element")
    present = {p for p, _ in vertex_props}
    k_rest3 = _numbered(present, "f_rest")
    required = _property_names(0, {})
    required.remove("nx"), required.remove("ny"), required.remove("nz")
    missing = [p for p in required if p not in present]
    if missing:
        raise LangsurfError(f"{path}: not a 3DGS Gaussian PLY: missing properties {', '.join(missing)}")
    k_rest = k_rest3 // 3
    if 3 * k_rest != k_rest3 or int(round(np.sqrt(k_rest + 1))) ** 2 != k_rest + 1:
        raise LangsurfError(f"{path}: {k_rest3} f_rest properties do not form a spherical-harmonic degree")
    v = _read_vertices(path, header)
    n = len(v)

    def cols(*names: str) -> np.ndarray:
        return np.stack([np.asarray(v[c], dtype=np.float32) for c in names], axis=1).reshape(n, len(names))

    features = {}
    for feat in FEATURES:
        if names := _present_columns(present, feat):
            features[feat] = cols(*names)
    rest = cols(*[f"f_rest_{i}" for i in range(k_rest3)]) if k_rest3 else np.zeros((n, 0), np.float32)
    data = GaussianData(
        means=cols("x", "y", "z"),
        sh_dc=cols("f_dc_0", "f_dc_1", "f_dc_2"),
        sh_rest=np.ascontiguousarray(rest.reshape(n, 3, k_rest).transpose(0, 2, 1)),
        opacity_logits=cols("opacity")[:, 0],
        log_scales=cols("scale_0", "scale_1", "scale_2"),
        quats=cols("rot_0", "rot_1", "rot_2", "rot_3"),
        features=features,
        provenance=read_provenance(path),
    )
    if not all(np.all(np.isfinite(a)) for a in (data.means, data.log_scales, data.quats, data.opacity_logits)):
        raise LangsurfError(f"{path}: Gaussian PLY holds non-finite positions, scales, rotations or opacities")
    data.validate(str(path))
    return data
