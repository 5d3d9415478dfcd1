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
The header is graphdeco's (`ply`, `format`, `element vertex N`, the properties; see `formats/ply.py`) with one
short comment after the properties: `langsurf_format_version N [provenance NAME.provenance.json sha256 HEX]`.
The provenance (inputs' digests, options, the training result) is in that JSON sidecar beside the PLY, which
the comment names with the sha256 of its bytes; a missing or different sidecar means "provenance unknown".

The reader accepts any PLY with the graphdeco properties (binary either endianness or ascii, any scalar
types, extra properties ignored) so a scene trained elsewhere can enter stages 2 and 3.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.lib.recfunctions import structured_to_unstructured

from langsurf.errors import LangsurfError
from langsurf.formats import ply
from langsurf.formats.common import atomic_path
from langsurf.formats.hcam import LATENT_DIM
from langsurf.models.base import LEVELS

FORMAT_VERSION = 1
FEATURES = ("lang", "ins")
PROVENANCE_SUFFIX = ".provenance.json"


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


def feature_columns_in(present: set[str], feat: str) -> list[str]:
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


def provenance_path(path: str | os.PathLike) -> Path:
    """The sidecar beside a Gaussian PLY that holds its provenance: stage1.ply -> stage1.provenance.json."""
    path = Path(path)
    return path.with_name(path.stem + PROVENANCE_SUFFIX)


def write(path: str | os.PathLike, data: GaussianData) -> None:
    """Validate `data` and write it atomically as a binary little-endian 3DGS PLY (+ its provenance sidecar).

    The sidecar is written first and the PLY records its digest, so a crash between the two leaves a PLY whose
    provenance reads as unknown ({}), never one that claims another file's provenance.
    """
    data.validate(str(path))
    n, k_rest = len(data), data.sh_rest.shape[1]
    features = [f for f in FEATURES if f in data.features]
    columns = [
        data.means, np.zeros((n, 3), np.float32), data.sh_dc,
        np.transpose(data.sh_rest, (0, 2, 1)),  # channel-major, as graphdeco
        data.opacity_logits, data.log_scales, data.quats,
    ] + [data.features[f] for f in features]
    names = _property_names(k_rest, {f: data.features[f].shape[1] for f in features})
    table = np.empty((n, len(names)), dtype="<f4")  # filled in place: one copy of the Gaussians, not three
    j = 0
    for c in columns:
        width = int(np.prod(c.shape[1:]))
        table[:, j : j + width] = np.reshape(c, (n, width))
        j += width
    vertices = table.view([(name, "<f4") for name in names]).reshape(n)
    comment = f"langsurf_format_version {FORMAT_VERSION}"
    if data.provenance:
        sidecar = provenance_path(path)
        text = json.dumps({"ply": Path(path).name, "provenance": data.provenance}, sort_keys=True, indent=1, default=str) + "\n"
        with atomic_path(sidecar) as tmp:
            tmp.write_text(text)
        comment += f" provenance {sidecar.name} sha256 {hashlib.sha256(text.encode()).hexdigest()}"
    ply.write(path, vertices, comments=[comment])


def read_provenance(path: str | os.PathLike) -> dict[str, Any]:
    """The langsurf provenance of a Gaussian PLY ({} if none, or if its sidecar is missing or not the one it names)."""
    path = Path(path)
    for comment in ply.read_header(path).comments:
        words = comment.split()
        if words[:1] == ["langsurf_provenance"]:  # written before the sidecar: the JSON in the header
            try:
                return json.loads(comment[len("langsurf_provenance "):])
            except json.JSONDecodeError:
                return {}
        if words[:1] == ["langsurf_format_version"] and len(words) == 6 and words[2:5:2] == ["provenance", "sha256"]:
            sidecar = path.with_name(words[3])
            try:
                raw = sidecar.read_bytes()
                if hashlib.sha256(raw).hexdigest() == words[5]:
                    return json.loads(raw)["provenance"]
            except (OSError, ValueError, KeyError, TypeError):
                pass
            return {}
    return {}


def sh_degree_of(header: ply.Header) -> int | None:
    """SH degree of a 3DGS PLY from its header's f_rest properties; None if they do not form one."""
    vertex = header.element("vertex")
    k_rest3 = _numbered({p for p, _ in vertex.properties} if vertex else set(), "f_rest")
    k = k_rest3 // 3 + 1
    degree = int(round(np.sqrt(k))) - 1
    return degree if k_rest3 % 3 == 0 and (degree + 1) ** 2 == k else None


def read(path: str | os.PathLike) -> GaussianData:
    """Read a 3DGS PLY (graphdeco layout); missing properties are a LangsurfError that names them."""
    path = Path(path)
    header = ply.read_header(path)
    for comment in header.comments:
        if comment.startswith("langsurf_format_version "):
            word = comment.split()[1]
            if not word.isdigit():
                raise LangsurfError(f"{path}: malformed PLY header comment {comment!r}: the format version must be a number")
            version = int(word)
            if version > FORMAT_VERSION:
                raise LangsurfError(f"{path}: Gaussian PLY format version {version} is newer than this langsurf supports ({FORMAT_VERSION})")
    vertex = header.element("vertex")
    if vertex is None:
        raise LangsurfError(f"{path}: PLY has no vertex element")
    present = {p for p, _ in vertex.properties}
    required = [p for p in _property_names(0, {}) if p not in ("nx", "ny", "nz")]
    missing = [p for p in required if p not in present]
    if missing:
        raise LangsurfError(f"{path}: not a 3DGS Gaussian PLY: missing properties {', '.join(missing)}")
    degree = sh_degree_of(header)
    if degree is None:
        k_rest3 = sum(1 for p in present if p.startswith("f_rest_"))
        raise LangsurfError(f"{path}: {k_rest3} f_rest properties do not form a spherical-harmonic degree")
    k_rest = (degree + 1) ** 2 - 1
    v = ply.read_vertices(path, header)
    n = len(v)

    def cols(*names: str) -> np.ndarray:  # [n, len(names)] float32, one gathering copy
        return structured_to_unstructured(v[list(names)], dtype=np.float32, copy=True).reshape(n, len(names))

    features = {}
    for feat in FEATURES:
        if names := feature_columns_in(present, feat):
            features[feat] = cols(*names)
    rest = cols(*[f"f_rest_{c * k_rest + k}" for k in range(k_rest) for c in range(3)]) if k_rest else np.zeros((n, 0), np.float32)
    data = GaussianData(
        means=cols("x", "y", "z"),
        sh_dc=cols("f_dc_0", "f_dc_1", "f_dc_2"),
        sh_rest=rest.reshape(n, k_rest, 3),  # gathered coefficient-major from the channel-major columns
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
