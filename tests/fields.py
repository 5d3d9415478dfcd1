"""A hand-made language field: a scene folder with stage3.ply (lang_*, ins_*) and the autoencoder.h5 of its latents.

Objects (centre, Gaussians, colour word, instance feature): two red boxes of one colour (A at x = -1, 150
Gaussians; B at x = +1, 100), a blue box at y = +1 (120), on a grey floor at z = 0 (400). Every Gaussian of an
object carries the autoencoder's latent of its colour word at every level, plus small noise.

`make_surface_field` is a second one with surfaces and ground-truth points, for removal's shares (see there).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from langsurf.formats import autoencoder as ae_format
from langsurf.formats import gaussians as ply_format
from langsurf.formats import ply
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


# A field with surfaces, as training leaves one: Gaussians on the boxes' faces (no floor under a box), and the
# rim at each box's foot that trained scenes show (bench/removal.py): floor Gaussians within tau of the box,
# whose latents are the floor's. name: (centre xy, colour word, instance feature); boxes 0.4 x 0.4 x 0.5.
SURFACE_BOXES = {"red_a": ((-1.0, 0.0), "red", (1.0, 0.0, 0.0)), "red_b": ((1.0, 0.0), "red", (0.0, 1.0, 0.0)), "blue": ((0.0, 1.0), "blue", (0.0, 0.0, 1.0))}
BOX_HALF, BOX_HEIGHT, SURFACE_SIGMA = 0.2, 0.5, 0.03  # SURFACE_SIGMA: every Gaussian's standard deviation


def _box_surface(rng: np.random.Generator, centre: tuple[float, float], count: int, bottom: bool) -> np.ndarray:
    """[count, 3] uniform samples on an axis-aligned box's sides and top (and bottom), in proportion to area."""
    faces = [(axis, side) for axis in range(3) for side in (-1.0, 1.0) if bottom or (axis, side) != (2, -1.0)]
    lo = np.array([centre[0] - BOX_HALF, centre[1] - BOX_HALF, 0.0])
    size = np.array([2 * BOX_HALF, 2 * BOX_HALF, BOX_HEIGHT])
    area = np.array([np.prod(np.delete(size, axis)) for axis, _ in faces])
    which = rng.choice(len(faces), count, p=area / area.sum())
    pts = lo + rng.uniform(size=(count, 3)) * size
    for k, (axis, side) in enumerate(faces):
        pts[which == k, axis] = lo[axis] + (size[axis] if side > 0 else 0.0)
    return pts


def make_surface_field(root: Path, model: ae.LangAutoencoder, fragment: int = 15, seed: int = 0) -> Path:
    """DATA/stage3.ply, autoencoder.h5 and gt/points.ply (synth's layout: 6000 points/m^2 on the boxes, bottom
    included, 150/m^2 on the floor) of three SURFACE_BOXES, 250 Gaussians each, on a floor of 400 Gaussians/m^2
    that stops at the boxes' footprints; `fragment` Gaussians on red_a's top edge carry the blue latent (a stray blue
    cluster, as trained fields show on a blue-tinged neighbour)."""
    rng = np.random.default_rng(seed)
    enc = PaletteEncoder()
    latent = {w: ae.encode(model, enc.encode_text(w)[None].astype(np.float32))[0] for w in ("red", "blue", "grey")}
    floor = np.column_stack([rng.uniform(-2, 2, 4800), rng.uniform(-1.5, 1.5, 4800), np.zeros(4800)])  # 400 / m^2
    under = np.zeros(len(floor), bool)
    for (cx, cy), _, _ in SURFACE_BOXES.values():
        under |= (np.abs(floor[:, 0] - cx) < BOX_HALF) & (np.abs(floor[:, 1] - cy) < BOX_HALF)
    parts = [(floor[~under], "grey", (0.5, 0.5, -0.5))]
    for centre, word, inst in SURFACE_BOXES.values():
        parts.append((_box_surface(rng, centre, 250, bottom=False), word, inst))
    red_a = SURFACE_BOXES["red_a"][0]
    edge = np.column_stack([np.full(fragment, red_a[0] - BOX_HALF), red_a[1] + rng.uniform(-0.05, 0.05, fragment), np.full(fragment, BOX_HEIGHT)])
    edge[::2, 0] += rng.uniform(0, 0.1, len(edge[::2]))  # on the top face
    edge[1::2, 2] -= rng.uniform(0, 0.1, len(edge[1::2]))  # on the side face: a cluster with a volume
    parts.append((edge, "blue", SURFACE_BOXES["red_a"][2]))
    means = np.concatenate([p for p, _, _ in parts])
    n = len(means)
    lang = np.concatenate([np.tile(latent[w], (len(p), 3)) for p, w, _ in parts]) + 0.01 * rng.normal(size=(n, 9))
    ins = np.concatenate([np.tile(i, (len(p), 1)) for p, _, i in parts]) + 0.01 * rng.normal(size=(n, 3))
    data = ply_format.GaussianData(
        means=means.astype(np.float32), sh_dc=np.zeros((n, 3), np.float32), sh_rest=np.zeros((n, 0, 3), np.float32),
        opacity_logits=np.full(n, 2.0, np.float32), log_scales=np.full((n, 3), np.log(SURFACE_SIGMA), np.float32),
        quats=np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)).astype(np.float32),
        features={"lang": lang.astype(np.float32), "ins": ins.astype(np.float32)},
    )
    folder = root / "surface_field"
    (folder / "gt").mkdir(parents=True, exist_ok=True)
    ply_format.write(folder / "stage3.ply", data)
    ae_format.write(folder / ae_format.FILENAME, ae_format.Autoencoder(model=model, encoder="palette"))
    box_area = 4 * 2 * BOX_HALF * BOX_HEIGHT + 2 * (2 * BOX_HALF) ** 2
    gt = [(_box_surface(rng, c, int(6000 * box_area), bottom=True), i) for i, (c, _, _) in enumerate(SURFACE_BOXES.values())]
    gt.append((np.column_stack([rng.uniform(-2, 2, 1800), rng.uniform(-1.5, 1.5, 1800), np.zeros(1800)]), -1))  # 150 / m^2
    xyz = np.concatenate([p for p, _ in gt]).astype(np.float32)
    instance = np.concatenate([np.full(len(p), i, np.int32) for p, i in gt])
    columns = {a: xyz[:, k] for k, a in enumerate("xyz")} | {a: np.zeros(len(xyz), np.float32) for a in ("nx", "ny", "nz")}
    columns |= {c: np.zeros(len(xyz), np.uint8) for c in ("red", "green", "blue")} | {"label": instance, "instance": instance}
    ply.write(folder / "gt/points.ply", ply.vertex_array(columns))
    return folder
