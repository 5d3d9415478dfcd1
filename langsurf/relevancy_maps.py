"""Per-view, per-level relevancy maps of a text, from hcam.h5 or from the rendered language field.

Two sources, one interface (`maps(view name, query, negatives) -> ({level: [H, W]}, photo [H, W, 3] in [0, 1])`),
shared by `query --heatmaps` and `evaluate` so both score the same maps:
- `SegmentMaps`: hcam.h5's per-segment features painted into each level's segment map, at hcam.h5's map size
  (works before any 3D training);
- `FieldMaps`: the language latents of a stage-2/3 PLY rendered at the view (training size) and decoded per
  pixel with the autoencoder that made them (the paper's 2D protocol).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from langsurf import scene_folder
from langsurf.errors import LangsurfError
from langsurf.formats import autoencoder as ae_format
from langsurf.formats import gaussians as ply_format
from langsurf.formats import scene as scene_format
from langsurf.formats.common import file_digest
from langsurf.models import autoencoder
from langsurf.models import relevancy as rel
from langsurf.models.base import LEVELS
from langsurf.training.common import data_to_gaussians, render_view

SOURCES = ("auto", "field", "hcam")  # auto: the field when a stage-2/3 PLY is present, else hcam.h5


class SegmentMaps:
    """Relevancy from hcam.h5: each segment's feature painted into its level's map, at hcam.h5's map size."""

    name = "hcam"
    interpolation = cv2.INTER_NEAREST  # to resize a map: segment maps stay painted segments

    def __init__(self, scene_path: Path, scene: scene_format.Scene, hcam_path: Path, names: set[str]) -> None:
        data = scene_path.parent
        scene_folder.require(hcam_path, f"`langsurf extract-hcam {data}`")
        self.hcam, _ = scene_folder.read_hcam(scene, scene_path, hcam_path, maps=names)
        self.path, self.encoder, self.dim = hcam_path, self.hcam.encoder, self.hcam.dim
        self.inputs = {"hcam": file_digest(hcam_path)}
        self.scene, self.data = scene, data
        self.index = {img.name: i for i, img in enumerate(scene.images)}

    def maps(self, name: str, query: np.ndarray, negatives: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray]:
        img = self.hcam.image(name)
        maps = rel.level_maps(img.seg, img.features, query, negatives)
        photo = scene_folder.read_image(self.scene.image_path(self.data, self.index[name]), int(self.hcam.options.get("max_image_size", 0)))
        if photo.shape[:2] != (img.height, img.width):
            photo = cv2.resize(photo, (img.width, img.height), interpolation=cv2.INTER_AREA)
        return maps, photo / 255.0


class FieldMaps:
    """Relevancy from the language field: the PLY's latents rendered at the view (training size), decoded per level."""

    name = "field"
    interpolation = cv2.INTER_LINEAR  # to resize a map: a rendered map is smooth

    def __init__(self, scene_path: Path, scene: scene_format.Scene, ply: Path | None, autoencoder_path: Path | None = None) -> None:
        data = scene_path.parent
        if ply is None:
            raise LangsurfError(f"--source field: no stage2.ply or stage3.ply in {data}; run `langsurf train {data} --stage 2` first")
        gdata = ply_format.read(scene_folder.require(ply, f"`langsurf train {data} --stage 2`"))
        if gdata.features.get("lang", np.zeros((0, 0))).shape[1:] != (9,):
            raise LangsurfError(f"{ply}: has no language latents (lang_s_*, lang_m_*, lang_l_*); run `langsurf train {data} --stage 2`")
        ae_path = scene_folder.require(autoencoder_path or data / scene_folder.AUTOENCODER, f"`langsurf fit-autoencoder {data}`")
        made_by = gdata.provenance.get("autoencoder")
        if made_by is not None and made_by != file_digest(ae_path):
            raise LangsurfError(f"{ply}: its latents were trained against another autoencoder than {ae_path}; rerun `langsurf train --stage 2 --force`")
        self.ae = ae_format.read(ae_path)
        self.path, self.encoder, self.dim = ply, gdata.provenance.get("encoder", self.ae.encoder), self.ae.model.dim
        self.inputs = {"gaussians": file_digest(ply), "autoencoder": file_digest(ae_path)}
        self.g = data_to_gaussians(gdata)
        views, _ = scene_folder.load_views(scene_path, scene, scene_folder.scene_downscale(scene, None))
        self.views = {v.name: v for v in views}
        self._last: tuple[str, dict[str, np.ndarray]] | None = None

    def maps(self, name: str, query: np.ndarray, negatives: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray]:
        view = self.views[name]
        maps = {level: rel.relevancy(f, query, negatives) for level, f in self._decoded(name).items()}
        return maps, view.image.numpy().astype(np.float64)

    def _decoded(self, name: str) -> dict[str, np.ndarray]:
        """level -> [H, W, D] decoded features of the view, kept for the next call: evaluate asks every category
        of a view in turn, and the render and decode do not depend on the text."""
        if self._last is None or self._last[0] != name:
            view = self.views[name]
            with torch.no_grad():
                out = render_view(self.g, view.camera, self.g.sh_degree, torch.zeros(3), "auto", channels=self.g.params["lang"])
            lang = out.channels.numpy()  # [H, W, 9]
            self._last = (name, {level: autoencoder.decode(self.ae.model, lang[..., 3 * i : 3 * i + 3]) for i, level in enumerate(LEVELS)})
        return self._last[1]


def open_maps(source: str, scene_path: Path, scene: scene_format.Scene, names: set[str], hcam: Path | None = None,
              ply: Path | None = None, autoencoder_path: Path | None = None) -> SegmentMaps | FieldMaps:
    """The maps of `source` (SOURCES) for the views `names`; `ply` None: the newest of DATA/stage3.ply, stage2.ply."""
    if source not in SOURCES:
        raise LangsurfError(f"--source {source!r}: must be one of {', '.join(SOURCES)}")
    data = scene_path.parent
    ply = ply or scene_folder.newest_stage_ply(data)
    if source == "field" or (source == "auto" and ply is not None):
        return FieldMaps(scene_path, scene, ply, autoencoder_path)
    return SegmentMaps(scene_path, scene, hcam or data / scene_folder.HCAM, names)
