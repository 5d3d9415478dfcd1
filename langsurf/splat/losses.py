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

from langsurf.splat import kernels
from langsurf.splat.constants import SSIM_C1, SSIM_C2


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


# Threads of the fused kernel. One: on this shared 2-core machine a second thread (spawned per call) never paid;
# under load it was often descheduled and waited for (320x240 forward+backward, median of 200: 2.3 ms on one
# thread, 12 ms on two; 640x480: 18.7 and 18.5 ms; the best runs equal). bench/ssim.py --fused-threads measures it.
_FUSED_THREADS = 1


def ssim(pred: Tensor, target: Tensor, window: int = 11, sigma: float = 1.5) -> Tensor:
    """Mean SSIM of two images [H, W, C] in [0, 1], Gaussian window 11 / sigma 1.5, zero padding (as 3DGS).

    On the CPU this is the fused C++ kernel (`_ssim_cpu`, gradient to `pred` only) where it applies and builds,
    else the PyTorch version `_ssim_torch`; both give the same numbers to float rounding.
    """
    if _fused_applies(pred, target, window):
        return _ssim_cpu(pred, target, window, sigma)
    return _ssim_torch(pred, target, window, sigma)


def _ssim_torch(pred: Tensor, target: Tensor, window: int = 11, sigma: float = 1.5) -> Tensor:
    """The PyTorch SSIM (any device and dtype, gradients to both images): the reference of csrc/ssim.cpp."""
    c = pred.shape[-1]
    x = pred.permute(2, 0, 1)[None]
    y = target.permute(2, 0, 1)[None]
    # One blur call for the five moments.
    moments = _blur(torch.cat([x, y, x * x, y * y, x * y], dim=1), _gaussian_kernel(window, sigma, x))
    mu_x, mu_y, exx, eyy, exy = moments.split(c, dim=1)
    sxx, syy, sxy = exx - mu_x**2, eyy - mu_y**2, exy - mu_x * mu_y
    c1, c2 = SSIM_C1, SSIM_C2
    s = ((2 * mu_x * mu_y + c1) * (2 * sxy + c2)) / ((mu_x**2 + mu_y**2 + c1) * (sxx + syy + c2))
    return s.mean()


def _fused_applies(pred: Tensor, target: Tensor, window: int) -> bool:
    """CPU float32/float64 images of one shape and dtype, no gradient wanted for target, odd window, kernel built."""
    if pred.device.type != "cpu" or target.device.type != "cpu" or pred.dim() != 3 or pred.shape != target.shape:
        return False
    if pred.dtype not in (torch.float32, torch.float64) or target.dtype != pred.dtype or window % 2 == 0:
        return False
    if torch.is_grad_enabled() and target.requires_grad:
        return False
    return kernels.available("ssim.cpp")


def _kernel_layout(img: Tensor, planar: bool) -> tuple[Tensor, int]:
    """[H, W, C] as the kernel's contiguous [P, H, L] and its tap step: planar [C, H, W] (step 1, a view when
    `img` is a permuted [C, H, W] buffer) or interleaved [1, H, W·C] (step C, a view when `img` is contiguous)."""
    h, w, c = img.shape
    if planar:
        return img.permute(2, 0, 1).contiguous(), 1
    return img.contiguous().view(1, h, w * c), c


class _FusedSSIM(torch.autograd.Function):
    """csrc/ssim.cpp: the forward stores per-pixel partials, the backward blurs them into dSSIM/dpred."""

    @staticmethod
    def forward(ctx, pred: Tensor, target: Tensor, taps: Tensor) -> Tensor:
        # The rasterizer hands out planar images as [H, W, C] views: read them in place, and target likewise.
        planar = pred.shape[-1] > 1 and not pred.is_contiguous() and pred.permute(2, 0, 1).is_contiguous()
        x, step = _kernel_layout(pred, planar)
        y, _ = _kernel_layout(target, planar)
        mean, partials = kernels.extension("ssim.cpp").forward(x, y, taps, step, ctx.needs_input_grad[0], _FUSED_THREADS)
        ctx.save_for_backward(x, y, partials, taps)
        ctx.layout = (step, planar, pred.shape)
        return mean

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: Tensor) -> tuple[Tensor, None, None]:
        x, y, partials, taps = ctx.saved_tensors
        step, planar, shape = ctx.layout
        dx = kernels.extension("ssim.cpp").backward(float(grad), x, y, partials, taps, step, _FUSED_THREADS)
        return (dx.permute(1, 2, 0) if planar else dx.view(shape)), None, None


def _ssim_cpu(pred: Tensor, target: Tensor, window: int = 11, sigma: float = 1.5) -> Tensor:
    """Same inputs and output as `_ssim_torch`, by the fused C++ kernel (CPU, float32/64, no gradient to target)."""
    return _FusedSSIM.apply(pred, target.detach(), _gaussian_kernel(window, sigma, pred))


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
