"""SAM through ONNX Runtime: automatic masks on a point grid, s/m/l from the three multimask outputs.

As in LangSplat: every prompt is one foreground point of a regular grid (32 x 32 by default); SAM answers each
with three masks (its multimask outputs, finest to coarsest in SAM's training) and a predicted IoU for each.
Level s takes output 0, m output 1, l output 2. Per level: keep masks with predicted IoU > 0.7 and stability
score >= 0.85 (the fraction of the mask that stays when the logit threshold moves by +-1), then greedy box NMS at
IoU 0.7 ranked by predicted IoU. No crops, no hole filling: the single-image, whole-frame case.

The decoder runs in three stages (see `Decoder`): what does not depend on the prompt once per image, the
prompts in batches sized to a memory budget, and the mask upscaling only for the prompts with a predicted IoU
that passes; the masks are those of SAM's one-call decoder (`PerPromptDecoder`, the reference).
The folder is what `langsurf models export sam` writes (graphs in export.py).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

from langsurf.errors import LangsurfError
from langsurf.models.base import LEVELS
from langsurf.models.onnx_session import (
    check_float, check_image, check_shape, declared_shape, export_hint, open_session, read_config,
)

# embed(pixel_values [1, 3, S, S]) -> image embeddings [1, C, e, e], in whatever array type the decoder takes
Embed = Callable[[np.ndarray], Any]


class Decoder(Protocol):
    """SAM's mask decoder in three stages, so that nothing is computed per prompt that does not depend on it
    and the costly mask upscaling runs only for prompts that can pass the filters."""

    bytes_per_prompt: int  # working memory of one prompt in a call (sets the batch; 0: no limit)

    def context(self, embeddings: Any) -> Any:
        """image embeddings -> the prompt-independent state, once per image"""
        ...

    def prompts(self, context: Any, points: np.ndarray) -> tuple[np.ndarray, Any]:
        """point_coords [B, 2] -> (iou_predictions [B, 3], per-prompt state for `masks`)"""
        ...

    def masks(self, state: Any, rows: np.ndarray) -> np.ndarray:
        """the state of the prompts `rows` [K] -> mask logits [K, 3, m, m]"""
        ...


class PerPromptDecoder:
    """A Decoder over a one-call decode(image embeddings, point_coords [B, 2]) -> (mask logits [B, 3, m, m],
    iou_predictions [B, 3]) that upscales every prompt's masks: SAM as transformers runs it, the reference
    that the staged decoders are compared against."""

    bytes_per_prompt = 0

    def __init__(self, decode: Callable[[Any, np.ndarray], tuple[np.ndarray, np.ndarray]]) -> None:
        self._decode = decode

    def context(self, embeddings: Any) -> Any:
        return embeddings

    def prompts(self, context: Any, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        logits, iou = self._decode(context, points)
        return iou, logits

    def masks(self, state: np.ndarray, rows: np.ndarray) -> np.ndarray:
        return state[rows]


@dataclass(frozen=True)
class AutoMaskOptions:
    """Automatic mask generation; the defaults are LangSplat's."""

    points_per_side: int = 32  # the prompt grid is points_per_side^2 points over the image
    points_per_batch: int = 64  # at most this many prompts per decoder call (memory vs. call overhead) ...
    decoder_memory_mb: int = 512  # ... and at most what fits in this much decoder working memory
    pred_iou_thresh: float = 0.7  # keep a mask whose predicted IoU is above this
    stability_score_thresh: float = 0.85  # ... and whose stability score is at least this
    stability_score_offset: float = 1.0  # logit offset of the stability score
    box_nms_thresh: float = 0.7  # drop a mask whose box overlaps a better one's above this IoU
    mask_threshold: float = 0.0  # logit above which a pixel is in the mask

    def __post_init__(self) -> None:
        for name in ("points_per_side", "points_per_batch", "decoder_memory_mb"):
            if getattr(self, name) < 1:
                flag = name.replace("_", "-")
                raise LangsurfError(f"--{flag} {getattr(self, name)}: must be at least 1 (LangSplat's grid: --points-per-side 32)")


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


def prompt_bytes(state_size: int) -> int:
    """Decoder working memory of one prompt whose image states have `state_size` floats: about six float32
    arrays of that size live at once in the transformer and the upscaling (SAM ViT-B: 4096 x 256 -> 24 MB)."""
    return 6 * 4 * state_size


