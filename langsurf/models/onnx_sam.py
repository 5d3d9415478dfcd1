"""SAM through ONNX Runtime: automatic masks on a point grid, s/m/l from the three multimask outputs.

As in LangSplat: every prompt is one foreground point of a regular grid (32 x 32 by default); SAM answers each
with three masks (its multimask outputs, finest to coarsest in SAM's training) and a predicted IoU for each.
Level s takes output 0, m output 1, l output 2. Per level: keep masks with predicted IoU > 0.7 and stability
score >= 0.85 (the fraction of the mask that stays when the logit threshold moves by +-1), then greedy box NMS at
IoU 0.7 ranked by predicted IoU. No crops, no hole filling: the single-image, whole-frame case.
The folder is what `langsurf models export sam` writes (graphs in export.py).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from langsurf.errors import LangsurfError
from langsurf.models.base import LEVELS
from langsurf.models.onnx_session import check_image, check_shape, export_hint, open_session, read_config

# embed(pixel_values [1, 3, S, S]) -> image embeddings [1, C, e, e], in whatever array type decode takes
Embed = Callable[[np.ndarray], Any]
# decode(image embeddings, point_coords [B, 2]) -> (mask logits [B, 3, m, m], iou_predictions [B, 3])
Decode = Callable[[Any, np.ndarray], tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class AutoMaskOptions:
    """Automatic mask generation; the defaults are LangSplat's."""

    points_per_side: int = 32  # the prompt grid is points_per_side^2 points over the image
    points_per_batch: int = 64  # prompts per decoder call (memory vs. call overhead)
    pred_iou_thresh: float = 0.7  # keep a mask whose predicted IoU is above this
    stability_score_thresh: float = 0.85  # ... and whose stability score is at least this
    stability_score_offset: float = 1.0  # logit offset of the stability score
    box_nms_thresh: float = 0.7  # drop a mask whose box overlaps a better one's above this IoU
    mask_threshold: float = 0.0  # logit above which a pixel is in the mask


def sam_pixels(
    image: np.ndarray,  # [H, W, 3] uint8 RGB
    size: int,  # S
    mean: tuple[float, ...],
    std: tuple[float, ...],
) -> tuple[np.ndarray, tuple[int, int]]:
    """SAM's input: the longest side resized to S, normalised, zero-padded to S x S at the bottom/right.
    Returns pixel_values [1, 3, S, S] float32 and the resized (h, w) inside it."""
    check_image(image)
    height, width = image.shape[:2]
    scale = size / max(height, width)
    rh, rw = int(height * scale + 0.5), int(width * scale + 0.5)
    resized = cv2.resize(image, (rw, rh), interpolation=cv2.INTER_LINEAR)
    padded = np.zeros((size, size, 3), np.float32)
    padded[:rh, :rw] = (resized.astype(np.float32) / 255.0 - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)
    return np.ascontiguousarray(padded.transpose(2, 0, 1)[None]), (rh, rw)


def point_grid(points_per_side: int) -> np.ndarray:
    """[n*n, 2] (x, y) cell centres of an n x n grid over the unit square."""
    offset = 1.0 / (2 * points_per_side)
    c = np.linspace(offset, 1 - offset, points_per_side)
    xs, ys = np.meshgrid(c, c)
    return np.stack([xs.ravel(), ys.ravel()], axis=1)


def upsample_logits(
    low: np.ndarray,  # [K, m, m] mask logits over the padded S x S input
    size: int,  # S
    resized: tuple[int, int],  # (h, w) of the image inside the padded input
    out: tuple[int, int],  # (H, W) of the original image
) -> np.ndarray:
    """Low-resolution logits -> [K, H, W] float32, as SAM does: bilinear to S x S, crop the padding, bilinear
    to H x W. Mask by mask: OpenCV's single-channel resize is several times faster than its many-channel one."""
    result = np.empty((low.shape[0], *out), np.float32)
    for i, logits in enumerate(low.astype(np.float32, copy=False)):
        full = cv2.resize(logits, (size, size), interpolation=cv2.INTER_LINEAR)
        result[i] = cv2.resize(full[: resized[0], : resized[1]], (out[1], out[0]), interpolation=cv2.INTER_LINEAR)
    return result


def stability_score(logits: np.ndarray, threshold: float, offset: float) -> np.ndarray:
    """[K, H, W] logits -> [K]: |logits > t + offset| / |logits > t - offset| (SAM's stability score)."""
    inner = (logits > threshold + offset).sum(axis=(1, 2))
    outer = (logits > threshold - offset).sum(axis=(1, 2))
    return inner / np.maximum(outer, 1)


