"""A hand-made language field: a scene folder with stage3.ply (lang_*, ins_*) and the autoencoder.h5 of its latents.

Objects (centre, Gaussians, colour word, instance feature): two red boxes of one colour (A at x = -1, 150
Gaussians; B at x = +1, 100), a blue box at y = +1 (120), on a grey floor at z = 0 (400). Every Gaussian of an
object carries the autoencoder's latent of its colour word at every level, plus small noise.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from langsurf.formats import autoencoder as ae_format
from langsurf.formats import gaussians as ply_format
from langsurf.models import autoencoder as ae
from langsurf.models.palette import VOCABULARY, PaletteEncoder
from langsurf.splat.sh import rgb_to_sh

OBJECTS = {  # name: (centre, half size, count, word, rgb, instance feature)
    "red_a": ((-1.0, 0.0, 0.25), (0.2, 0.2, 0.25), 150, "red", (0.86, 0.12, 0.12), (1.0, 0.0, 0.0)),
    "red_b": ((1.0, 0.0, 0.25), (0.2, 0.2, 0.25), 100, "red", (0.86, 0.12, 0.12), (0.0, 1.0, 0.0)),
    "blue": ((0.0, 1.0, 0.25), (0.2, 0.2, 0.25), 120, "blue", (0.14, 0.27, 0.86), (0.0, 0.0, 1.0)),
    "floor": ((0.0, 0.3, 0.0), (2.0, 1.5, 0.0), 400, "grey", (0.5, 0.5, 0.5), (0.5, 0.5, -0.5)),
}


def fit_palette_autoencoder(seed: int = 0) -> ae.LangAutoencoder:
    """An autoencoder fitted on palette features of every colour word and mixtures of them (a few seconds)."""
    enc = PaletteEncoder()
    words = np.stack([enc.encode_text(w) for w in VOCABULARY])  # [K, D]
    rng = np.random.default_rng(seed)
    feats = np.concatenate([np.repeat(words, 20, axis=0), rng.dirichlet(np.full(len(words), 0.3), size=600) @ words])
    feats /= np.linalg.norm(feats, axis=1, keepdims=True)
    torch.manual_seed(seed)
    model = ae.LangAutoencoder(words.shape[1])
    ae.train(model, feats.astype(np.float32), ae.TrainConfig(epochs=40, max_steps=800))
    return model


def object_labels() -> np.ndarray:
    """[N] the object index (order of OBJECTS) of each Gaussian of the field."""
    return np.concatenate([np.full(spec[2], i) for i, spec in enumerate(OBJECTS.values())])


def make_field(root: Path, model: ae.LangAutoencoder, seed: int = 0) -> Path:
    """Write DATA/stage3.ply and DATA/autoencoder.h5 under `root`; returns DATA."""
    rng = np.random.default_rng(seed)
    enc = PaletteEncoder()
    means, rgb, lang, ins = [], [], [], []
    for centre, half, count, word, colour, inst in OBJECTS.values():
        means.append(np.asarray(centre) + rng.uniform(-1, 1, (count, 3)) * half)
        rgb.append(np.tile(colour, (count, 1)))
        z = ae.encode(model, enc.encode_text(word)[None].astype(np.float32))[0]
        z = np.tile(z, (count, 3)) + 0.01 * rng.normal(size=(count, 9))
        lang.append(z)
        ins.append(np.asarray(inst) + 0.01 * rng.normal(size=(count, 3)))
    n = sum(len(m) for m in means)
    data = ply_format.GaussianData(
        means=np.concatenate(means).astype(np.float32),
        sh_dc=rgb_to_sh(torch.as_tensor(np.concatenate(rgb))).numpy().astype(np.float32),
        sh_rest=(0.05 * rng.normal(size=(n, 3, 3))).astype(np.float32),
        opacity_logits=np.full(n, 2.0, np.float32),
        log_scales=np.full((n, 3), np.log(0.03), np.float32),
        quats=np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)).astype(np.float32),
        features={"lang": np.concatenate(lang).astype(np.float32), "ins": np.concatenate(ins).astype(np.float32)},
    )
    folder = root / "field"
    folder.mkdir(parents=True, exist_ok=True)
    ply_format.write(folder / "stage3.ply", data)
    ae_format.write(folder / ae_format.FILENAME, ae_format.Autoencoder(model=model, encoder="palette"))
    return folder
