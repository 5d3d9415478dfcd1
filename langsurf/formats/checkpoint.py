"""Training checkpoint: everything a resumed run needs to continue exactly where the saved one stopped.

A `torch.save` dict (written atomically) with
    format="langsurf.checkpoint", format_version, stage, iteration (iterations done),
    params {name: tensor}, sh_degree, optimizer (state_dict), densify (strategy state),
    rng {torch, numpy, python}, config (the run's options, a dict), key (digest of inputs + options).
It is loaded with `torch.load(weights_only=True)` and only the numpy types of the RNG state allowed, so
loading a checkpoint (also by `langsurf info`) cannot run code.
"""

from __future__ import annotations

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
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


def write(path: str | os.PathLike, ckpt: Checkpoint) -> None:
    payload = {"format": KIND, "format_version": FORMAT_VERSION, **ckpt.__dict__}
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def read(path: str | os.PathLike) -> Checkpoint:
    path = Path(path)
    if not path.is_file():
        raise LangsurfError(f"{path}: checkpoint not found; train without --resume to start afresh")
    payload = _load(path)
    if payload.get("format_version") != FORMAT_VERSION:
        raise LangsurfError(f"{path}: checkpoint version {payload.get('format_version')} is not supported; train without --resume")
    fields = {k: payload[k] for k in Checkpoint.__dataclass_fields__ if k in payload}
    missing = set(Checkpoint.__dataclass_fields__) - set(fields)
    if missing:
        raise LangsurfError(f"{path}: corrupt checkpoint (no {', '.join(sorted(missing))}); train without --resume")
    return Checkpoint(**fields)


def _load(path: Path) -> dict[str, Any]:
    """The checkpoint's dict, unpickled with only tensors, plain types and numpy's RNG-state types allowed."""
    allowed = [np._core.multiarray._reconstruct, np.ndarray, np.dtype, type(np.dtype(np.uint32)), type(np.dtype(np.float64))]
    try:
        with torch.serialization.safe_globals(allowed):
            payload = torch.load(path, map_location="cpu", weights_only=True)
    except (RuntimeError, EOFError, pickle.UnpicklingError, OSError) as e:
        raise LangsurfError(f"{path}: unreadable checkpoint ({e.__class__.__name__}); delete it and train without --resume") from e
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
