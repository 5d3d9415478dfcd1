"""LangSplat's scene-specific autoencoder: D-dim language features <-> 3-d latents that Gaussians carry.

encoder D -> 256 -> 128 -> 64 -> 32 -> 3 (BatchNorm + ReLU between layers), L2-normalised output;
decoder 3 -> 16 -> 32 -> 64 -> 128 -> 256 -> 256 -> D (ReLU between layers), L2-normalised output;
loss = mean squared error + 0.001 (1 - cosine); Adam, lr 7e-4, batch 64.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from langsurf.progress import Progress, no_progress

ENCODER_DIMS = (256, 128, 64, 32, 3)
DECODER_DIMS = (16, 32, 64, 128, 256, 256)  # then D


class LangAutoencoder(nn.Module):
    def __init__(self, dim: int, encoder_dims: Sequence[int] = ENCODER_DIMS, decoder_dims: Sequence[int] = DECODER_DIMS) -> None:
        super().__init__()
        self.dim = dim
        self.encoder_dims = tuple(encoder_dims)
        self.decoder_dims = tuple(decoder_dims)
        enc: list[nn.Module] = []
        for i, (a, b) in enumerate(zip((dim,) + self.encoder_dims[:-1], self.encoder_dims)):
            if i:
                enc += [nn.BatchNorm1d(a), nn.ReLU()]
            enc.append(nn.Linear(a, b))
        dec: list[nn.Module] = []
        widths = (self.encoder_dims[-1],) + self.decoder_dims + (dim,)
        for i, (a, b) in enumerate(zip(widths[:-1], widths[1:])):
            if i:
                dec.append(nn.ReLU())
            dec.append(nn.Linear(a, b))
        self.encoder = nn.Sequential(*enc)
        self.decoder = nn.Sequential(*dec)

    @property
    def latent_dim(self) -> int:
        return self.encoder_dims[-1]

    def encode(self, x: Tensor) -> Tensor:
        """x [N, D] -> latents [N, 3], L2-normalised."""
        return nn.functional.normalize(self.encoder(x), dim=-1)

    def decode(self, z: Tensor) -> Tensor:
        """z [N, 3] -> features [N, D], L2-normalised."""
        return nn.functional.normalize(self.decoder(z), dim=-1)

    def forward(self, x: Tensor) -> Tensor:
        return self.decode(self.encode(x))


def loss_fn(recon: Tensor, target: Tensor) -> Tensor:
    """LangSplat's loss: L2 + 0.001 (1 - cos)."""
    l2 = ((recon - target) ** 2).mean()
    cos = nn.functional.cosine_similarity(recon, target, dim=-1).mean()
    return l2 + 0.001 * (1.0 - cos)


@dataclass
class TrainConfig:
    epochs: int = 100
    max_steps: int = 20000  # CPU cap on the total number of batches (epochs are cut to fit)
    batch_size: int = 64
    lr: float = 7e-4
    seed: int = 0


def train(
    model: LangAutoencoder,
    features: np.ndarray,  # [N, D] training features
    config: TrainConfig,
    progress: Progress = no_progress,
) -> int:
    """Train in place; returns the number of epochs run."""
    x = torch.as_tensor(features, dtype=torch.float32)
    gen = torch.Generator().manual_seed(config.seed)
    batches = max(1, -(-len(x) // config.batch_size))
    epochs = max(1, min(config.epochs, config.max_steps // batches))
    opt = torch.optim.Adam(model.parameters(), lr=config.lr)
    model.train()
    threads = torch.get_num_threads()
    # Batches of 64 x 256 are too small to split: on a busy 2-core machine two threads ran a step 30x slower.
    torch.set_num_threads(1)
    try:
        _epochs(model, x, opt, gen, epochs, batches, config.batch_size, progress)
    finally:
        torch.set_num_threads(threads)
    model.eval()
    return epochs


def _epochs(model: LangAutoencoder, x: Tensor, opt: torch.optim.Optimizer, gen: torch.Generator, epochs: int,
            batches: int, batch_size: int, progress: Progress) -> None:
    for epoch in range(epochs):
        order = torch.randperm(len(x), generator=gen)
        total = 0.0
        for b in range(batches):
            idx = order[b * batch_size : (b + 1) * batch_size]
            if len(idx) < 2:  # BatchNorm needs two samples
                continue
            loss = loss_fn(model(x[idx]), x[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item() * len(idx)
        progress("fit autoencoder", epoch + 1, epochs, loss=total / len(x))


@torch.no_grad()
def encode(model: LangAutoencoder, features: np.ndarray, batch: int = 65536) -> np.ndarray:
    """[N, D] -> [N, 3] float32 latents (eval mode)."""
    model.eval()
    out = [model.encode(torch.as_tensor(features[i : i + batch], dtype=torch.float32)) for i in range(0, len(features), batch)]
    return torch.cat(out).numpy() if out else np.zeros((0, model.latent_dim), np.float32)


@torch.no_grad()
def decode(model: LangAutoencoder, latents: np.ndarray, batch: int = 65536) -> np.ndarray:
    """[..., 3] latents -> [..., D] float32 L2-normalised features (eval mode)."""
    model.eval()
    flat = np.ascontiguousarray(latents, dtype=np.float32).reshape(-1, latents.shape[-1])
    out = [model.decode(torch.from_numpy(flat[i : i + batch])) for i in range(0, len(flat), batch)]
    feats = torch.cat(out).numpy() if out else np.zeros((0, model.dim), np.float32)
    return feats.reshape(*latents.shape[:-1], -1)


@torch.no_grad()
def reconstruction_cosine(model: LangAutoencoder, features: np.ndarray) -> np.ndarray:
    """[N] cosine similarity of each feature to its reconstruction."""
    model.eval()
    x = torch.as_tensor(features, dtype=torch.float32)
    return nn.functional.cosine_similarity(model(x), x, dim=-1).numpy()
