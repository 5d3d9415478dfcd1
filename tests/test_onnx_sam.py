"""The ONNX Runtime SAM mask generator: the numpy post-processing by hand, and tiny models end to end."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from langsurf.errors import LangsurfError
from langsurf.models.base import LEVELS
from langsurf.models.onnx_sam import (
    AutoMaskOptions, OnnxSamMaskGenerator, PerPromptDecoder, automatic_masks, box_iou, box_nms, mask_boxes,
    point_grid, prompt_batch, sam_pixels, stability_score, upsample_logits,
)
from tests import tiny_models as tm

EVERYTHING = AutoMaskOptions(points_per_side=6, points_per_batch=10, pred_iou_thresh=-1.0, stability_score_thresh=0.0)


@pytest.fixture(scope="module")
def sam_dir() -> Path:
    return tm.shared_folder("sam")


# --- post-processing against hand-computed cases ---


def test_point_grid() -> None:
    grid = point_grid(2)
    np.testing.assert_allclose(grid, [[0.25, 0.25], [0.75, 0.25], [0.25, 0.75], [0.75, 0.75]])
    assert point_grid(32).shape == (1024, 2)


def test_stability_score() -> None:
    logits = np.full((2, 4, 4), -5.0)
    logits[0, :2, :2] = 5.0  # 4 pixels far above 0: stable
    logits[1, :2, :] = 0.5  # 8 pixels just above 0: none above +1, all above -1
    logits[1, 0, 0] = 2.0  # ... except one
    np.testing.assert_allclose(stability_score(logits, 0.0, 1.0), [1.0, 1 / 8])


def test_boxes_iou_and_nms() -> None:
    masks = np.zeros((2, 5, 6), bool)
    masks[0, 1:3, 2:5] = True
    masks[1, 4, 0] = True
    np.testing.assert_array_equal(mask_boxes(masks), [[2, 1, 4, 2], [0, 4, 0, 4]])
    boxes = np.array([[0, 0, 10, 10], [0, 0, 10, 9], [20, 20, 30, 30], [5, 0, 15, 10]], float)
    iou = box_iou(boxes, boxes)
    np.testing.assert_allclose(iou[0], [1.0, 0.9, 0.0, 50 / 150])
    scores = np.array([0.8, 0.9, 0.7, 0.95])
    # 3 (best) is kept; 1 overlaps 3 by 45/145 < 0.7: kept; 0 overlaps 1 by 0.9: dropped; 2 is apart: kept
    np.testing.assert_array_equal(box_nms(boxes, scores, 0.7), [3, 1, 2])


def test_sam_pixels_and_upsampling() -> None:
    image = np.zeros((30, 60, 3), np.uint8)
    pixels, resized = sam_pixels(image, 64, (0.5, 0.5, 0.5), (0.25, 0.25, 0.25))
    assert pixels.shape == (1, 3, 64, 64) and resized == (32, 64)
    np.testing.assert_allclose(pixels[0, :, :32], -2.0)  # (0 - 0.5) / 0.25
    np.testing.assert_allclose(pixels[0, :, 32:], 0.0)  # the padding
    low = np.zeros((3, 16, 16), np.float32)
    low[0] = 7.0
    low[1, :, :8] = 1.0  # left half of the padded frame = left half of the image (its width fills the frame)
    low[2, 8:] = 1.0  # bottom half of the frame is padding: cropped away
    up = upsample_logits(low, 64, resized, (30, 60))
    assert up.shape == (3, 30, 60)
    np.testing.assert_allclose(up[0], 7.0)
    assert (up[1][:, :25] > 0.99).all() and (up[1][:, 35:] < 0.01).all()
    assert (up[2][:27] < 0.01).all() and up[2].max() < 0.5  # only bilinear bleed at the image's last rows


def test_upsampling_equals_torch_interpolate() -> None:
    """SAM's post-processing in torch (interpolate to S x S, crop, interpolate to H x W) gives the same logits."""
    low = np.random.default_rng(0).normal(size=(4, 32, 32)).astype(np.float32)
    for resized, out in [((48, 64), (60, 80)), ((64, 40), (200, 125)), ((64, 64), (20, 20))]:
        ref = torch.nn.functional.interpolate(torch.from_numpy(low)[None], size=(64, 64), mode="bilinear", align_corners=False)
        ref = ref[..., : resized[0], : resized[1]]
        ref = torch.nn.functional.interpolate(ref, size=out, mode="bilinear", align_corners=False)[0]
        np.testing.assert_allclose(upsample_logits(low, 64, resized, out), ref.numpy(), atol=1e-4)


