"""The transformers backends on tiny random checkpoints; they agree with the ONNX backends exported from them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("transformers")

from langsurf.errors import LangsurfError  # noqa: E402
from langsurf.models.hf import HFClipEncoder, HFSamMaskGenerator  # noqa: E402
from langsurf.models.onnx_clip import OnnxClipEncoder  # noqa: E402
from langsurf.models.onnx_sam import AutoMaskOptions, OnnxSamMaskGenerator, sam_pixels  # noqa: E402
from langsurf.models.registry import make_encoder, make_mask_generator  # noqa: E402
from tests import tiny_models as tm  # noqa: E402

EVERYTHING = AutoMaskOptions(points_per_side=5, pred_iou_thresh=-1.0, stability_score_thresh=0.0)


@pytest.fixture(scope="module")
def clip() -> tuple[Path, Path]:
    """(checkpoint folder, the ONNX folder exported from it)."""
    onnx_dir = tm.shared_folder("clip")
    return onnx_dir.parent / "clip_checkpoint", onnx_dir


@pytest.fixture(scope="module")
def sam() -> tuple[Path, Path]:
    onnx_dir = tm.shared_folder("sam")
    return onnx_dir.parent / "sam_checkpoint", onnx_dir


def test_clip_shapes_and_agreement_with_onnx(clip: tuple[Path, Path]) -> None:
    checkpoint, onnx_dir = clip
    encoder = HFClipEncoder(str(checkpoint))
    assert encoder.name == f"transformers:{checkpoint}"
    image = tm.random_image(120, 160, seed=5)
    features = encoder.encode_image(image)
    grid = tm.CLIP_IMAGE_SIZE // tm.CLIP_PATCH
    assert features.shape == (encoder.dim, grid, grid) and features.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(features, axis=0), 1.0, atol=1e-5)
    onnx = OnnxClipEncoder(onnx_dir)
    np.testing.assert_allclose(features, onnx.encode_image(image), atol=1e-5)
    text = encoder.encode_text("the blue bowl")
    np.testing.assert_allclose(np.linalg.norm(text), 1.0, atol=1e-5)
    np.testing.assert_allclose(text, onnx.encode_text("the blue bowl"), atol=1e-5)
    with pytest.raises(LangsurfError, match="no tokens"):
        encoder.encode_text(" ")


def test_sam_masks_and_agreement_with_onnx(sam: tuple[Path, Path]) -> None:
    checkpoint, onnx_dir = sam
    generator = HFSamMaskGenerator(str(checkpoint), EVERYTHING)
    masks = generator.generate(tm.random_image(45, 60))
    assert set(masks) == {"s", "m", "l"}
    for level in masks.values():
        assert level and all(m.shape == (45, 60) and m.dtype == bool for m in level)
    onnx = OnnxSamMaskGenerator(onnx_dir, EVERYTHING)
    pixels, _ = sam_pixels(tm.random_image(45, 60), generator.input_size, generator._mean, generator._std)
    points = np.array([[5.0, 7.0], [40.0, 20.0], [60.0, 60.0]], np.float32)
    rows = np.arange(len(points))
    hf_iou, hf_state = generator.prompts(generator.context(generator._embed(pixels)), points)
    onnx_iou, onnx_state = onnx.prompts(onnx.context(onnx._embed(pixels)), points)
    hf_masks, onnx_masks = generator.masks(hf_state, rows), onnx.masks(onnx_state, rows)
    np.testing.assert_allclose(hf_masks, onnx_masks, atol=1e-4, rtol=1e-4)
    np.testing.assert_allclose(hf_iou, onnx_iou, atol=1e-5)


def test_registry_builds_every_real_backend(clip: tuple[Path, Path], sam: tuple[Path, Path]) -> None:
    assert isinstance(make_encoder(f"transformers:{clip[0]}"), HFClipEncoder)
    assert isinstance(make_encoder(f"onnx:{clip[1]}"), OnnxClipEncoder)
    assert isinstance(make_mask_generator(f"transformers:{sam[0]}"), HFSamMaskGenerator)
    assert isinstance(make_mask_generator(f"onnx:{sam[1]}"), OnnxSamMaskGenerator)


def test_bad_checkpoints(clip: tuple[Path, Path], sam: tuple[Path, Path], tmp_path: Path) -> None:
    with pytest.raises(LangsurfError, match="cannot load a CLIP checkpoint"):
        HFClipEncoder(str(tmp_path))
    with pytest.raises(LangsurfError, match="checkpoint folder not found"):
        HFSamMaskGenerator(str(tmp_path / "nowhere"))
    with pytest.raises(LangsurfError, match="a 'clip' checkpoint, not SAM"):
        HFSamMaskGenerator(str(clip[0]))
    with pytest.raises(LangsurfError, match="a 'sam' checkpoint, not CLIP"):
        HFClipEncoder(str(sam[0]))