def prompt_batch(options: AutoMaskOptions, bytes_per_prompt: int) -> int:
    """Prompts per decoder call: points_per_batch, fewer if that many would not fit in decoder_memory_mb."""
    if not bytes_per_prompt:
        return options.points_per_batch
    return max(1, min(options.points_per_batch, options.decoder_memory_mb * 2**20 // bytes_per_prompt))


def automatic_masks(
    image: np.ndarray,  # [H, W, 3] uint8 RGB
    embed: Embed,
    decoder: Decoder,
    input_size: int,  # S
    mean: tuple[float, ...],
    std: tuple[float, ...],
    options: AutoMaskOptions,
) -> dict[str, list[np.ndarray]]:
    """SAM automatic masks of one image: {"s", "m", "l": lists of bool [H, W] masks, best predicted IoU first}.
    Masks wait for NMS bit-packed (1/8 of a bool array), so thousands of them fit at 640 x 480."""
    height, width = image.shape[:2]
    pixels, resized = sam_pixels(image, input_size, mean, std)
    context = decoder.context(embed(pixels))
    scale = input_size / max(height, width)
    points = (point_grid(options.points_per_side) * [width, height] * scale).astype(np.float32)
    batch = prompt_batch(options, decoder.bytes_per_prompt)
    found: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {level: [] for level in LEVELS}
    for start in range(0, len(points), batch):
        iou, state = decoder.prompts(context, points[start : start + batch])
        confident = iou > options.pred_iou_thresh  # [B, 3]
        rows = np.flatnonzero(confident.any(axis=1))
        if not rows.size:
            continue
        logits = decoder.masks(state, rows)  # [K, 3, m, m]
        for k, level in enumerate(LEVELS):
            chosen = confident[rows, k]
            if not chosen.any():
                continue
            up = upsample_logits(logits[chosen, k], input_size, resized, (height, width))
            stable = stability_score(up, options.mask_threshold, options.stability_score_offset)
            keep = stable >= options.stability_score_thresh
            masks = up[keep] > options.mask_threshold
            nonempty = masks.any(axis=(1, 2))
            masks, scores = masks[nonempty], iou[rows[chosen], k][keep][nonempty]
            found[level].append((np.packbits(masks.reshape(len(masks), -1), axis=1), mask_boxes(masks), scores))
    result: dict[str, list[np.ndarray]] = {}
    for level in LEVELS:
        packed = [p for p, _, _ in found[level]]
        boxes = np.concatenate([np.zeros((0, 4))] + [b for _, b, _ in found[level]])
        scores = np.concatenate([np.zeros(0, np.float32)] + [s for _, _, s in found[level]])
        packed_rows = [row for p in packed for row in p]
        result[level] = [np.unpackbits(packed_rows[i], count=height * width).reshape(height, width).astype(bool)
                         for i in box_nms(boxes, scores, options.box_nms_thresh)]
    return result


DECODER_GRAPHS = ("decoder_context.onnx", "decoder_prompts.onnx", "decoder_masks.onnx")


class OnnxSamMaskGenerator:
    """MaskGenerator over encoder.onnx, the three decoder graphs and config.json in `model_dir`; it is its own
    staged Decoder (see export.py for what each graph computes)."""

    def __init__(self, model_dir: Path, options: AutoMaskOptions = AutoMaskOptions()) -> None:
        model_dir = Path(model_dir)
        config = read_config(model_dir, "sam", ("image_size", "image_mean", "image_std"))
        self.name = f"onnx:{model_dir}"
        self.auto_options = options
        self.source = str(config.get("source", ""))
        self.quantized = bool(config.get("encoder_quantized", False))
        self.input_size = int(config["image_size"])
        self._mean, self._std = tuple(config["image_mean"]), tuple(config["image_std"])
        context_path, prompts_path, masks_path = (model_dir / name for name in DECODER_GRAPHS)
        for path in (context_path, prompts_path, masks_path):
            check_float(path, "sam", "only the encoder may be quantised (`--quantize` does that): an int8 decoder "
                                     "agreed on only 69% of mask signs")
        self._encoder = open_session(model_dir / "encoder.onnx", {"pixel_values": 4}, {"image_embeddings": 4}, "sam")
        self._context = open_session(context_path, {"image_embeddings": 4}, {"image_context": 2}, "sam")
        self._prompts = open_session(prompts_path, {"image_context": 2, "point_coords": 2},
                                     {"iou_predictions": 2, "mask_weights": 3, "image_states": 3}, "sam", arena=True)
        self._masks = open_session(masks_path, {"image_states": 3, "mask_weights": 3}, {"masks": 4}, "sam", arena=True)
        check_shape(self._encoder, model_dir / "encoder.onnx", "pixel_values", (1, 3, self.input_size, self.input_size), "sam")
        for (a, path_a), (b, path_b), name in [
            ((self._encoder, model_dir / "encoder.onnx"), (self._context, context_path), "image_embeddings"),
            ((self._context, context_path), (self._prompts, prompts_path), "image_context"),
            ((self._prompts, prompts_path), (self._masks, masks_path), "image_states"),
            ((self._prompts, prompts_path), (self._masks, masks_path), "mask_weights"),
        ]:
            check_shape(b, path_b, name, declared_shape(a, name), "sam", against=path_a.name)
        for session, path, name in [(self._prompts, prompts_path, "iou_predictions"), (self._masks, masks_path, "masks")]:
            levels = declared_shape(session, name)[1]
            if isinstance(levels, int) and levels != len(LEVELS):
                raise LangsurfError(f"{path}: {name} has {levels} masks per point, expected SAM's {len(LEVELS)} "
                                    f"multimask outputs; {export_hint('sam')}")
        states = declared_shape(self._prompts, "image_states")
        self.bytes_per_prompt = prompt_bytes(int(np.prod([d if isinstance(d, int) else 1 for d in states[1:]])))

    def options(self) -> dict[str, Any]:
        """What extract-hcam records about this backend."""
        return {"source": self.source, "input_size": self.input_size, "encoder_quantized": self.quantized,
                **dataclasses.asdict(self.auto_options)}

    def _embed(self, pixels: np.ndarray) -> np.ndarray:
        return self._encoder.run(["image_embeddings"], {"pixel_values": pixels})[0]

    def context(self, embeddings: np.ndarray) -> np.ndarray:
        return self._context.run(["image_context"], {"image_embeddings": embeddings})[0]

    def prompts(self, context: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
        iou, weights, states = self._prompts.run(["iou_predictions", "mask_weights", "image_states"],
                                                 {"image_context": context, "point_coords": points})
        return iou, (weights, states)

    def masks(self, state: tuple[np.ndarray, np.ndarray], rows: np.ndarray) -> np.ndarray:
        weights, states = state
        return self._masks.run(["masks"], {"image_states": states[rows], "mask_weights": weights[rows]})[0]

    def generate(self, image: np.ndarray) -> dict[str, list[np.ndarray]]:
        """image [H, W, 3] uint8 -> {"s", "m", "l": lists of bool [H, W] masks}."""
        return automatic_masks(image, self._embed, self, self.input_size, self._mean, self._std, self.auto_options)
