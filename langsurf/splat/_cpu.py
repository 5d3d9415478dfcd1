"""The compiled CPU backend: `csrc/rasterize.cpp`, JIT-built with torch.utils.cpp_extension on first use.

The same build serves the other kernels in csrc/ (`extension("ssim.cpp")`: the fused SSIM of losses.py).
The build is cached under $LANGSURF_CACHE (default ~/.cache/langsurf)/torch_extensions, keyed by the source,
the flags, torch's version and this CPU (it is built with -march=native where the compiler accepts it). If no
C++ compiler works, `available()` is False, a warning says why once, and `rasterize(backend="auto")` falls back
to the PyTorch reference (and `losses.ssim` to its PyTorch version).
"""

from __future__ import annotations

import hashlib
import os
import platform
import warnings
from pathlib import Path
from types import ModuleType

import torch
from torch import Tensor

from langsurf.errors import LangsurfError
from langsurf.splat.rasterize import RenderCamera, RenderOutput, check_values

_CSRC = Path(__file__).parent / "csrc"
_BASE_FLAGS = ["-O3", "-pthread", "-fno-math-errno", "-Wno-psabi", "-DNDEBUG"]
# Kernels in csrc/: module name (before the machine key), what a failed build is called, the user's way out, and
# what happens meanwhile.
_KERNELS = {
    "rasterize.cpp": ("langsurf_raster", "the cpu rasterizer", " or use --backend torch", "the PyTorch reference rasterizer"),
    "ssim.cpp": ("langsurf_ssim", "the fused cpu SSIM", "", "the PyTorch SSIM"),
}
_modules: dict[str, ModuleType] = {}  # by source file
_errors: dict[str, str] = {}  # by source file: why it could not be built
_warned: set[str] = set()


def _cache_dir() -> Path:
    root = Path(os.environ.get("LANGSURF_CACHE", Path.home() / ".cache" / "langsurf"))
    return root / "torch_extensions"


def _machine_key() -> str:
    """Distinguishes CPUs, so a -march=native build is never loaded on another processor."""
    info = platform.machine() + torch.__version__
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features", "model name")):
                info += line
                break
    except OSError:
        info += platform.processor()
    return hashlib.sha1(info.encode()).hexdigest()[:10]


def _native_flags() -> list[str]:
    """-march=native where the compiler accepts it (gcc on x86-64 and ARM does), else nothing."""
    import subprocess

    from torch.utils.cpp_extension import get_cxx_compiler

    try:
        probe = subprocess.run(
            [get_cxx_compiler(), "-march=native", "-x", "c++", "-E", "-"], input="", capture_output=True, timeout=60
        )
    except (OSError, subprocess.SubprocessError):
        return []
    return ["-march=native"] if probe.returncode == 0 else []


def _build(source: str, arch: list[str] | None = None) -> ModuleType:
    """Builds csrc/<source> for this CPU, or with the given -march flags (tests build a portable one)."""
    from torch.utils import cpp_extension

    if arch is None:
        arch, key = _native_flags(), _machine_key()
    else:
        key = "arch_" + hashlib.sha1(" ".join(arch).encode()).hexdigest()[:10]
    name = f"{_KERNELS[source][0]}_{key}"
    build_dir = _cache_dir() / name
    build_dir.mkdir(parents=True, exist_ok=True)
    return cpp_extension.load(
        name=name,
        sources=[str(_CSRC / source)],
        extra_cflags=_BASE_FLAGS + arch,
        extra_ldflags=["-pthread"],
        build_directory=str(build_dir),
        verbose=False,
    )


def extension(source: str = "rasterize.cpp") -> ModuleType:
    """The compiled kernel module of csrc/<source> (built on the first call); LangsurfError if it cannot be built."""
    if source not in _modules and source not in _errors:
        try:
            _modules[source] = _build(source)
        except Exception as exc:  # no compiler / failed build surface as several exception types
            _errors[source] = str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__
    if source not in _modules:
        raise LangsurfError(
            f"{_KERNELS[source][1]} could not be built ({_errors[source]}): install a C++ compiler (g++)"
            + _KERNELS[source][2]
        )
    return _modules[source]


