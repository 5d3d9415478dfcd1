"""The two interfaces every model backend implements.

Images are numpy arrays [H, W, 3] uint8 RGB. Features live in one joint space shared by images and text,
L2-normalised along the feature axis.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

LEVELS = ("s", "m", "l")  # mask hierarchy, finest to coarsest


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
