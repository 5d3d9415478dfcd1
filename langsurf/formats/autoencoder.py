"""`autoencoder.h5`: the scene's language autoencoder, loadable with no other argument.

HDF5 layout (FORMAT_VERSION 1)
    attrs   format="langsurf.autoencoder", format_version, dim (D, the encoder's feature dimension),
            encoder_dims "256,128,64,32,3", decoder_dims "16,32,64,128,256,256", encoder (backend name of the
            features it was fitted on), heldout_cosine, tool_version, created, inputs (JSON: digest of the
            fitted features), options (JSON: training options)
    state/<parameter name>   every tensor of the torch state_dict (weights, biases, BatchNorm statistics)
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any

import h5py
import numpy as np
import torch

from langsurf.errors import LangsurfError
from langsurf.formats.common import atomic_path, open_h5, provenance, read_json_attr, write_attrs
from langsurf.models.autoencoder import LangAutoencoder

KIND = "langsurf.autoencoder"
FORMAT_VERSION = 1
FILENAME = "autoencoder.h5"  # its default name in a scene folder


@dataclass
class Autoencoder:
    model: LangAutoencoder
    encoder: str  # backend name of the features it encodes, e.g. "palette"
    heldout_cosine: float = float("nan")
    inputs: dict[str, str] = field(default_factory=dict)
    options: dict[str, Any] = field(default_factory=dict)


def write(path: str | os.PathLike, ae: Autoencoder) -> None:
    """Write atomically to `path`."""
    model = ae.model
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        write_attrs(f, {
            "format": KIND, "format_version": FORMAT_VERSION, "dim": model.dim,
            "encoder_dims": ",".join(map(str, model.encoder_dims)), "decoder_dims": ",".join(map(str, model.decoder_dims)),
            "encoder": ae.encoder, "heldout_cosine": float(ae.heldout_cosine),
        })
        write_attrs(f, provenance(ae.inputs, ae.options))
        state = f.create_group("state")
        for key, value in model.state_dict().items():
            state[key] = value.detach().cpu().numpy()


def read(path: str | os.PathLike) -> Autoencoder:
    """Read an autoencoder.h5 into an eval-mode model; a bad file is a LangsurfError naming it."""
    with open_h5(path, KIND, (FORMAT_VERSION,)) as f:
        model = LangAutoencoder(
            int(f.attrs["dim"]),
            tuple(int(v) for v in str(f.attrs["encoder_dims"]).split(",")),
            tuple(int(v) for v in str(f.attrs["decoder_dims"]).split(",")),
        )
        state = {key: torch.from_numpy(np.asarray(f["state"][key][()])) for key in f["state"]}
        try:
            model.load_state_dict(state)
        except RuntimeError as e:
            raise LangsurfError(f"{path}: weights do not match the recorded dimensions; rerun `langsurf fit-autoencoder`") from e
        ae = Autoencoder(
            model=model.eval(),
            encoder=str(f.attrs["encoder"]),
            heldout_cosine=float(f.attrs["heldout_cosine"]),
            inputs=read_json_attr(f, "inputs"),
            options=read_json_attr(f, "options"),
        )
    return ae
