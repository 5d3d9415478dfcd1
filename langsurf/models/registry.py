"""Backend specs (`--encoder palette|onnx:DIR|transformers:DIR_OR_ID`, `--masks classic|...`) -> instances.

The ONNX and transformers backends are imported only when asked for, so a missing optional package is a
LangsurfError for that choice, never an ImportError at startup.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from langsurf.errors import LangsurfError
from langsurf.models.base import DenseEncoder, MaskGenerator

# (kind, spec, description), printed by `langsurf models`
BACKENDS: list[tuple[str, str, str]] = [
    ("encoder", "palette", "built in, no weights: soft assignment over named colours by chroma (shading-tolerant); answers colour words only"),
    ("encoder", "onnx:DIR", "CLIP via ONNX Runtime: DIR holds vision.onnx, text.onnx and the tokenizer (`langsurf models export clip`)"),
    ("encoder", "transformers:DIR_OR_ID", "CLIP via the optional `transformers` package, from a local folder or a hub id"),
    ("masks", "classic", "built in, no weights: Felzenszwalb regions merged by colour into s/m/l (scikit-image)"),
    ("masks", "onnx:DIR", "SAM via ONNX Runtime: DIR holds the encoder and decoder .onnx files (`langsurf models export sam`)"),
    ("masks", "transformers:DIR_OR_ID", "SAM via the optional `transformers` package, from a local folder or a hub id"),
]


def make_encoder(spec: str) -> DenseEncoder:
    """A DenseEncoder from its spec: "palette", "onnx:DIR" or "transformers:DIR_OR_ID"."""
    kind, arg = _split(spec, "encoder", "palette")
    if kind == "palette":
        from langsurf.models.palette import PaletteEncoder

        return PaletteEncoder()
    if kind == "onnx":
        return _load("langsurf.models.onnx_clip", "OnnxClipEncoder", Path(arg), spec, "onnx")
    return _load("langsurf.models.hf", "HFClipEncoder", arg, spec, "transformers")


def make_mask_generator(spec: str, points_per_side: int | None = None) -> MaskGenerator:
    """A MaskGenerator from its spec: "classic", "onnx:DIR" or "transformers:DIR_OR_ID"; `points_per_side`
    sets a SAM backend's prompt grid (None: its default)."""
    kind, arg = _split(spec, "masks", "classic")
    if kind == "classic":
        if points_per_side is not None:
            raise LangsurfError(f"--points-per-side {points_per_side}: applies to the SAM backends "
                                "(--masks onnx:DIR or transformers:DIR_OR_ID), not to --masks classic")
        from langsurf.models.classic_masks import ClassicMaskGenerator

        return ClassicMaskGenerator()
    package = "onnx" if kind == "onnx" else "transformers"
    options_type = _import("langsurf.models.onnx_sam", "AutoMaskOptions", spec, package)
    options = options_type() if points_per_side is None else options_type(points_per_side=points_per_side)
    if kind == "onnx":
        return _load("langsurf.models.onnx_sam", "OnnxSamMaskGenerator", Path(arg), spec, "onnx", options)
    return _load("langsurf.models.hf", "HFSamMaskGenerator", arg, spec, "transformers", options)


def _split(spec: str, option: str, builtin: str) -> tuple[str, str]:
    kind, sep, arg = spec.partition(":")
    choices = ", ".join(s for k, s, _ in BACKENDS if k == option)
    if kind == builtin and not sep:
        return kind, ""
    if kind in ("onnx", "transformers") and arg:
        return kind, arg
    raise LangsurfError(f"--{option} {spec!r}: unknown backend (choices: {choices}; see `langsurf models`)")


def _import(module: str, name: str, spec: str, package: str) -> Any:
    import importlib

    try:
        return getattr(importlib.import_module(module), name)
    except ImportError as e:
        hint = "pip install 'langsurf[transformers]'" if package == "transformers" else "reinstall langsurf"
        raise LangsurfError(f"{spec!r}: the {package} backend is not available in this install ({e}); {hint}") from e


def _load(module: str, cls: str, arg: object, spec: str, package: str, *options: object) -> Any:
    return _import(module, cls, spec, package)(arg, *options)
