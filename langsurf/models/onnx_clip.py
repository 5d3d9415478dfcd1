"""CLIP through ONNX Runtime: MaskCLIP dense patch features and text embeddings from an exported folder.

The folder is what `langsurf models export clip` writes (graphs and config described in export.py). An image
of any size is resized (aspect ratio not kept) to the folder's input size, e.g. 224 x 224 -> a 14 x 14 grid for
ViT-B/16; the stage that pools the features upsamples the grid back to the image. A finer grid is chosen at
export time (`--input-size`), not here, because the position embeddings are resampled into the graph.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from langsurf.models.onnx_session import check_image, check_shape, l2_normalize, open_session, read_config
from langsurf.models.tokenizer import ClipTokenizer

CLIP_KEYS = ("image_size", "grid", "image_mean", "image_std", "embed_dim", "context_length",
             "bos_token_id", "eos_token_id", "pad_token_id")


def clip_pixels(
    image: np.ndarray,  # [H, W, 3] uint8 RGB
    size: tuple[int, int],  # model input H, W
    mean: tuple[float, ...],
    std: tuple[float, ...],
) -> np.ndarray:
    """The vision tower's input: pixel_values [1, 3, size_h, size_w] float32, (rgb/255 - mean) / std."""
    check_image(image)
    h, w = size
    shrink = h * w < image.shape[0] * image.shape[1]
    resized = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    x = (resized.astype(np.float32) / 255.0 - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None])


class OnnxClipEncoder:
    """DenseEncoder over vision.onnx + text.onnx + tokenizer.json + config.json in `model_dir`."""

    def __init__(self, model_dir: Path) -> None:
        model_dir = Path(model_dir)
        config = read_config(model_dir, "clip", CLIP_KEYS)
        self.name = f"onnx:{model_dir}"
        self.dim = int(config["embed_dim"])
        self.input_size = (int(config["image_size"][0]), int(config["image_size"][1]))
        self.grid = (int(config["grid"][0]), int(config["grid"][1]))
        self._mean, self._std = tuple(config["image_mean"]), tuple(config["image_std"])
        self.source = str(config.get("source", ""))
        self._vision = open_session(model_dir / "vision.onnx", {"pixel_values": 4}, {"dense_features": 4}, "clip")
        self._text = open_session(model_dir / "text.onnx", {"input_ids": 2}, {"text_embeds": 2}, "clip")
        context = int(config["context_length"])
        check_shape(self._vision, model_dir / "vision.onnx", "pixel_values", (1, 3, *self.input_size), "clip")
        check_shape(self._vision, model_dir / "vision.onnx", "dense_features", (1, self.dim, *self.grid), "clip")
        check_shape(self._text, model_dir / "text.onnx", "input_ids", (1, context), "clip")
        check_shape(self._text, model_dir / "text.onnx", "text_embeds", (1, self.dim), "clip")
        self.tokenizer = ClipTokenizer.from_file(
            model_dir / "tokenizer.json", int(config["bos_token_id"]), int(config["eos_token_id"]),
            int(config["pad_token_id"]), context,
        )

    def options(self) -> dict[str, object]:
        """What extract-hcam records about this backend."""
        return {"source": self.source, "input_size": list(self.input_size), "grid": list(self.grid)}

    def encode_image(self, image: np.ndarray) -> np.ndarray:
        """image [H, W, 3] uint8 -> [D, h, w] float32 (the folder's grid), L2-normalised over D."""
        pixels = clip_pixels(image, self.input_size, self._mean, self._std)
        features = self._vision.run(["dense_features"], {"pixel_values": pixels})[0][0]
        return l2_normalize(features, axis=0)

    def encode_text(self, text: str) -> np.ndarray:
        """text -> [D] float32, L2-normalised; LangsurfError for text without tokens (e.g. empty)."""
        ids = self.tokenizer.encode(text)
        return l2_normalize(self._text.run(["text_embeds"], {"input_ids": ids})[0][0])
