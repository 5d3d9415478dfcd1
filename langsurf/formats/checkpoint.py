"""Training checkpoint: everything a resumed run needs to continue exactly where the saved one stopped.

A `torch.save` dict (written atomically) with
    format="langsurf.checkpoint", format_version, stage, iteration (iterations done),
    params {name: tensor}, sh_degree, optimizer (state_dict), densify (strategy state),
    rng {torch, numpy, python}, config (the run's options, a dict), key (digest of inputs + options).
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
    try:
        # Our own file with numpy/python RNG states inside, hence weights_only=False.
        payload = torch.load(path, map_location="cpu", weights_only=False)
    except (RuntimeError, EOFError, pickle.UnpicklingError, OSError) as e:
        raise LangsurfError(f"{path}: unreadable checkpoint ({e.__class__.__name__}); delete it and train without --resume") from e
    if not isinstance(payload, dict) or payload.get("format") != KIND:
        raise LangsurfError(f"{path}: not a langsurf training checkpoint")
    if payload.get("format_version") != FORMAT_VERSION:
        raise LangsurfError(f"{path}: checkpoint version {payload.get('format_version')} is not supported; train without --resume")
    fields = {k: payload[k] for k in Checkpoint.__dataclass_fields__ if k in payload}
    missing = set(Checkpoint.__dataclass_fields__) - set(fields)
    if missing:
        raise LangsurfError(f"{path}: corrupt checkpoint (no {', '.join(sorted(missing))}); train without --resume")
    return Checkpoint(**fields)