def available(source: str = "rasterize.cpp") -> bool:
    """True when the C++ kernel builds and loads here (warns once, with the reason, when it does not)."""
    try:
        extension(source)
        return True
    except LangsurfError as exc:
        if source not in _warned:
            warnings.warn(f"{exc}; falling back to {_KERNELS[source][3]}", stacklevel=2)
            _warned.add(source)
        return False


class _Rasterize(torch.autograd.Function):
    """Forward and backward both in C++; the anchor input receives the projected means (written by the kernel) and,
    in backward, dL/d(means2d).

    Images come out planar (color [3, H, W], channels [C, H, W], normal [3, H, W]); `rasterize` permutes them to
    [H, W, C] views, so a loss that works channel-first (SSIM) reads them without a copy.
    """

    @staticmethod
    def forward(ctx, means, quats, scales, opacities, colors, channels, anchor, background, camera, sh_degree):
        ext = extension()
        args = (camera.viewmat, camera.K, int(camera.width), int(camera.height), float(camera.near), float(camera.far))
        problems, out = ext.forward(
            means, quats, scales, opacities, colors, channels, background, *args, sh_degree, anchor.detach()
        )  # the projected means are written into the anchor
        check_values(problems)
        color, chan, alpha, depth, normal, plane, _means2d, radii, *state = out  # state: what the backward reads
        ctx.save_for_backward(means, quats, scales, opacities, colors, channels, background, *state)
        ctx.args = args
        ctx.sh_degree = sh_degree
        ctx.mark_non_differentiable(radii)
        ctx.set_materialize_grads(False)
        return color, chan, alpha, depth, normal, plane, radii

    @staticmethod
    def backward(ctx, g_color, g_chan, g_alpha, g_depth, g_normal, g_plane, _g_radii):
        means, quats, scales, opacities, colors, channels, background, *state = ctx.saved_tensors
        grads = [g_color, g_chan, g_alpha, g_depth, g_normal, g_plane]  # any strides: the kernel reads them
        dmeans, dquats, dscales, dopac, dcolors, dchan, dmeans2d = extension().backward(
            means, quats, scales, opacities, colors, channels, background, *ctx.args, ctx.sh_degree, *state, grads
        )
        return dmeans, dquats, dscales, dopac, dcolors, dchan, dmeans2d, None, None, None


def rasterize(
    means: Tensor,  # [N, 3]
    quats: Tensor,  # [N, 4]
    scales: Tensor,  # [N, 3]
    opacities: Tensor,  # [N]
    colors: Tensor,  # [N, 3] or [N, K, 3]
    camera: RenderCamera,
    channels: Tensor | None,  # [N, C]
    background: Tensor,  # [3]
    sh_degree: int | None,
) -> RenderOutput:
    """Same inputs and outputs as `rasterize.rasterize` (validated there), computed by the C++ kernel."""
    n = means.shape[0]
    given_channels = channels is not None
    if channels is None:
        channels = means.new_zeros(n, 0)
    tensors = [t.contiguous() for t in (means, quats, scales, opacities, colors, channels)]
    needs_grad = torch.is_grad_enabled() and any(t.requires_grad for t in tensors)
    # A leaf that receives dL/d(means2d) in backward; the kernel writes the projected means into it.
    anchor = means.new_empty(n, 2).requires_grad_(needs_grad)
    color, chan, alpha, depth, normal, plane, radii = _Rasterize.apply(
        *tensors, anchor, background.detach().contiguous(), camera, -1 if sh_degree is None else sh_degree
    )
    return RenderOutput(
        color=color.permute(1, 2, 0),
        channels=chan.permute(1, 2, 0) if given_channels else None,
        alpha=alpha,
        depth=depth,
        normal=normal.permute(1, 2, 0),
        plane_distance=plane,
        means2d=anchor,
        radii=radii,
    )
