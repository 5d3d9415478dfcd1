"""Training checkpoint: everything a resumed run needs to continue exactly where the saved one stopped.

A `torch.save` dict of tensors and plain types only (written atomically, read with `weights_only=True`, so a
crafted file cannot run code when loaded) with
    format="langsurf.checkpoint", format_version, stage, iteration (iterations done),
    params {name: tensor}, sh_degree, optimizer (state_dict), densify (strategy state),
    rng {torch, numpy (MT19937 keys as a tensor, position, has_gauss, cached_gaussian), python}, config (the run's options, a dict), key (digest of inputs + options).
`read` and `summary` (for `langsurf info`) both load through `_load`, so neither can run code.
"""

from __future__ import annotations

import io
import os
import pickle
import random
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from langsurf.errors import LangsurfError
from langsurf.formats.common import atomic_path

KIND = "langsurf.checkpoint"
FORMAT_VERSION = 1


@dataclass
class Checkpoint:
    stage: int
    iteration: int
    params: dict[str, torch.Tensor]
    sh_degree: int
    optimizer: dict[str, Any]
    densify: dict[str, Any]
    rng: dict[str, Any]
    config: dict[str, Any]
    key: str


def rng_state() -> dict[str, Any]:
    _, keys, pos, has_gauss, cached = np.random.get_state()  # a numpy array would need a pickle
    return {"torch": torch.get_rng_state(), "numpy": [torch.from_numpy(keys.astype(np.int64)), pos, has_gauss, cached], "python": random.getstate()}


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state(("MT19937", keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    random.setstate(state["python"])


def write(path: str | os.PathLike, ckpt: Checkpoint) -> None:
    payload = {"format": KIND, "format_version": FORMAT_VERSION, **ckpt.__dict__}
    buffer = io.BytesIO()
    torch.save(payload, buffer)  # in memory: torch's own file writer turns a full disk into an opaque RuntimeError
    with atomic_path(path) as tmp:
        tmp.write_bytes(buffer.getbuffer())


def read(path: str | os.PathLike) -> Checkpoint:
    path = Path(path)
    if not path.is_file():
        raise LangsurfError(f"{path}: checkpoint not found; train without --resume to start afresh")
    payload = _load(path)
    if payload.get("format_version") != FORMAT_VERSION:
        raise LangsurfError(f"{path}: checkpoint version {payload.get('format_version')} is not supported; train with --force to start afresh")
    fields = {k: payload[k] for k in Checkpoint.__dataclass_fields__ if k in payload}
    missing = set(Checkpoint.__dataclass_fields__) - set(fields)
    if missing:
        raise LangsurfError(f"{path}: corrupt checkpoint (no {', '.join(sorted(missing))}); train with --force to start afresh")
    return Checkpoint(**fields)


def _load(path: Path) -> dict[str, Any]:
    """The checkpoint's dict, unpickled with only tensors and plain types allowed."""
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except (RuntimeError, EOFError, pickle.UnpicklingError, OSError, ValueError) as e:
        raise LangsurfError(f"{path}: unreadable checkpoint ({e.__class__.__name__}); train with --force to start afresh") from e
    if not isinstance(payload, dict) or payload.get("format") != KIND:
        raise LangsurfError(f"{path}: not a langsurf training checkpoint")
    return payload


def summary(path: str | os.PathLike) -> dict[str, Any]:
    """What `langsurf info` shows of a checkpoint: format, stage, iterations done, SH degree, parameter shapes, key."""
    path = Path(path)
    if not path.is_file():
        raise LangsurfError(f"{path}: file not found")
    payload = _load(path)
    params = payload.get("params", {})
    return {
        "format": KIND, "format_version": payload.get("format_version"), "stage": payload.get("stage"),
        "iteration": payload.get("iteration"), "sh_degree": payload.get("sh_degree"), "key": payload.get("key"),
        "gaussians": len(next(iter(params.values()))) if params else 0,
        "arrays": {f"params/{k}": f"{str(v.dtype).removeprefix('torch.')} {list(v.shape)}" for k, v in params.items()},
        "options": payload.get("config", {}),
    }
