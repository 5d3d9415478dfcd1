"""LangSurf's semantic and instance losses (steps 2 and 3), as pure functions of rendered maps and segment maps.

A level's segment map `seg` [H, W] (int, -1 = no segment) says which HCAM segment is under each pixel; segment j
is the mask M_j = {seg == j}. Rendered maps are [H, W, C], alpha-blended (not divided by alpha).

- `latent_loss`: per level, mean over the pixels that have a segment of ||F(v) - H(seg(v))||^p, p = 2 (LangSurf's
  L2) or p = 1 (LangSplat's L1: the mean absolute difference).
- `grouping_loss` (L_sg): the paper sums ||F(v1) - F(v2)|| over the pixel pairs of each mask. We use the squared
  distance, for which the pair sum has a linear-cost form: sum_{v1, v2 in M} ||F(v1) - F(v2)||² = 2|M| ·
  sum_{v in M} ||F(v) - μ_M||², μ_M the mask's mean; divided by the |M|² pairs that is 2 · Var(M), and
  L_sg = mean over masks of 2 · Var(M) (a mask's size does not weigh it, as the paper's 1/M sum over masks).
- `spatial_loss` (L_s3d): the latents are unit vectors, made distributions by p = softmax(f / T) per level (T =
  `temperature`, default 0.1: the 3-d unit vectors' components span [-1, 1], so logits span 20); the loss is the
  mean over Gaussians j and their k nearest Gaussians of KL(p_j || p_k) (the paper's sum divided by N·k).
- `mask_means` (z_ins) and `contrastive_loss` (L_icd): z_j = mean of the rendered instance map over M_j (the
  paper's z_ins); L_icd = sum over ordered mask pairs j != k of ReLU(D_min - ||z_j - z_k||₂), divided by the
  number of masks M (the paper's sum, per mask, so an image with many masks does not get a larger step).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from scipy.spatial import cKDTree
from torch import Tensor


def _flat(seg: Tensor, feats: Tensor) -> tuple[Tensor, Tensor]:
    """The pixels that have a segment: their indices [P] and features [P, C]."""
    s = seg.reshape(-1)
    keep = s >= 0
    return s[keep].long(), feats.reshape(-1, feats.shape[-1])[keep]


def latent_loss(
    rendered: Tensor,  # [H, W, C]
    seg: Tensor,  # [H, W] int, -1 = no segment
    latents: Tensor,  # [M, C] target per segment
    power: int = 2,
) -> Tensor:
    """Mean over the pixels with a segment of ||F(v) - latents[seg(v)]||^power (power 1: mean absolute difference
    per channel, LangSplat's L1); 0 (connected to `rendered`) when no pixel has a segment."""
    idx, f = _flat(seg, rendered)
    if len(idx) == 0:
        return rendered.sum() * 0.0
    diff = f - latents[idx]
    if power == 1:
        return diff.abs().mean()
    return (diff * diff).sum(dim=-1).mean()


def mask_means(
    rendered: Tensor,  # [H, W, C]
    seg: Tensor,  # [H, W] int, -1 = no segment
    count: int,  # M, the number of segments (ids 0..M-1)
) -> tuple[Tensor, Tensor]:
    """Per-mask mean features [M, C] (paper's z_ins) and pixel counts [M] (0 for a segment with no pixel)."""
    idx, f = _flat(seg, rendered)
    sums = f.new_zeros(count, f.shape[-1]).index_add(0, idx, f)
    counts = torch.bincount(idx, minlength=count).to(f.dtype)
    return sums / counts.clamp_min(1)[:, None], counts


def grouping_loss(
    rendered: Tensor,  # [H, W, C]
    seg: Tensor,  # [H, W] int, -1 = no segment
    count: int,  # M
) -> Tensor:
    """L_sg = mean over the masks with pixels of 2 · Var(M) = (1/|M|²) sum of squared pair distances (module doc)."""
    idx, f = _flat(seg, rendered)
    if len(idx) == 0:
        return rendered.sum() * 0.0
    means, counts = mask_means(rendered, seg, count)
    dev = f - means[idx]
    sq = f.new_zeros(count).index_add(0, idx, (dev * dev).sum(dim=-1))
    present = counts > 0
    return (2.0 * sq[present] / counts[present]).mean()


def contrastive_loss(
    z: Tensor,  # [M, C] per-mask mean instance features
    d_min: float,
) -> Tensor:
    """L_icd = (1/M) sum over j != k of ReLU(D_min - ||z_j - z_k||₂); 0 with fewer than two masks."""
    m = z.shape[0]
    if m < 2:
        return z.sum() * 0.0
    diff = z[:, None, :] - z[None, :, :]
    dist = torch.sqrt((diff * diff).sum(dim=-1) + 1e-12)  # the epsilon keeps the gradient finite at 0
    off = ~torch.eye(m, dtype=torch.bool, device=z.device)
    return F.relu(d_min - dist)[off].sum() / m


def spatial_loss(
    latents: Tensor,  # [N, L * 3] per-Gaussian language latents, levels side by side
    neighbours: Tensor,  # [N, k] int64 indices of each Gaussian's k nearest (not itself)
    temperature: float = 0.1,
    anchors: Tensor | None = None,  # [S] int64: only these Gaussians' terms (an unbiased estimate of the mean)
    width: int = 3,
) -> Tensor:
    """L_s3d = mean over Gaussians j (all, or `anchors`), their neighbours k and levels of KL(p_j || p_k),
    p = softmax(f / T) per level."""
    if latents.shape[0] == 0 or neighbours.shape[1] == 0:
        return latents.sum() * 0.0
    rows = anchors if anchors is not None else torch.arange(latents.shape[0], device=latents.device)
    nbr = neighbours[rows]  # [S, k]
    log_p = _log_distribution(latents[rows], temperature, width)  # [S, L, w]
    log_q = _log_distribution(latents[nbr], temperature, width)  # [S, k, L, w]
    kl = (log_p.exp()[:, None] * (log_p[:, None] - log_q)).sum(dim=-1)  # [S, k, L]
    return kl.mean()


def _log_distribution(latents: Tensor, temperature: float, width: int) -> Tensor:  # [..., L * w] -> [..., L, w]
    return torch.log_softmax(latents.reshape(*latents.shape[:-1], -1, width) / temperature, dim=-1)


def nearest_neighbours(points: np.ndarray, k: int) -> np.ndarray:  # [N, 3] -> [N, k] int64
    """Each point's k nearest other points (scipy cKDTree); fewer points than k+1: as many as there are."""
    n = len(points)
    k = min(k, n - 1)
    if k <= 0:
        return np.zeros((n, 0), dtype=np.int64)
    _, idx = cKDTree(points).query(points, k=k + 1)
    return _drop_self(idx.astype(np.int64))


def _drop_self(idx: np.ndarray) -> np.ndarray:
    """[N, k+1] query result -> [N, k] without each row's own index (first, except for duplicate points)."""
    n = len(idx)
    own = idx == np.arange(n)[:, None]
    own[:, -1] |= ~own.any(axis=1)  # a duplicate point came first: drop the farthest instead
    return idx[~own].reshape(n, -1)


class NeighbourGraph:
    """The kNN graph of the Gaussians' means for L_s3d, rebuilt every `refresh_every` steps or whenever the number
    of Gaussians changed (densification or pruning invalidates the indices)."""

    def __init__(self, k: int = 8, refresh_every: int = 500) -> None:
        self.k = k
        self.refresh_every = refresh_every
        self._idx: Tensor | None = None
        self._built_at = -1

    def get(self, means: Tensor, step: int) -> Tensor:  # means [N, 3] -> [N, k] int64
        stale = self._idx is None or self._idx.shape[0] != means.shape[0]
        if stale or step - self._built_at >= self.refresh_every:
            pts = means.detach().cpu().double().numpy()
            self._idx = torch.from_numpy(nearest_neighbours(pts, self.k)).to(means.device)
            self._built_at = step
        return self._idx