def mask_boxes(masks: np.ndarray) -> np.ndarray:
    """[K, H, W] bool (non-empty) -> [K, 4] float boxes (x0, y0, x1, y1), x1/y1 the last pixel inside."""
    rows, cols = masks.any(axis=2), masks.any(axis=1)
    y0, y1 = rows.argmax(axis=1), rows.shape[1] - 1 - rows[:, ::-1].argmax(axis=1)
    x0, x1 = cols.argmax(axis=1), cols.shape[1] - 1 - cols[:, ::-1].argmax(axis=1)
    return np.stack([x0, y0, x1, y1], axis=1).astype(np.float64)


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[K, 4] x [L, 4] boxes (x0, y0, x1, y1) -> [K, L] IoU (areas as (x1-x0)(y1-y0), as torchvision)."""
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    wh = np.clip(np.minimum(a[:, None, 2:], b[None, :, 2:]) - np.maximum(a[:, None, :2], b[None, :, :2]), 0, None)
    inter = wh[..., 0] * wh[..., 1]
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1), 0.0)


def box_nms(boxes: np.ndarray, scores: np.ndarray, threshold: float) -> np.ndarray:
    """Greedy NMS: indices of the kept boxes, best score first; a box is dropped if its IoU with a kept,
    better-scoring box exceeds `threshold`."""
    order = np.argsort(-scores, kind="stable")
    keep = []
    while order.size:
        best, order = order[0], order[1:]
        keep.append(best)
        order = order[box_iou(boxes[best : best + 1], boxes[order])[0] <= threshold]
    return np.asarray(keep, dtype=np.int64)


def automatic_masks(
    image: np.ndarray,  # [H, W, 3] uint8 RGB
    embed: Embed,
    decode: Decode,
    input_size: int,  # S
    mean: tuple[float, ...],
    std: tuple[float, ...],
    options: AutoMaskOptions,
) -> dict[str, list[np.ndarray]]:
    """SAM automatic masks of one image: {"s", "m", "l": lists of bool [H, W] masks, best predicted IoU first}."""
    height, width = image.shape[:2]
    pixels, resized = sam_pixels(image, input_size, mean, std)
    embeddings = embed(pixels)
    scale = input_size / max(height, width)
    points = (point_grid(options.points_per_side) * [width, height] * scale).astype(np.float32)
    found: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {level: [] for level in LEVELS}  # (masks, scores)
    for start in range(0, len(points), options.points_per_batch):
        logits, iou = decode(embeddings, points[start : start + options.points_per_batch])
        for k, level in enumerate(LEVELS):
            confident = iou[:, k] > options.pred_iou_thresh
            if not confident.any():
                continue
            up = upsample_logits(logits[confident, k], input_size, resized, (height, width))
            stable = stability_score(up, options.mask_threshold, options.stability_score_offset)
            keep = stable >= options.stability_score_thresh
            masks = up[keep] > options.mask_threshold
            nonempty = masks.any(axis=(1, 2))
            found[level].append((masks[nonempty], iou[confident, k][keep][nonempty]))
    result: dict[str, list[np.ndarray]] = {}
    for level in LEVELS:
        masks = np.concatenate([np.zeros((0, height, width), bool)] + [m for m, _ in found[level]])
        scores = np.concatenate([np.zeros(0, np.float32)] + [s for _, s in found[level]])
        result[level] = [masks[i] for i in box_nms(mask_boxes(masks), scores, options.box_nms_thresh)]
    return result


class OnnxSamMaskGenerator:
    """MaskGenerator over encoder.onnx + decoder.onnx + config.json in `model_dir`."""

    def __init__(self, model_dir: Path, options: AutoMaskOptions = AutoMaskOptions()) -> None:
        model_dir = Path(model_dir)
        config = read_config(model_dir, "sam", ("image_size", "image_mean", "image_std"))
        self.name = f"onnx:{model_dir}"
        self.auto_options = options
        self.source = str(config.get("source", ""))
        self.input_size = int(config["image_size"])
        self._mean, self._std = tuple(config["image_mean"]), tuple(config["image_std"])
        self._encoder = open_session(model_dir / "encoder.onnx", {"pixel_values": 4}, {"image_embeddings": 4}, "sam")
        self._decoder = open_session(
            model_dir / "decoder.onnx", {"image_embeddings": 4, "point_coords": 2},
            {"masks": 4, "iou_predictions": 2}, "sam",
        )
        check_shape(self._encoder, model_dir / "encoder.onnx", "pixel_values", (1, 3, self.input_size, self.input_size), "sam")
        levels = next(o.shape[1] for o in self._decoder.get_outputs() if o.name == "masks")
        if isinstance(levels, int) and levels != len(LEVELS):
            raise LangsurfError(f"{model_dir / 'decoder.onnx'}: gives {levels} masks per point, expected "
                                f"SAM's {len(LEVELS)} multimask outputs; {export_hint('sam')}")

    def options(self) -> dict[str, Any]:
        """What extract-hcam records about this backend."""
        return {"source": self.source, "input_size": self.input_size, **dataclasses.asdict(self.auto_options)}

    def _embed(self, pixels: np.ndarray) -> np.ndarray:
        return self._encoder.run(["image_embeddings"], {"pixel_values": pixels})[0]

    def _decode(self, embeddings: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        masks, iou = self._decoder.run(["masks", "iou_predictions"],
                                       {"image_embeddings": embeddings, "point_coords": points})
        return masks, iou

    def generate(self, image: np.ndarray) -> dict[str, list[np.ndarray]]:
        """image [H, W, 3] uint8 -> {"s", "m", "l": lists of bool [H, W] masks}."""
        return automatic_masks(image, self._embed, self._decode, self.input_size, self._mean, self._std, self.auto_options)
