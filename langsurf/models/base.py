"""The two interfaces every model backend implements.

Images are numpy arrays [H, W, 3] uint8 RGB. Features live in one joint space shared by images and text,
L2-normalised along the feature axis.
"""

from __future__ import annotations

from typing import Protocol

import cv2
import numpy as np

LEVELS = ("s", "m", "l")  # mask hierarchy, finest to coarsest


def fit_within(image: np.ndarray, max_size: int) -> np.ndarray:
    """image [H, W, C] downscaled (area filter) so that its longest side is at most `max_size` (0: unchanged)."""
    h, w = image.shape[:2]
    if not max_size or max(h, w) <= max_size:
        return image
    f = max_size / max(h, w)
    return cv2.resize(image, (max(1, round(w * f)), max(1, round(h * f))), interpolation=cv2.INTER_AREA)


class DenseEncoder(Protocol):
    """Dense, context-aware image features and text embeddings in one space."""

    name: str  # e.g. "palette", "onnx:/path/to/dir"; recorded in artifacts
    dim: int  # D

    def encode_image(self, image: np.ndarray) -> np.ndarray:
        """image [H, W, 3] uint8 -> features [D, h, w] float32, L2-normalised over D (h, w may be coarser)."""
        ...

    def encode_text(self, text: str) -> np.ndarray:
        """text -> [D] float32, L2-normalised. Raises LangsurfError if the model cannot embed the text."""
        ...


class MaskGenerator(Protocol):
    """Multi-level masks of an image: s finest, l coarsest (whole objects)."""

    name: str

    def generate(self, image: np.ndarray) -> dict[str, list[np.ndarray]]:
        """image [H, W, 3] uint8 -> {"s": [...], "m": [...], "l": [...]}, each a list of bool [H, W] masks."""
        ...
