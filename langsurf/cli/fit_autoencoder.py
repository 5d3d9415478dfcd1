"""`langsurf fit-autoencoder DATA`: compress hcam.h5's features to 3-d latents (LangSplat's autoencoder)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from langsurf.cli.common import DataArg, ForceOpt, JsonOpt, QuietOpt, print_summary, progress_display
from langsurf.stages.fit_autoencoder import FitAutoencoderConfig, run_fit_autoencoder

_D = FitAutoencoderConfig()


def fit_autoencoder(
    data: DataArg = Path("."),
    epochs: Annotated[int, typer.Option(min=1, help="Training epochs (LangSplat/paper: 100), cut so that the total stays under --max-steps.")] = _D.epochs,
    max_steps: Annotated[int, typer.Option(min=1, help="Cap on the total number of batches, so that big scenes stay practical on a CPU (a batch takes ~10 ms on 2 cores: 20000 is ~3 min). A 24-view synthetic scene (~4400 segments, 70 batches/epoch) runs all 100 epochs; raise the cap on a GPU.")] = _D.max_steps,
    batch_size: Annotated[int, typer.Option(min=1, help="Batch size (paper: 64).")] = _D.batch_size,
    lr: Annotated[float, typer.Option(min=0.0, max=1.0, help="Adam learning rate (paper: 7e-4).")] = _D.lr,
    heldout: Annotated[float, typer.Option(min=0.0, max=1.0, help="Share of the segments held out of training to measure the reconstruction.")] = _D.heldout,
    seed: Annotated[int, typer.Option(min=0, help="Seed of the split, the initialisation and the batch order.")] = _D.seed,
    force: ForceOpt = False,
    quiet: QuietOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Fit LangSplat's autoencoder (D -> 3 -> D) on every segment feature of DATA/hcam.h5; writes
    DATA/autoencoder.h5 and the 3-d latents into hcam.h5, and reports the held-out reconstruction cosine."""
    config = FitAutoencoderConfig(epochs=epochs, max_steps=max_steps, batch_size=batch_size, lr=lr, heldout=heldout, seed=seed, force=force)
    with progress_display(quiet) as progress:
        r = run_fit_autoencoder(data, config, progress)
    summary = {
        "autoencoder": r.path,
        "hcam": r.hcam_path,
        "up_to_date": r.up_to_date,
        "segments": r.segments,
        "heldout_segments": r.heldout_segments,
        "epochs": r.epochs,
        "heldout_cosine": round(r.heldout_cosine, 4),
        "heldout_cosine_min": round(r.heldout_cosine_min, 4),
        "train_cosine": round(r.train_cosine, 4),
        "seconds": round(r.seconds, 2),
    }
    print_summary("fit-autoencoder", summary, as_json)
