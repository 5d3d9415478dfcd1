"""The language field of a scene folder, as `query --out`, `remove`, `extract` and `evaluate` read it.

The newest of stage3.ply / stage2.ply (or the PLY named), the autoencoder.h5 that made its latents, the encoder
that autoencoder was fitted on, and a text's selection over the Gaussians (query3d), optionally narrowed to one
instance. Shared by several stages, so it lives below them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from langsurf import query3d as q3
from langsurf import scene_folder
from langsurf.errors import LangsurfError
from langsurf.formats import autoencoder as ae_format
from langsurf.formats import gaussians as ply_format
from langsurf.formats.common import atomic_path, file_digest
from langsurf.models import relevancy as rel
from langsurf.models.base import DenseEncoder
from langsurf.models.registry import make_encoder
from langsurf.runtime import cache_root


@dataclass
class Field:
    ply: Path
    gaussians: ply_format.GaussianData
    autoencoder: ae_format.Autoencoder
    encoder: DenseEncoder
    autoencoder_path: Path

    @property
    def latents(self) -> dict[str, np.ndarray]:  # level -> [N, 3]
        return q3.split_levels(self.gaussians.features["lang"])

    def grid(self) -> q3.DecodedGrid:
        """The autoencoder's decoded relevancy grid, from $LANGSURF_CACHE/query3d/ (keyed by the file's sha256)."""
        t, p = q3.TABLE_SIZE
        path = cache_root() / "query3d" / f"{file_digest(self.autoencoder_path)}_{t}x{p}.npz"
        if path.is_file():
            with np.load(path) as f:
                return q3.DecodedGrid(f["nodes"], f["centres"])
        grid = q3.decode_grid(self.autoencoder.model)
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp, open(tmp, "wb") as f:
            np.savez(f, nodes=grid.nodes, centres=grid.centres)
        return grid


def field_ply(data: Path, ply: Path | None, stages: tuple[int, ...] = (3, 2)) -> Path:
    """The PLY named, else the newest of DATA/stage<N>.ply for N in `stages`."""
    if ply is not None:
        return scene_folder.require(ply, f"`langsurf train --stage {stages[-1]}`")
    newest = scene_folder.newest_stage_ply(data, stages)
    if newest is not None:
        return newest
    names = " or ".join(scene_folder.stage_ply(s) for s in stages)
    raise LangsurfError(f"{data}: has no {names}; run `langsurf train {data} --stage {stages[-1]}` first (or give --ply)")


def read_field(data: Path, ply: Path | None = None, autoencoder: Path | None = None) -> Field:
    """Read and check the field: the PLY has 9 language channels; the encoder of the autoencoder loads."""
    path = field_ply(data, ply)
    gaussians = ply_format.read(path)
    if "lang" not in gaussians.features:
        raise LangsurfError(f"{path}: has no language features (lang_*); use a PLY from `langsurf train --stage 2`")
    q3.split_levels(gaussians.features["lang"])  # checks the width
    ae_path = autoencoder or data / scene_folder.AUTOENCODER
    ae = ae_format.read(scene_folder.require(ae_path, f"`langsurf fit-autoencoder {data}`"))
    try:
        encoder = make_encoder(ae.encoder)
    except LangsurfError as e:
        raise LangsurfError(f"{ae_path} was fitted on the encoder {ae.encoder!r}, which cannot be loaded here: {e}") from e
    if encoder.dim != ae.model.dim:
        raise LangsurfError(f"{ae_path}: decodes to {ae.model.dim} dimensions but the encoder {ae.encoder!r} gives {encoder.dim}; rerun `langsurf fit-autoencoder --force`")
    return Field(path, gaussians, ae, encoder, ae_path)


@dataclass
class Answer:
    selection: q3.Selection
    mask: np.ndarray  # [N] bool: the Gaussians answering (the instance's, with an instance)
    instances: np.ndarray | None = None  # [N] int instance label of each selected Gaussian (-1 elsewhere / noise)
    instance: int | None = None  # the instance kept (None: all selected)
    sizes: list[int] | None = None  # Gaussians per instance, instance 0 first


def answer(
    field: Field,
    text: str,
    threshold: float = q3.DEFAULT_THRESHOLD,
    level: str = "auto",
    instance: str | None = None,
    exact: bool = False,
) -> Answer:
    """The Gaussians that answer `text`; `instance`: None (all selected), "best" (highest relevancy), "all"
    (labels only) or an index into the instances (0 = the largest)."""
    if not text.strip():
        raise LangsurfError('--text is empty; give what to look for, e.g. --text "red"')
    if not 0.0 < threshold < 1.0:
        raise LangsurfError(f"--threshold {threshold}: must be between 0 and 1 (of the relevancy)")
    query = field.encoder.encode_text(text)  # raises for text the encoder cannot embed
    negatives = rel.negative_embeddings(field.encoder)
    sel = q3.select(field.latents, field.autoencoder.model, query, negatives, threshold, level, exact, None if exact else field.grid())
    if instance is None or sel.count == 0:
        return Answer(sel, sel.mask.copy())
    if "ins" not in field.gaussians.features:
        raise LangsurfError(f"{field.ply}: has no instance features (ins_*); --instance needs `langsurf train --stage 3`")
    idx = np.flatnonzero(sel.mask)
    labels = q3.cluster_instances(field.gaussians.features["ins"][idx])
    per_gaussian = np.full(len(sel.mask), -1, dtype=np.int64)
    per_gaussian[idx] = labels
    sizes = np.bincount(labels[labels >= 0]).tolist() if (labels >= 0).any() else []
    if instance == "all":
        return Answer(sel, sel.mask.copy(), per_gaussian, None, sizes)
    if instance == "best":
        chosen = q3.best_instance(labels, sel.relevancy[idx])
    else:
        try:
            chosen = int(instance)
        except ValueError:
            raise LangsurfError(f"--instance {instance!r}: give best, all or an instance index (0 = the largest)") from None
        if not 0 <= chosen < len(sizes):
            raise LangsurfError(f"--instance {chosen}: {text!r} has {len(sizes)} instance(s), indices 0..{len(sizes) - 1}")
    return Answer(sel, per_gaussian == chosen, per_gaussian, chosen, sizes)


def subset(data: ply_format.GaussianData, keep: np.ndarray) -> ply_format.GaussianData:
    """The Gaussians where `keep` [N] bool is true, every property and feature kept."""
    return ply_format.GaussianData(
        means=data.means[keep], sh_dc=data.sh_dc[keep], sh_rest=data.sh_rest[keep], opacity_logits=data.opacity_logits[keep],
        log_scales=data.log_scales[keep], quats=data.quats[keep], features={k: v[keep] for k, v in data.features.items()},
        provenance=dict(data.provenance),
    )
