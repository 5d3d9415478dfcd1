"""The ONNX Runtime CLIP encoder on tiny random models exported inside the tests."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from langsurf.errors import LangsurfError
from langsurf.models.export import ClipText, MaskClipVision, resample_position_embedding
from langsurf.models.onnx_clip import OnnxClipEncoder, clip_pixels
from tests import tiny_models as tm


@pytest.fixture(scope="module")
def clip_dir() -> Path:
    return tm.shared_folder("clip")


@pytest.fixture(scope="module")
def tiny_clip(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, tm.TinyClip]:
    """A TinyClip (plain torch, no transformers) exported at a non-square input: 16 x 24 px -> 2 x 3 grid."""
    out = tmp_path_factory.mktemp("tinyclip") / "onnx"
    return out, tm.write_tiny_clip_folder(out, image_size=(16, 24))


def _normalised(x: np.ndarray, axis: int) -> np.ndarray:
    return x / np.linalg.norm(x, axis=axis, keepdims=True)


def test_dense_features_shape_and_norm(clip_dir: Path) -> None:
    encoder = OnnxClipEncoder(clip_dir)
    features = encoder.encode_image(tm.random_image(240, 320))
    grid = tm.CLIP_IMAGE_SIZE // tm.CLIP_PATCH
    assert features.shape == (encoder.dim, grid, grid) and features.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(features, axis=0), 1.0, atol=1e-5)
    assert encoder.name == f"onnx:{clip_dir}"
    text = encoder.encode_text("a photo of the red cat")
    assert text.shape == (encoder.dim,) and text.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(text), 1.0, atol=1e-5)
    assert np.abs(text - encoder.encode_text("a blue bowl")).max() > 1e-3  # different text, different embedding


def test_onnx_equals_torch_graphs(tiny_clip: tuple[Path, tm.TinyClip]) -> None:
    folder, model = tiny_clip
    encoder = OnnxClipEncoder(folder)
    image = tm.random_image(60, 90, seed=3)
    features = encoder.encode_image(image)
    assert features.shape == (encoder.dim, 2, 3)
    pixels = torch.from_numpy(clip_pixels(image, (16, 24), encoder._mean, encoder._std))
    with torch.no_grad():
        ref = MaskClipVision(model, (2, 3))(pixels)[0].numpy()
        ids = encoder.tokenizer.encode("the green bowl")
        ref_text = ClipText(model, encoder.tokenizer.eos_id)(torch.from_numpy(ids))[0].numpy()
    np.testing.assert_allclose(features, _normalised(ref, 0), atol=1e-5)
    np.testing.assert_allclose(encoder.encode_text("the green bowl"), _normalised(ref_text, 0), atol=1e-5)


def test_maskclip_value_path_by_hand(tiny_clip: tuple[Path, tm.TinyClip]) -> None:
    """The last block is the value path: with one layer, a hand-written ViT gives the same features."""
    _, model = tiny_clip
    vision = model.vision_model
    pixels = torch.randn(1, 3, 16, 24)
    with torch.no_grad():
        patches = torch.nn.functional.unfold(pixels, kernel_size=8, stride=8).transpose(1, 2)  # [1, 6, 192]
        tokens = patches @ vision.embeddings.patch_embedding.weight.reshape(32, -1).T  # the conv as a matmul
        x = torch.cat([vision.embeddings.class_embedding[None, None], tokens], 1)
        x = vision.pre_layrnorm(x + resample_position_embedding(vision.embeddings.position_embedding.weight, (2, 3)))
        first, last = vision.encoder.layers
        h = first.layer_norm1(x)
        q, k, v = (p(h).view(1, 7, 2, 16).transpose(1, 2) for p in (first.self_attn.q_proj, first.self_attn.k_proj, first.self_attn.v_proj))
        attn = torch.softmax(q @ k.transpose(-1, -2) / 4.0, dim=-1) @ v
        x = x + first.self_attn.out_proj(attn.transpose(1, 2).reshape(1, 7, 32))
        x = x + first.mlp(first.layer_norm2(x))
        y = x + last.self_attn.out_proj(last.self_attn.v_proj(last.layer_norm1(x)))
        y = y + last.mlp(last.layer_norm2(y))
        ref = model.visual_projection(vision.post_layernorm(y[0, 1:]))  # [6, D]
        out = MaskClipVision(model, (2, 3))(pixels)[0]  # [D, 2, 3]
    torch.testing.assert_close(out.reshape(out.shape[0], -1).T, ref, atol=1e-5, rtol=1e-5)


@pytest.mark.skipif(not tm.HAS_TRANSFORMERS, reason="transformers not installed")
def test_onnx_equals_transformers_model(clip_dir: Path, tmp_path: Path) -> None:
    """Against transformers' own forward: its hidden states before the last block, and get_text_features."""
    import transformers

    checkpoint = clip_dir.parent / "clip_checkpoint"
    model = transformers.CLIPModel.from_pretrained(checkpoint).eval()
    tokenizer = transformers.AutoTokenizer.from_pretrained(checkpoint)
    encoder = OnnxClipEncoder(clip_dir)
    image = tm.random_image(50, 70, seed=1)
    pixels = torch.from_numpy(clip_pixels(image, encoder.input_size, encoder._mean, encoder._std))
    with torch.no_grad():
        h = model.vision_model(pixels, output_hidden_states=True).hidden_states[-2]  # input of the last block
        last = model.vision_model.encoder.layers[-1]
        v = h + last.self_attn.out_proj(last.self_attn.v_proj(last.layer_norm1(h)))
        v = v + last.mlp(last.layer_norm2(v))
        ref = model.visual_projection(model.vision_model.post_layernorm(v[0, 1:])).T.numpy()
        prompt = "a photo of the red ramen"
        inputs = tokenizer([prompt], return_tensors="pt", padding="max_length", max_length=tm.CONTEXT_LENGTH)
        ref_text = model.get_text_features(**inputs).pooler_output[0].numpy()
    np.testing.assert_array_equal(encoder.tokenizer.encode(prompt), inputs["input_ids"].numpy())
    got = encoder.encode_image(image)
    np.testing.assert_allclose(got.reshape(got.shape[0], -1), _normalised(ref, 0), atol=1e-5)
    np.testing.assert_allclose(encoder.encode_text(prompt), _normalised(ref_text, 0), atol=1e-5)


