"""Masks in the label JSON: COCO-style uncompressed RLE (exact) and the outer polygon LERF-OVS labels use."""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np


def rle_encode(mask: np.ndarray) -> dict[str, Any]:
    """mask [H, W] bool -> {"size": [H, W], "counts": [...]}: run lengths over the column-major (Fortran order)
    pixels, starting with a run of False (possibly 0), as pycocotools' uncompressed RLE."""
    flat = np.asarray(mask, bool).ravel(order="F")
    change = np.flatnonzero(np.diff(flat.astype(np.int8))) + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    counts = np.diff(bounds).tolist()
    if flat.size and flat[0]:
        counts = [0, *counts]
    return {"size": [int(mask.shape[0]), int(mask.shape[1])], "counts": [int(c) for c in counts]}


def rle_decode(rle: dict[str, Any]) -> np.ndarray:
    """The inverse of rle_encode: [H, W] bool."""
    h, w = rle["size"]
    values = np.arange(len(rle["counts"])) % 2 == 1
    flat = np.repeat(values, rle["counts"])
    return flat.reshape((h, w), order="F")


def outer_polygon(mask: np.ndarray) -> list[list[int]]:
    """[[x, y], ...] pixel corners of the largest outer contour of mask [H, W] bool (LERF-OVS "segmentation").

    Approximate (holes and smaller pieces are left out); the RLE is the exact mask.
    """
    contours, _ = cv2.findContours(np.asarray(mask, np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return []
    largest = max(contours, key=cv2.contourArea)
    return largest.reshape(-1, 2).tolist()


def view_labels(name: str, instance: np.ndarray, categories: list[str], instance_category: list[int]) -> dict[str, Any]:
    """The label JSON of one view from its instance map [H, W] (-1 = no object)."""
    h, w = instance.shape
    objects = []
    for k, cat in enumerate(instance_category):
        mask = instance == k
        if not mask.any():
            continue
        ys, xs = np.nonzero(mask)
        objects.append(
            {
                "category": categories[cat],
                "category_id": cat,
                "instance": k,
                "bbox": [int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1],
                "area": int(mask.sum()),
                "segmentation": outer_polygon(mask),
                "rle": rle_encode(mask),
            }
        )
    return {"info": {"name": name, "width": w, "height": h}, "objects": objects}