def test_automatic_masks_with_known_decoder() -> None:
    """A fake SAM whose mask k for a point is a square around it: checks grid, filters, NMS and levels."""
    height, width = 40, 80
    half = {0: 6, 1: 12, 2: 200}  # s: small squares, m: medium, l: covers everything

    def embed(pixels: np.ndarray) -> np.ndarray:
        assert pixels.shape == (1, 3, 64, 64)
        return np.zeros((1, 4, 16, 16), np.float32)

    def decode(embeddings: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ys, xs = np.mgrid[0:64, 0:64] + 0.5  # the 64 x 64 input frame, upsampled 4x from 16 x 16 below
        logits = np.empty((len(points), 3, 16, 16), np.float32)
        for b, (x, y) in enumerate(points):
            for k in range(3):
                inside = (np.abs(xs - x) < half[k] * 0.8) & (np.abs(ys - y) < half[k] * 0.8)
                logits[b, k] = np.where(inside, 50.0, -50.0)[2::4, 2::4]  # sharp edges: stable
        iou = np.tile([0.9, 0.5, 0.95], (len(points), 1)).astype(np.float32)
        iou[points[:, 0] > 32, 0] = 0.6  # small masks are not confident on the right half
        return logits, iou

    calls = []

    def counted(embeddings: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        calls.append(len(points))
        return decode(embeddings, points)

    upscaled = []

    class Decoder(PerPromptDecoder):
        def masks(self, state: np.ndarray, rows: np.ndarray) -> np.ndarray:
            upscaled.append(len(rows))
            return state[rows]

    result = automatic_masks(np.zeros((height, width, 3), np.uint8), embed, Decoder(counted), 64, (0, 0, 0), (1, 1, 1),
                             AutoMaskOptions(points_per_side=4, points_per_batch=5))
    assert calls == [5, 5, 5, 1] and upscaled == calls  # every prompt passes at level l
    assert set(result) == set(LEVELS)
    assert result["m"] == []  # predicted IoU 0.5 < 0.7
    assert len(result["l"]) == 1  # 16 copies of the whole image, NMS keeps one
    assert result["l"][0].all()
    assert len(result["s"]) == 8  # the left half's 8 points; their squares are apart
    for mask in result["s"]:
        assert mask.shape == (height, width) and mask.dtype == bool and 0 < mask.sum() < 0.1 * mask.size


# --- tiny models exported to ONNX ---


def test_generate_levels_of_image_size(sam_dir: Path) -> None:
    generator = OnnxSamMaskGenerator(sam_dir, EVERYTHING)
    assert generator.name == f"onnx:{sam_dir}"
    for height, width in [(48, 64), (70, 35)]:
        masks = generator.generate(tm.random_image(height, width, seed=height))
        assert set(masks) == set(LEVELS)
        for level in LEVELS:
            assert 1 <= len(masks[level]) <= 36
            for mask in masks[level]:
                assert mask.shape == (height, width) and mask.dtype == bool and mask.any()


def test_default_options_are_langsplat(sam_dir: Path) -> None:
    options = AutoMaskOptions()
    assert (options.points_per_side, options.pred_iou_thresh, options.stability_score_thresh,
            options.box_nms_thresh) == (32, 0.7, 0.85, 0.7)
    recorded = json.loads(json.dumps(OnnxSamMaskGenerator(sam_dir).options()))  # what extract-hcam records
    assert recorded["points_per_side"] == 32 and recorded["input_size"] == tm.SAM_IMAGE_SIZE


def _torch_reference(sam_dir: Path) -> tuple[torch.nn.Module, torch.nn.Module]:
    """The torch encoder and one-call decoder the folder was exported from: transformers' SamModel as it runs
    it (SamDecoder, today's reference), or the plain stand-in's stages chained."""
    if tm.HAS_TRANSFORMERS:
        import transformers

        from langsurf.models.export import SamDecoder, SamEncoder

        model = transformers.SamModel.from_pretrained(sam_dir.parent / "sam_checkpoint").eval()
        return SamEncoder(model), SamDecoder(model)
    return tm.write_tiny_sam_folder(sam_dir.parent / "again")


def _staged(generator: OnnxSamMaskGenerator, embeddings: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The three ONNX decoder graphs chained over every prompt -> (mask logits [B, 3, m, m], iou [B, 3])."""
    iou, state = generator.prompts(generator.context(embeddings), points)
    return generator.masks(state, np.arange(len(points))), iou


def _compare(folder: Path, encoder: torch.nn.Module, decoder: torch.nn.Module) -> None:
    generator = OnnxSamMaskGenerator(folder)
    pixels, _ = sam_pixels(tm.random_image(50, 64), generator.input_size, generator._mean, generator._std)
    embeddings = generator._embed(pixels)
    for batch in (1, 7):  # the point batch is a dynamic axis
        points = np.random.default_rng(batch).uniform(0, generator.input_size, (batch, 2)).astype(np.float32)
        masks, iou = _staged(generator, embeddings, points)
        with torch.no_grad():
            ref_embeddings = encoder(torch.from_numpy(pixels))
            ref_masks, ref_iou = decoder(ref_embeddings, torch.from_numpy(points))
        np.testing.assert_allclose(embeddings, ref_embeddings.numpy(), atol=1e-4, rtol=1e-4)
        assert masks.shape == (batch, 3, 4 * embeddings.shape[-1], 4 * embeddings.shape[-1])
        scale = max(float(np.abs(ref_masks.numpy()).max()), 1e-30)  # random tiny SAMs give logits near 1e-4
        np.testing.assert_allclose(masks / scale, ref_masks.numpy() / scale, atol=1e-4)
        np.testing.assert_allclose(iou, ref_iou.numpy(), atol=1e-5)


def test_onnx_equals_torch(sam_dir: Path) -> None:
    _compare(sam_dir, *_torch_reference(sam_dir))


@pytest.mark.skipif(not tm.HAS_TRANSFORMERS, reason="transformers not installed")
def test_staged_decoder_equals_transformers() -> None:
    """The folded decoder stages and the blocked encoder against transformers' SamModel, in float64 so that only
    a wrong fold could differ, on a checkpoint whose weights are far from zero."""
    import tempfile

    import transformers

    from langsurf.models.export import SamDecoder, SamEncoder, staged_sam_decoder

    with tempfile.TemporaryDirectory() as folder:
        tm.save_tiny_sam(Path(folder), seed=3, initializer_range=0.5)
        model = transformers.SamModel.from_pretrained(folder).eval().double()
    embeddings = torch.randn(1, 32, 8, 8, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    points = torch.rand(9, 2, generator=torch.Generator().manual_seed(1), dtype=torch.float64) * tm.SAM_IMAGE_SIZE
    with torch.no_grad():
        ref_masks, ref_iou = SamDecoder(model)(embeddings, points)
        masks, iou = staged_sam_decoder(model)(embeddings, points)
    pixels = torch.randn(1, 3, 64, 64, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    with torch.no_grad():
        ref = model.vision_encoder(pixels)[0]
        for rows in (3, 8):  # the global attention in blocks of 3 query rows (3, 3, 2), or whole
            torch.testing.assert_close(SamEncoder(model, rows)(pixels), ref, atol=1e-10 * float(ref.abs().max()), rtol=0)
    scale = float(ref_masks.abs().max())
    assert scale > 1.0 and float(ref_iou.abs().max()) > 0.1  # weights large enough that a wrong fold would show
    torch.testing.assert_close(masks / scale, ref_masks / scale, atol=1e-10, rtol=0)
    torch.testing.assert_close(iou, ref_iou, atol=1e-10, rtol=0)


def test_staged_masks_equal_one_call_masks(sam_dir: Path) -> None:
    """automatic_masks through the staged ONNX graphs (upscaling only prompts whose IoU passes) gives the masks
    that SAM's one-call decoder gives (every prompt upscaled), with the filters off and with an IoU threshold
    that keeps some prompts and drops others."""
    encoder, reference = _torch_reference(sam_dir)

    def decode(embeddings: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        with torch.no_grad():
            masks, iou = reference(torch.from_numpy(embeddings), torch.from_numpy(points))
        return masks.numpy(), iou.numpy()

    generator = OnnxSamMaskGenerator(sam_dir)
    image = tm.random_image(45, 60, seed=4)
    pixels, _ = sam_pixels(image, generator.input_size, generator._mean, generator._std)
    iou = _staged(generator, generator._embed(pixels), (point_grid(6) * 48).astype(np.float32))[1]
    median = float(np.median(iou))
    for options in (EVERYTHING, AutoMaskOptions(points_per_side=6, points_per_batch=7, pred_iou_thresh=median,
                                                stability_score_thresh=0.0)):
        args = (generator.input_size, generator._mean, generator._std, options)
        staged = automatic_masks(image, generator._embed, generator, *args)
        one_call = automatic_masks(image, generator._embed, PerPromptDecoder(decode), *args)
        assert sum(map(len, staged.values())) > 0
        for level in LEVELS:
            assert len(staged[level]) == len(one_call[level])
            for a, b in zip(staged[level], one_call[level]):
                assert (a != b).mean() < 0.01  # a pixel whose logit is within float rounding of 0 may flip


def test_prompt_batch_follows_the_memory_budget() -> None:
    options = AutoMaskOptions(points_per_batch=64, decoder_memory_mb=100)
    assert prompt_batch(options, 0) == 64  # no estimate: the cap
    assert prompt_batch(options, 2**20) == 64
    assert prompt_batch(options, 4 * 2**20) == 25
    assert prompt_batch(options, 2**30) == 1  # one prompt per call however large


def test_bad_options() -> None:
    for name in ("points_per_side", "points_per_batch", "decoder_memory_mb"):
        with pytest.raises(LangsurfError, match=f"--{name.replace('_', '-')} 0: must be at least 1"):
            AutoMaskOptions(**{name: 0})


def test_tiny_sam_without_transformers(tmp_path: Path) -> None:
    """The plain-torch SAM stand-in exports and runs too (the path taken where transformers is absent)."""
    encoder, decoder = tm.write_tiny_sam_folder(tmp_path / "sam")
    _compare(tmp_path / "sam", encoder, decoder)
    masks = OnnxSamMaskGenerator(tmp_path / "sam", EVERYTHING).generate(tm.random_image(32, 48))
    assert all(m.shape == (32, 48) for level in LEVELS for m in masks[level])


def test_quantized_encoder(tmp_path: Path) -> None:
    """--quantize: the encoder's weights in int8, recorded in config.json and in the backend's options; its
    embeddings stay close to the float encoder's, and the masks come out as usual."""
    from langsurf.models.onnx_session import QUANTIZED_OPS

    encoder, _ = tm.write_tiny_sam_folder(tmp_path / "sam", quantize=True)
    assert json.loads((tmp_path / "sam" / "config.json").read_text())["encoder_quantized"] is True
    ops = {n.op_type for n in onnx.load(str(tmp_path / "sam" / "encoder.onnx")).graph.node}
    assert ops & set(QUANTIZED_OPS)
    generator = OnnxSamMaskGenerator(tmp_path / "sam", EVERYTHING)
    assert generator.options()["encoder_quantized"] is True
    pixels, _ = sam_pixels(tm.random_image(40, 64), generator.input_size, generator._mean, generator._std)
    with torch.no_grad():
        ref = encoder(torch.from_numpy(pixels)).numpy()
    assert np.abs(generator._embed(pixels) - ref).max() < 0.1 * np.abs(ref).max()
    assert all(m.shape == (40, 64) for level in LEVELS for m in generator.generate(tm.random_image(40, 64))[level])


def _plain_folder(out: Path, channels: int) -> Path:
    from langsurf.models.export import StagedSamDecoder, write_sam_folder

    decoder = StagedSamDecoder(tm.TinySamContext(), tm.TinySamPrompts(channels), tm.TinySamMasks())
    write_sam_folder(tm.TinySamEncoder(channels), decoder, tm.SAM_IMAGE_SIZE, out)
    return out


def test_broken_folders(sam_dir: Path, tmp_path: Path) -> None:
    folder = tmp_path / "sam"
    shutil.copytree(sam_dir, folder)
    (folder / "decoder_prompts.onnx").write_bytes(b"garbage" * 20)
    with pytest.raises(LangsurfError, match="decoder_prompts.onnx: not a readable ONNX model.*models export sam"):
        OnnxSamMaskGenerator(folder)
    shutil.copy(sam_dir / "encoder.onnx", folder / "decoder_prompts.onnx")  # an encoder where the decoder belongs
    with pytest.raises(LangsurfError, match=r"decoder_prompts.onnx: inputs are pixel_values \(rank 4\), expected image_context"):
        OnnxSamMaskGenerator(folder)
    other = _plain_folder(tmp_path / "other", channels=8)  # another model's decoder: other widths
    shutil.copy(other / "decoder_prompts.onnx", folder / "decoder_prompts.onnx")
    with pytest.raises(LangsurfError, match=r"decoder_prompts.onnx: image_context has shape \[1024, 8\], decoder_context.onnx implies"):
        OnnxSamMaskGenerator(folder)
    shutil.copy(sam_dir / "decoder_prompts.onnx", folder / "decoder_prompts.onnx")
    (folder / "encoder.onnx").unlink()
    with pytest.raises(LangsurfError, match="encoder.onnx: missing"):
        OnnxSamMaskGenerator(folder)
    config = json.loads((sam_dir / "config.json").read_text())
    shutil.copy(sam_dir / "encoder.onnx", folder / "encoder.onnx")
    (folder / "config.json").write_text(json.dumps({**config, "image_size": 1024}))
    with pytest.raises(LangsurfError, match=r"encoder.onnx: pixel_values has shape \[1, 3, 64, 64\], config.json implies \[1, 3, 1024, 1024\]"):
        OnnxSamMaskGenerator(folder)
    (folder / "config.json").write_text(json.dumps({**config, "kind": "clip"}))
    with pytest.raises(LangsurfError, match="describes a 'clip' model, not 'sam'"):
        OnnxSamMaskGenerator(folder)
    (folder / "config.json").write_text(json.dumps({**config, "format_version": 1}))  # a folder from before the stages
    with pytest.raises(LangsurfError, match="format_version 1, this langsurf reads 2.*models export sam"):
        OnnxSamMaskGenerator(folder)


def test_quantized_decoder_is_refused(sam_dir: Path, tmp_path: Path) -> None:
    from onnxruntime.quantization import QuantType, quantize_dynamic

    folder = tmp_path / "sam"
    shutil.copytree(sam_dir, folder)
    quantize_dynamic(sam_dir / "decoder_prompts.onnx", folder / "decoder_prompts.onnx", weight_type=QuantType.QInt8)
    with pytest.raises(LangsurfError, match=r"decoder_prompts.onnx: a quantised graph \(.*\); only the encoder may be quantised"):
        OnnxSamMaskGenerator(folder)


# --- extract-hcam with SAM: options and images without segments ---


def test_extract_hcam_points_per_side_and_no_segment(sam_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from typer.testing import CliRunner

    from langsurf.cli.main import app
    from langsurf.stages import extract_hcam as stage
    from tests import test_hcam

    data = tmp_path / "scene"
    test_hcam.toy_scene(data, views=2)
    # random tiny weights: no predicted IoU passes LangSplat's 0.7, so no image has a segment
    result = CliRunner().invoke(app, ["extract-hcam", str(data), "--masks", f"onnx:{sam_dir}", "--points-per-side", "4", "-q"])
    assert isinstance(result.exception, LangsurfError)
    assert "no segment in any of the 2 images" in str(result.exception) and not (data / "hcam.h5").exists()
    for masks, message in (("classic", "applies to the SAM backends"), (f"onnx:{sam_dir}", "must be at least 1")):
        result = CliRunner().invoke(app, ["extract-hcam", str(data), "--masks", masks, "--points-per-side", "0"])
        assert isinstance(result.exception, LangsurfError) and message in str(result.exception)

    class FirstImageOnly:  # segments in the first image only
        name = "first-only"

        def __init__(self) -> None:
            self.calls = 0

        def generate(self, image: np.ndarray) -> dict[str, list[np.ndarray]]:
            self.calls += 1
            mask = np.zeros(image.shape[:2], bool)
            mask[:10, :10] = True
            return {level: [mask] if self.calls == 1 else [] for level in LEVELS}

    monkeypatch.setattr(stage, "make_mask_generator", lambda spec, points_per_side=None: FirstImageOnly())
    result = CliRunner().invoke(app, ["extract-hcam", str(data), "--force", "-q"])
    assert result.exit_code == 0, result.output
    assert "warning: 1 of 2 images have no segment from --masks classic (view_01.png)" in result.output
