"""`hcam.h5`: the Hierarchical-Context Awareness Module's output, per image and mask level s, m, l.

For each image and level: a segment-index map and one pooled, L2-normalised feature per segment (paper eq. 3),
and after `fit-autoencoder` the segment's 3-d latent. Segment j of a level is the mask `seg == j`; the l-level
segments are the instance masks that the grouping (L_sg) and instance (L_icd) losses use.

Masks are made disjoint per level: they are painted largest first, so where masks overlap the smallest one
wins (LangSplat's rule); a mask left with no visible pixel is dropped. Its feature is pooled over the whole
mask, before painting.

HDF5 layout (FORMAT_VERSION 1)
    attrs   format="langsurf.hcam", format_version, encoder (backend name), masks (backend name), dim (D),
            levels "s,m,l", autoencoder (digest of the autoencoder.h5 that made the latents, or ""),
            tool_version, created, inputs (JSON: scene digest), options (JSON: what made the features)
    images/<00000>/   one group per image, in scene order
        attrs  name (as in scene.h5), digest (sha256 of the image file), width, height (of the maps)
        seg_s, seg_m, seg_l        [H, W] int32, -1 = no segment
        feat_s, feat_m, feat_l     [M_level, D] float16, L2-normalised
        latent_s, latent_m, latent_l  [M_level, 3] float32 (only after fit-autoencoder)
Every dataset carries a `convention` attribute saying the above (DESCRIPTIONS).
"""

from __future__ import annotations

import os
from collections.abc import Collection
from dataclasses import dataclass, field
from typing import Any

import h5py
import numpy as np

from langsurf.errors import LangsurfError
from langsurf.formats.common import atomic_path, describe, open_h5, provenance, read_json_attr, write_attrs
from langsurf.models.base import LEVELS

KIND = "langsurf.hcam"
FORMAT_VERSION = 1
FILENAME = "hcam.h5"  # its default name in a scene folder
LATENT_DIM = 3
DESCRIPTIONS = {
    **{f"seg_{lv}": {"convention": f"level {lv} segment index per pixel: segment j is seg == j (row j of feat_{lv}); -1 = no segment"}
       for lv in LEVELS},
    **{f"feat_{lv}": {"convention": f"one L2-normalised feature per level {lv} segment, pooled over its mask (paper eq. 3)"} for lv in LEVELS},
    **{f"latent_{lv}": {"convention": f"autoencoder latent of each row of feat_{lv}"} for lv in LEVELS},
}


@dataclass
class HcamImage:
    name: str  # image name, as in scene.h5
    digest: str  # sha256 of the image file
    seg: dict[str, np.ndarray]  # level -> [H, W] int32, -1 = none (empty arrays when read with maps=False)
    features: dict[str, np.ndarray]  # level -> [M, D] float32, L2-normalised
    latents: dict[str, np.ndarray] | None = None  # level -> [M, 3] float32
    width: int = 0
    height: int = 0

    def __post_init__(self) -> None:
        if not self.width and self.seg:
            self.height, self.width = next(iter(self.seg.values())).shape


@dataclass
class Hcam:
    encoder: str  # backend name, e.g. "palette"
    masks: str  # backend name, e.g. "classic"
    dim: int  # D
    images: list[HcamImage]
    inputs: dict[str, str] = field(default_factory=dict)  # role -> digest ("scene")
    options: dict[str, Any] = field(default_factory=dict)  # what made the features (backends, their options, sizes)
    autoencoder: str = ""  # digest of the autoencoder.h5 that made the latents
    provenance: dict[str, Any] = field(default_factory=dict)  # filled on read

    def image(self, name: str) -> HcamImage:
        for img in self.images:
            if img.name == name:
                return img
        raise LangsurfError(f"hcam.h5 has no image {name!r}; rerun `langsurf extract-hcam`")

    def validate(self, source: str = "hcam") -> None:
        """Raise LangsurfError if shapes or values are inconsistent."""
        for img in self.images:
            where = f"{source}: image {img.name}"
            if set(img.features) != set(LEVELS) or (img.seg and set(img.seg) != set(LEVELS)):
                raise LangsurfError(f"{where}: levels must be {', '.join(LEVELS)}")
            for level in LEVELS:
                feats = img.features[level]
                if feats.ndim != 2 or feats.shape[1] != self.dim:
                    raise LangsurfError(f"{where}: level {level} features have shape {feats.shape}, expected [M, {self.dim}]")
                if not np.all(np.isfinite(feats)) or (len(feats) and np.abs(np.linalg.norm(feats, axis=1) - 1).max() > 1e-2):
                    raise LangsurfError(f"{where}: level {level} features are not finite and L2-normalised")
                if img.seg:
                    seg = img.seg[level]
                    if seg.shape != (img.height, img.width) or seg.dtype != np.int32:
                        raise LangsurfError(f"{where}: level {level} segment map must be int32 [{img.height}, {img.width}]")
                    if seg.size and (seg.min() < -1 or seg.max() >= len(feats)):
                        raise LangsurfError(f"{where}: level {level} segment map indexes past its {len(feats)} features")
                if img.latents is not None:
                    lat = img.latents.get(level)
                    if lat is None or lat.shape != (len(feats), LATENT_DIM) or not np.all(np.isfinite(lat)):
                        raise LangsurfError(f"{where}: level {level} latents must be finite [{len(feats)}, {LATENT_DIM}]")

    @property
    def has_latents(self) -> bool:
        return bool(self.images) and all(img.latents is not None for img in self.images)


