"""What the ONNX Runtime backends share: checked loading of a model folder's config.json and .onnx files.

A model folder is what `langsurf models export` writes; every file is checked on load (present, readable,
the input/output names and ranks the backend feeds), so a wrong file fails with one line naming it, not
with an ONNX Runtime traceback in the middle of a run.
"""

from __future__ import annotations

import json
from pathlib import Path
from collections.abc import Sequence
from typing import Any

import numpy as np
import onnxruntime as ort

from langsurf.errors import LangsurfError

CONFIG_VERSIONS = {"clip": 1, "sam": 2}  # sam 2: the decoder in three graphs (context, prompts, masks)
QUANTIZED_OPS = ("QuantizeLinear", "DequantizeLinear", "DynamicQuantizeLinear", "MatMulInteger", "ConvInteger",
                 "QLinearMatMul", "QLinearConv", "DynamicQuantizeMatMul", "MatMulIntegerToFloat", "QAttention")


def export_hint(kind: str) -> str:
    """The fix for a broken model folder: write it again with the exporter."""
    return f"write the folder with `langsurf models export {kind} --from CHECKPOINT --out DIR`"


def read_config(model_dir: Path, kind: str, keys: tuple[str, ...]) -> dict[str, Any]:
    """model_dir/config.json of an exported `kind` ("clip" or "sam") folder, with `keys` present."""
    path = model_dir / "config.json"
    if not model_dir.is_dir():
        raise LangsurfError(f"{model_dir}: model folder not found; {export_hint(kind)}")
    if not path.is_file():
        raise LangsurfError(f"{path}: missing; {export_hint(kind)}")
    try:
        config = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise LangsurfError(f"{path}: not valid JSON ({e}); {export_hint(kind)}") from e
    if not isinstance(config, dict) or config.get("kind") != kind:
        found = config.get("kind") if isinstance(config, dict) else None
        raise LangsurfError(f"{path}: describes a {found!r} model, not {kind!r}; {export_hint(kind)}")
    if config.get("format_version") != CONFIG_VERSIONS[kind]:
        raise LangsurfError(
            f"{path}: format_version {config.get('format_version')!r}, this langsurf reads {CONFIG_VERSIONS[kind]}; "
            f"{export_hint(kind)}"
        )
    missing = [k for k in keys if k not in config]
    if missing:
        raise LangsurfError(f"{path}: lacks {', '.join(missing)}; {export_hint(kind)}")
    return config


def open_session(
    path: Path,
    inputs: dict[str, int],  # input name -> rank the backend feeds
    outputs: dict[str, int],  # output name -> rank the backend reads
    kind: str,
    arena: bool = False,
) -> ort.InferenceSession:
    """An ONNX Runtime session for `path`, checked to have exactly the named inputs and these outputs.
    ONNX Runtime's CPU memory arena keeps the largest activations of any call for the session's lifetime: off by
    default (SAM ViT-B's encoder: 7.3 GB peak with it, 4.1 GB without, at no measurable cost); `arena` for a
    graph whose calls are sized to a memory budget, where reusing its buffers instead of faulting in fresh
    pages on every call halves the time (SAM's prompt decoder).
    Measured on SAM ViT-B's prompt decoder (CPU seconds, in-process A/B, docs/models.md): ONNX Runtime's
    SkipLayerNormalization kernel over the image tokens takes 3.7x a plain LayerNormalization of their size (the
    decoder 16% slower in all), so that fusion is off; worker threads spinning while they wait for work cost
    another 10%, so they sleep."""
    if not path.is_file():
        raise LangsurfError(f"{path}: missing; {export_hint(kind)}")
    available = ort.get_available_providers()
    providers = [p for p in ("CUDAExecutionProvider", "CPUExecutionProvider") if p in available]
    options = ort.SessionOptions()
    options.enable_cpu_mem_arena = arena
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    try:
        session = ort.InferenceSession(str(path), options, providers=providers,
                                       disabled_optimizers=["SkipLayerNormFusion"])
    except Exception as e:  # ONNX Runtime raises its own pybind exception types (InvalidProtobuf, Fail, ...)
        reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise LangsurfError(f"{path}: not a readable ONNX model ({reason}); {export_hint(kind)}") from e
    _check_io(path, "input", {i.name: len(i.shape) for i in session.get_inputs()}, inputs, exact=True, kind=kind)
    _check_io(path, "output", {o.name: len(o.shape) for o in session.get_outputs()}, outputs, exact=False, kind=kind)
    return session


def _check_io(path: Path, what: str, found: dict[str, int], wanted: dict[str, int], exact: bool, kind: str) -> None:
    def show(d: dict[str, int]) -> str:
        return ", ".join(f"{name} (rank {rank})" for name, rank in d.items())

    wrong = any(found.get(name) != rank for name, rank in wanted.items()) or (exact and set(found) != set(wanted))
    if wrong:
        raise LangsurfError(f"{path}: {what}s are {show(found)}, expected {show(wanted)}; {export_hint(kind)}")


def declared_shape(session: ort.InferenceSession, name: str) -> list[int | str | None]:
    """The shape of input or output `name` as the graph declares it (a string or None for a free axis)."""
    return next(v.shape for v in [*session.get_inputs(), *session.get_outputs()] if v.name == name)


def check_shape(session: ort.InferenceSession, path: Path, name: str, expected: Sequence[int | str | None], kind: str,
                against: str = "config.json") -> None:
    """The declared shape of input or output `name` agrees with `expected` where both are fixed numbers (a graph
    exported for another size than its config.json says, or than the graph `against` that feeds it)."""
    declared = declared_shape(session, name)
    if any(isinstance(d, int) and isinstance(e, int) and d != e for d, e in zip(declared, expected)):
        raise LangsurfError(f"{path}: {name} has shape {list(declared)}, {against} implies {list(expected)}; "
                            f"{export_hint(kind)}")


def check_float(path: Path, kind: str, why: str) -> None:
    """`path` is not a quantised graph (no integer or (de)quantising operators); `why` says what to do instead."""
    import onnx

    if not path.is_file():
        return  # open_session says it is missing
    try:
        ops = {node.op_type for node in onnx.load(str(path), load_external_data=False).graph.node}
    except Exception:  # not a readable model: open_session says so
        return
    found = sorted(ops & set(QUANTIZED_OPS))
    if found:
        raise LangsurfError(f"{path}: a quantised graph ({', '.join(found)}); {why}; {export_hint(kind)}")


def l2_normalize(x: np.ndarray, axis: int = 0) -> np.ndarray:
    """x / |x| along `axis` (float32; an all-zero vector stays zero)."""
    x = x.astype(np.float32, copy=False)
    return x / np.maximum(np.linalg.norm(x, axis=axis, keepdims=True), 1e-12)


def check_image(image: np.ndarray) -> None:
    """The images every backend takes: [H, W, 3] uint8 RGB."""
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise LangsurfError(f"an image must be [H, W, 3] uint8 RGB, got {image.dtype} {list(image.shape)}: convert it to 8-bit RGB")
