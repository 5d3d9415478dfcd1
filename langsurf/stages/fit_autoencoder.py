"""Stage `fit-autoencoder`: LangSplat's autoencoder on every segment feature of hcam.h5.

Writes the 3-d latent of every segment back into hcam.h5 and then autoencoder.h5 (both atomically, once both
are checked finite; hcam.h5 records the digest of the autoencoder.h5 that made its latents, so a crash between
the two renames is detected).
A random share of the segments is held out of training to measure the reconstruction cosine similarity.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from langsurf import scene_folder
from langsurf.errors import Interrupted, LangsurfError, check_range
from langsurf.formats import autoencoder as ae_format
from langsurf.formats import hcam as hcam_format
from langsurf.formats.common import atomic_path, check_writable, file_digest
from langsurf.models import autoencoder as ae_model
from langsurf.models.base import LEVELS
from langsurf.progress import Progress, no_progress

MIN_SEGMENTS = 10


@dataclass
class FitAutoencoderConfig:
    epochs: int = 100  # LangSplat's value; cut to fit max_steps
    max_steps: int = 20000  # cap on the total number of batches (~10 ms each on a 2-core CPU)
    batch_size: int = 64
    lr: float = 7e-4
    heldout: float = 0.1  # share of the segments held out of training
    seed: int = 0
    force: bool = False

    def __post_init__(self) -> None:
        for option, value in (("--epochs", self.epochs), ("--max-steps", self.max_steps), ("--batch-size", self.batch_size)):
            check_range(option, value, 1)
        check_range("--seed", self.seed, 0)
        check_range("--lr", self.lr, 0, 1, above=True)
        if not 0.0 < self.heldout < 1.0:
            raise LangsurfError(f"--heldout {self.heldout}: must be between 0 and 1")


@dataclass
class FitAutoencoderResult:
    path: Path
    hcam_path: Path
    up_to_date: bool
    segments: int
    train_segments: int
    heldout_segments: int
    epochs: int
    heldout_cosine: float  # mean cosine similarity of held-out features to their reconstruction
    heldout_cosine_min: float
    train_cosine: float
    seconds: float


def run_fit_autoencoder(data: Path, config: FitAutoencoderConfig, progress: Progress = no_progress) -> FitAutoencoderResult:
    """Fit DATA/autoencoder.h5 on the features of DATA/hcam.h5 and write the latents into hcam.h5."""
    start = time.perf_counter()
    scene_path, hcam_path, out = data / scene_folder.SCENE, data / scene_folder.HCAM, data / scene_folder.AUTOENCODER
    check_writable(data)
    scene = scene_folder.read_scene(scene_path)
    hcam, _ = scene_folder.read_hcam(scene, scene_path, hcam_path)

    features = np.concatenate([img.features[level] for img in hcam.images for level in LEVELS])  # [N, D]
    if len(features) < MIN_SEGMENTS:
        raise LangsurfError(f"{hcam_path}: only {len(features)} segments; the autoencoder needs at least {MIN_SEGMENTS}")
    features_digest = hashlib.sha256(np.ascontiguousarray(features, dtype=np.float32).tobytes()).hexdigest()
    options = {k: v for k, v in asdict(config).items() if k != "force"}
    if not config.force and out.is_file() and hcam.has_latents and hcam.autoencoder == file_digest(out):
        old = ae_format.read(out)
        if old.inputs.get("features") == features_digest and old.options == options:
            return FitAutoencoderResult(out, hcam_path, True, len(features), 0, 0, 0, old.heldout_cosine, float("nan"), float("nan"), time.perf_counter() - start)

    rng = np.random.default_rng(config.seed)
    order = rng.permutation(len(features))
    n_held = max(1, int(round(config.heldout * len(features))))
    held, train = features[order[:n_held]], features[order[n_held:]]
    torch.manual_seed(config.seed)
    model = ae_model.LangAutoencoder(hcam.dim)
    train_config = ae_model.TrainConfig(config.epochs, config.max_steps, config.batch_size, config.lr, config.seed)
    try:
        epochs = ae_model.train(model, train, train_config, progress)
    except KeyboardInterrupt:
        raise Interrupted(f"fit-autoencoder stopped before the end: nothing was written, {hcam_path} is unchanged; run the same command again") from None
    held_cos = ae_model.reconstruction_cosine(model, held)
    train_cos = ae_model.reconstruction_cosine(model, train)
    weights_finite = all(bool(torch.isfinite(v).all()) for v in model.state_dict().values() if v.is_floating_point())
    if not (weights_finite and np.isfinite(held_cos).all() and np.isfinite(train_cos).all()):
        raise LangsurfError(f"fit-autoencoder diverged with --lr {config.lr} (weights or reconstructions are not finite); nothing was written; lower --lr")
    for img in hcam.images:
        img.latents = {level: ae_model.encode(model, img.features[level]) for level in LEVELS}
    hcam.validate(str(hcam_path))

    # The pair changes together: autoencoder.h5 goes into place only once hcam.h5 (which records its digest) is
    # written, so a failed write leaves both old; a crash between the two renames shows as a digest mismatch.
    with atomic_path(out) as ae_tmp:
        ae_format.write(ae_tmp, ae_format.Autoencoder(model, hcam.encoder, float(held_cos.mean()), {"features": features_digest}, options))
        hcam.autoencoder = file_digest(ae_tmp)
        hcam_format.write(hcam_path, hcam)
    return FitAutoencoderResult(
        path=out, hcam_path=hcam_path, up_to_date=False, segments=len(features), train_segments=len(train),
        heldout_segments=n_held, epochs=epochs, heldout_cosine=float(held_cos.mean()),
        heldout_cosine_min=float(held_cos.min()), train_cosine=float(train_cos.mean()),
        seconds=time.perf_counter() - start,
    )