def write(path: str | os.PathLike, hcam: Hcam) -> None:
    """Validate `hcam` and write it atomically to `path`."""
    hcam.validate(str(path))
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        write_attrs(f, {
            "format": KIND, "format_version": FORMAT_VERSION, "encoder": hcam.encoder, "masks": hcam.masks,
            "dim": hcam.dim, "levels": ",".join(LEVELS), "autoencoder": hcam.autoencoder,
        })
        write_attrs(f, provenance(hcam.inputs, hcam.options))
        images = f.create_group("images")
        for i, img in enumerate(hcam.images):
            g = images.create_group(f"{i:05d}")
            write_attrs(g, {"name": img.name, "digest": img.digest, "width": img.width, "height": img.height})
            for level in LEVELS:
                g.create_dataset(f"seg_{level}", data=img.seg[level].astype(np.int32), compression="gzip", compression_opts=1, shuffle=True)
                g[f"feat_{level}"] = img.features[level].astype(np.float16)
                if img.latents is not None:
                    g[f"latent_{level}"] = img.latents[level].astype(np.float32)
            describe(g, DESCRIPTIONS)


def read(path: str | os.PathLike, maps: bool | Collection[str] = True) -> Hcam:
    """Read and validate an hcam.h5. maps: load every segment map (True), none (False: features only), or
    only those of the images named (the others get empty `seg`)."""
    with open_h5(path, KIND, (FORMAT_VERSION,)) as f:
        images = []
        for key in sorted(f["images"]):
            g = f["images"][key]
            has_latents = all(f"latent_{level}" in g for level in LEVELS)
            name = _str(g.attrs["name"])
            load_maps = maps if isinstance(maps, bool) else name in maps
            images.append(HcamImage(
                name=name,
                digest=_str(g.attrs["digest"]),
                seg={level: g[f"seg_{level}"][()] for level in LEVELS} if load_maps else {},
                features={level: g[f"feat_{level}"][()].astype(np.float32) for level in LEVELS},
                latents={level: g[f"latent_{level}"][()] for level in LEVELS} if has_latents else None,
                width=int(g.attrs["width"]),
                height=int(g.attrs["height"]),
            ))
        hcam = Hcam(
            encoder=_str(f.attrs["encoder"]),
            masks=_str(f.attrs["masks"]),
            dim=int(f.attrs["dim"]),
            images=images,
            inputs=read_json_attr(f, "inputs"),
            options=read_json_attr(f, "options"),
            autoencoder=_str(f.attrs.get("autoencoder", "")),
            provenance={"tool_version": _str(f.attrs.get("tool_version", "")), "created": _str(f.attrs.get("created", ""))},
        )
    hcam.validate(str(path))
    return hcam


def check_images(hcam: Hcam, images: dict[str, str], source: str | os.PathLike = "hcam.h5") -> None:
    """Raise LangsurfError unless `hcam` holds exactly `images` (name -> file digest), e.g. a scene's images."""
    have = {img.name: img.digest for img in hcam.images}
    missing = [n for n in images if n not in have]
    changed = [n for n in images if n in have and have[n] != images[n]]
    extra = [n for n in have if n not in images]
    if missing or changed or extra:
        details = "; ".join(
            f"{label} {', '.join(names[:3])}{' ...' if len(names) > 3 else ''}"
            for label, names in (("missing", missing), ("changed", changed), ("not in the scene", extra)) if names
        )
        raise LangsurfError(f"{source} was made from other images ({details}); rerun `langsurf extract-hcam --force`")


def _str(value: Any) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)