def test_tokenizer_layout(clip_dir: Path) -> None:
    encoder = OnnxClipEncoder(clip_dir)
    vocab, _ = tm.tiny_vocab()
    ids = encoder.tokenizer.encode("The  RED cat")  # CLIP lower-cases and collapses white space
    words = [vocab[w + "</w>"] for w in ("the", "red", "cat")]
    assert ids.shape == (1, tm.CONTEXT_LENGTH) and ids.dtype == np.int64
    assert list(ids[0, :5]) == [vocab[tm.BOS], *words, vocab[tm.EOS]]
    assert set(ids[0, 5:]) == {encoder.tokenizer.pad_id}
    long = encoder.tokenizer.encode(" ".join(["cat"] * 40))  # truncated, EOS kept last
    assert long[0, -1] == vocab[tm.EOS] and long[0, 0] == vocab[tm.BOS]


@pytest.mark.parametrize("text", ["", "   ", "\n"])
def test_text_without_tokens_is_refused(clip_dir: Path, text: str) -> None:
    with pytest.raises(LangsurfError, match="no tokens"):
        OnnxClipEncoder(clip_dir).encode_text(text)


def _broken_copy(clip_dir: Path, tmp_path: Path) -> Path:
    folder = tmp_path / "clip"
    shutil.copytree(clip_dir, folder)
    return folder


def test_missing_folder_and_files(clip_dir: Path, tmp_path: Path) -> None:
    with pytest.raises(LangsurfError, match="model folder not found.*models export clip"):
        OnnxClipEncoder(tmp_path / "nowhere")
    for name, message in [("vision.onnx", "vision.onnx: missing"), ("tokenizer.json", "tokenizer.json: tokenizer missing"),
                          ("config.json", "config.json: missing")]:
        folder = _broken_copy(clip_dir, tmp_path / name)
        (folder / name).unlink()
        with pytest.raises(LangsurfError, match=message):
            OnnxClipEncoder(folder)


def test_corrupt_files(clip_dir: Path, tmp_path: Path) -> None:
    folder = _broken_copy(clip_dir, tmp_path)
    (folder / "text.onnx").write_bytes(b"\x08\x07 not a protobuf" * 10)
    with pytest.raises(LangsurfError, match="text.onnx: not a readable ONNX model"):
        OnnxClipEncoder(folder)
    shutil.copy(clip_dir / "text.onnx", folder / "text.onnx")
    (folder / "tokenizer.json").write_text("{ truncated")
    with pytest.raises(LangsurfError, match="tokenizer.json: not a readable tokenizer"):
        OnnxClipEncoder(folder)
    (folder / "config.json").write_text("{ truncated")
    with pytest.raises(LangsurfError, match="config.json: not valid JSON"):
        OnnxClipEncoder(folder)


