"""What stages 2 and 3 read beside the photos: hcam.h5's segment maps and latents per training view, checked
against the scene's images and the autoencoder that made the latents, and the Gaussians of the previous stage.

A view's supervision: per level s, m, l a segment map [H, W] (int64, -1 = none) at the view's size (nearest
resampling when hcam.h5 was extracted at another size) and the segments' latents [M, 3]; the l-level segments are
the instance masks (L_icd).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch import Tensor

from langsurf import scene_folder
from langsurf.errors import LangsurfError
from langsurf.formats import gaussians as ply_format
from langsurf.formats import hcam as hcam_format
from langsurf.formats import scene as scene_format
from langsurf.formats.common import file_digest
from langsurf.models.base import LEVELS
from langsurf.scene_folder import View
from langsurf.splat.gaussians import Gaussians
from langsurf.training.common import data_to_gaussians
from langsurf.training.loop import TrainPaths

LATENT = hcam_format.LATENT_DIM  # 3 channels per level
LANG_WIDTH = LATENT * len(LEVELS)  # params["lang"]: [N, 9], levels s, m, l side by side


@dataclass
class Segments:
    """One view's HCAM supervision."""

    seg: dict[str, Tensor]  # level -> [H, W] int64, -1 = no segment
    latents: dict[str, Tensor]  # level -> [M_level, 3] float32

    def count(self, level: str) -> int:
        return int(self.latents[level].shape[0])


@dataclass
class LanguageInputs:
    hcam_path: Path
    autoencoder_path: Path
    segments: dict[str, Segments]  # by view name
    encoder: str  # the dense encoder backend that made the features (hcam.h5)
    digests: dict[str, str]  # hcam, autoencoder: file digests (up-to-date key and provenance)


def language_paths(paths: TrainPaths) -> tuple[Path, Path]:
    """(hcam.h5, autoencoder.h5) of a stage-2/3 run: as given, else beside scene.h5."""
    folder = paths.scene.parent
    return paths.hcam or folder / scene_folder.HCAM, paths.autoencoder or folder / scene_folder.AUTOENCODER


def previous_ply(paths: TrainPaths, stage: int) -> Path:
    """The PLY stage `stage` starts from: as given, else stage<stage-1>.ply beside the output."""
    return paths.previous or paths.out.parent / scene_folder.stage_ply(stage - 1)


def read_language_inputs(paths: TrainPaths, scene: scene_format.Scene, views: list[View]) -> LanguageInputs:
    """hcam.h5's maps and latents of `views`, after checking that hcam.h5 was made from the scene's images, has
    latents, and that those latents came from the autoencoder.h5."""
    hcam_path, autoencoder_path = language_paths(paths)
    hcam, _ = scene_folder.read_hcam(scene, paths.scene, hcam_path, maps={v.name for v in views})
    if not hcam.has_latents:
        raise LangsurfError(f"{hcam_path}: has no latents; run `langsurf fit-autoencoder {hcam_path.parent}` first")
    scene_folder.require(autoencoder_path, f"`langsurf fit-autoencoder {autoencoder_path.parent}`")
    ae_digest = file_digest(autoencoder_path)
    if hcam.autoencoder != ae_digest:
        raise LangsurfError(
            f"{autoencoder_path} is not the autoencoder that made the latents in {hcam_path}; "
            f"rerun `langsurf fit-autoencoder {hcam_path.parent} --force`"
        )
    segments = {}
    for view in views:
        img = hcam.image(view.name)
        assert img.latents is not None  # has_latents
        segments[view.name] = Segments(
            seg={lv: _resized(img.seg[lv], view.camera.width, view.camera.height) for lv in LEVELS},
            latents={lv: torch.from_numpy(np.asarray(img.latents[lv], dtype=np.float32)) for lv in LEVELS},
        )
    return LanguageInputs(hcam_path, autoencoder_path, segments, hcam.encoder, {"hcam": file_digest(hcam_path), "autoencoder": ae_digest})


def _resized(seg: np.ndarray, width: int, height: int) -> Tensor:
    if seg.shape != (height, width):
        seg = cv2.resize(seg.astype(np.int32), (width, height), interpolation=cv2.INTER_NEAREST)
    return torch.from_numpy(seg.astype(np.int64))


def read_previous_stage(paths: TrainPaths, stage: int, needs: tuple[str, ...] = ()) -> tuple[Gaussians, dict[str, Any], str]:
    """(Gaussians, provenance, file digest) of the PLY stage `stage` starts from; LangsurfError naming the command
    that makes it when it is missing or lacks the features `needs`."""
    path = previous_ply(paths, stage)
    stage -= 1
    scene_folder.require(path, f"`langsurf train {path.parent} --stage {stage}`")
    data = ply_format.read(path)
    missing = [name for name in needs if name not in data.features]
    if missing:
        raise LangsurfError(f"{path}: has no {', '.join(missing)} features; is it from `langsurf train --stage {stage}`?")
    return data_to_gaussians(data), ply_format.read_provenance(path), file_digest(path)


def check_latent_source(ply_path: Path, provenance: dict[str, Any], language: LanguageInputs) -> None:
    """Refuse a stage-2/3 PLY whose latents came from another autoencoder than the scene's current one."""
    made_by = provenance.get("inputs", {}).get("autoencoder")
    if made_by is not None and made_by != language.digests["autoencoder"]:
        raise LangsurfError(
            f"{ply_path}: its language latents were trained against another autoencoder.h5 than "
            f"{language.autoencoder_path}; rerun `langsurf train --stage 2 --force`"
        )
