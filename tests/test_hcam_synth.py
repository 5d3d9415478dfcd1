"""End to end on a synthetic scene (slow): synth -> colmap import -> extract-hcam -> fit-autoencoder.

The acceptance figures of the built-in backends, before any 3D training, against the scene's ground truth.
bench/hcam.py prints the same figures for more seeds.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from langsurf.formats import hcam as hcam_format
from langsurf.models import relevancy as rel
from langsurf.models.palette import PaletteEncoder
from langsurf.stages.colmap import ColmapConfig, run_colmap
from langsurf.stages.extract_hcam import ExtractHcamConfig, run_extract_hcam
from langsurf.stages.fit_autoencoder import FitAutoencoderConfig, run_fit_autoencoder

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from langsurf.synth import SynthConfig, generate

    data = tmp_path_factory.mktemp("synth")
    generate(data, SynthConfig(seed=0, views=8))
    run_colmap(data, ColmapConfig(source="colmap"))
    run_extract_hcam(data, ExtractHcamConfig())
    return data


def _gt(data: Path, kind: str, name: str) -> np.ndarray:
    return np.load(data / "gt" / kind / f"{Path(name).stem}.npy")


def test_relevancy_segments_every_colour_category(scene: Path) -> None:
    categories = json.loads((scene / "gt" / "scene.json").read_text())["categories"]
    enc = PaletteEncoder()
    negatives = rel.negative_embeddings(enc)
    ious = []
    for img in hcam_format.read(scene / "hcam.h5").images:
        category = _gt(scene, "category", img.name)
        for k, name in enumerate(categories):
            if not (category == k).any():
                continue
            q = enc.encode_text(name)
            maps = {lv: rel.segment_relevancy(img.seg[lv], rel.relevancy(img.features[lv], q, negatives)) for lv in img.seg}
            pred, _ = rel.predict_mask(maps, smooth_size=5)
            ious.append(rel.iou(pred, category == k))
    assert np.mean(ious) >= 0.8


def test_l_masks_cover_objects(scene: Path) -> None:
    best = []
    for img in hcam_format.read(scene / "hcam.h5").images:
        instance, seg = _gt(scene, "instance", img.name), img.seg["l"]
        for i in np.unique(instance[instance >= 0]):
            obj = instance == i
            if obj.sum() >= 100:
                best.append(max(rel.iou(seg == j, obj) for j in np.unique(seg[obj]) if j >= 0))
    # Two touching objects of the same colour share one l mask (a colour-only segmenter cannot split them):
    # that is the remaining ~10% below 0.7 (see bench/hcam.py).
    assert np.mean(np.array(best) >= 0.7) >= 0.8 and np.median(best) >= 0.85


def test_autoencoder_reconstructs_held_out_segments(scene: Path) -> None:
    r = run_fit_autoencoder(scene, FitAutoencoderConfig())
    assert r.heldout_cosine >= 0.95
    assert hcam_format.read(scene / "hcam.h5", maps=False).has_latents