def test_wrong_inputs_outputs(clip_dir: Path, tmp_path: Path) -> None:
    folder = _broken_copy(clip_dir, tmp_path)
    for name in ("vision.onnx", "vision.onnx.data"):  # the text graph where the vision graph belongs
        (folder / name).unlink()
    shutil.copy(clip_dir / "text.onnx", folder / "vision.onnx")
    shutil.copy(clip_dir / "text.onnx.data", folder / "text.onnx.data")
    with pytest.raises(LangsurfError, match=r"vision.onnx: inputs are input_ids \(rank 2\), expected pixel_values \(rank 4\)"):
        OnnxClipEncoder(folder)


def test_config_of_another_kind_or_version(clip_dir: Path, tmp_path: Path) -> None:
    folder = _broken_copy(clip_dir, tmp_path)
    config = json.loads((folder / "config.json").read_text())
    (folder / "config.json").write_text(json.dumps({**config, "kind": "sam"}))
    with pytest.raises(LangsurfError, match="describes a 'sam' model, not 'clip'"):
        OnnxClipEncoder(folder)
    (folder / "config.json").write_text(json.dumps({**config, "format_version": 99}))
    with pytest.raises(LangsurfError, match="format_version 99"):
        OnnxClipEncoder(folder)
    (folder / "config.json").write_text(json.dumps({**config, "grid": [5, 5]}))
    with pytest.raises(LangsurfError, match=r"vision.onnx: dense_features has shape \[1, 24, 4, 4\], config.json implies \[1, 24, 5, 5\]"):
        OnnxClipEncoder(folder)
    del config["embed_dim"]
    (folder / "config.json").write_text(json.dumps(config))
    with pytest.raises(LangsurfError, match="lacks embed_dim"):
        OnnxClipEncoder(folder)


def test_position_embedding_resampling() -> None:
    pos = torch.randn(1 + 16, 8)
    assert resample_position_embedding(pos, (4, 4)) is pos  # the native grid is untouched
    out = resample_position_embedding(pos, (2, 6))
    assert out.shape == (13, 8)
    torch.testing.assert_close(out[0], pos[0])  # the class token's embedding is kept
    constant = torch.ones(17, 8)
    torch.testing.assert_close(resample_position_embedding(constant, (3, 5)), torch.ones(16, 8))


class _HalvesMasks:
    """A MaskGenerator stub: s = left/right halves, m = the left half only, l = the whole image."""

    name = "halves"

    def generate(self, image: np.ndarray) -> dict[str, list[np.ndarray]]:
        h, w = image.shape[:2]
        left = np.zeros((h, w), bool)
        left[:, : w // 2] = True
        return {"s": [left, ~left], "m": [left], "l": [np.ones((h, w), bool)]}


def test_onnx_features_through_hcam_pooling(clip_dir: Path) -> None:
    """The ONNX encoder feeds extract-hcam's eq. 3 pooling: each segment's feature is the normalised mean of
    the dense features, upsampled to the image, over its mask (computed here with OpenCV's resize)."""
    import cv2

    from langsurf.stages.extract_hcam import extract_image

    encoder = OnnxClipEncoder(clip_dir)
    image = tm.random_image(48, 64, seed=7)
    seg, pooled = extract_image(image, encoder, _HalvesMasks())
    dense = encoder.encode_image(image)
    up = np.stack([cv2.resize(c, (64, 48), interpolation=cv2.INTER_LINEAR) for c in dense])  # [D, 48, 64]
    left = _normalised(up[:, :, :32].mean(axis=(1, 2)), 0)
    right = _normalised(up[:, :, 32:].mean(axis=(1, 2)), 0)
    whole = _normalised(up.mean(axis=(1, 2)), 0)
    assert pooled["s"].shape == (2, encoder.dim) and seg["s"].shape == (48, 64)
    np.testing.assert_allclose(pooled["s"][seg["s"][0, 0]], left, atol=1e-5)
    np.testing.assert_allclose(pooled["s"][seg["s"][0, -1]], right, atol=1e-5)
    np.testing.assert_allclose(pooled["m"][0], left, atol=1e-5)
    assert (seg["m"][:, 32:] == -1).all()
    np.testing.assert_allclose(pooled["l"][0], whole, atol=1e-5)
