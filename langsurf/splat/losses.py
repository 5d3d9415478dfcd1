"""Training losses. Every term has a weight; a weight of 0 switches the term off (and skips computing it).

Stage 1 (3DGS + PGSR): L = (1 - λ) L1 + λ (1 - SSIM) + w_flat · mean(min scale), λ = 0.2, w_flat = 100.
Later stages add their geometry and semantic terms here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor


@dataclass
class PhotometricLossConfig:
    l1_weight: float = 0.8  # 3DGS: 1 - lambda_dssim
    ssim_weight: float = 0.2  # 3DGS: lambda_dssim, on (1 - SSIM)
    flatten_weight: float = 100.0  # PGSR: on mean(min scale), scales in the scene's normalised units


def l1(pred: Tensor, target: Tensor) -> Tensor:
    """Mean absolute error of two images [H, W, C]."""
    return (pred - target).abs().mean()


def _gaussian_kernel(size: int, sigma: float, like: Tensor) -> Tensor:
    """[size] normalised 1-D Gaussian."""
    x = torch.arange(size, dtype=like.dtype, device=like.device) - size // 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    return g / g.sum()


def _blur(x: Tensor, g: Tensor) -> Tensor:
    """Separable Gaussian blur with zero padding of [1, C, H, W] (the 2-D window is g gᵀ, as 3DGS's)."""
    c, pad = x.shape[1], len(g) // 2
    x = F.conv2d(x, g.view(1, 1, -1, 1).expand(c, 1, -1, 1), padding=(pad, 0), groups=c)
    return F.conv2d(x, g.view(1, 1, 1, -1).expand(c, 1, 1, -1), padding=(0, pad), groups=c)


def ssim(pred: Tensor, target: Tensor, window: int = 11, sigma: float = 1.5) -> Tensor:
    """Mean SSIM of two images [H, W, C] in [0, 1], Gaussian window 11 / sigma 1.5, zero padding (as 3DGS)."""
    c = pred.shape[-1]
    x = pred.permute(2, 0, 1)[None]
    y = target.permute(2, 0, 1)[None]
    # One blur call for the five moments.
    moments = _blur(torch.cat([x, y, x * x, y * y, x * y], dim=1), _gaussian_kernel(window, sigma, x))
    mu_x, mu_y, exx, eyy, exy = moments.split(c, dim=1)
    sxx, syy, sxy = exx - mu_x**2, eyy - mu_y**2, exy - mu_x * mu_y
    c1, c2 = 0.01**2, 0.03**2
    s = ((2 * mu_x * mu_y + c1) * (2 * sxy + c2)) / ((mu_x**2 + mu_y**2 + c1) * (sxx + syy + c2))
    return s.mean()


def psnr(pred: Tensor, target: Tensor) -> float:
    """PSNR in dB of images in [0, 1]."""
    mse = float(((pred.clamp(0, 1) - target) ** 2).mean())
    return 10 * math.log10(1.0 / max(mse, 1e-12))


def flatten(scales: Tensor, scene_scale: float) -> Tensor:
    """PGSR's flatten loss: mean over Gaussians of the smallest scale [N, 3] -> [], in normalised units."""
    return scales.min(dim=-1).values.mean() * scene_scale


def photometric_loss(
    pred: Tensor,  # [H, W, 3]
    target: Tensor,  # [H, W, 3]
    scales: Tensor,  # [N, 3] activated
    scene_scale: float,
    config: PhotometricLossConfig,
) -> tuple[Tensor, dict[str, float]]:
    """Stage-1 loss and its terms (for logging)."""
    total = pred.new_zeros(())
    terms: dict[str, float] = {}
    if config.l1_weight:
        value = l1(pred, target)
        total = total + config.l1_weight * value
        terms["l1"] = float(value.detach())
    if config.ssim_weight:
        value = 1.0 - ssim(pred, target)
        total = total + config.ssim_weight * value
        terms["dssim"] = float(value.detach())
    if config.flatten_weight:
        value = flatten(scales, scene_scale)
        total = total + config.flatten_weight * value
        terms["flat"] = float(value.detach())
    return total, terms
