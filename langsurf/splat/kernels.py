"""The one place that builds the C++ kernels of csrc/: JIT-built with torch.utils.cpp_extension on first use.

Kernels: `rasterize.cpp` (the cpu rasterizer, `_cpu.py`) and `ssim.cpp` (the fused SSIM of `losses.py`). Each is
compiled with the numbers it shares with the Python code (`constants.KERNEL_CONSTANTS`) as -D macros.
The build is cached under $LANGSURF_CACHE (default ~/.cache/langsurf)/torch_extensions, keyed by the source,
the flags, torch's version and this CPU (it is built with -march=native where the compiler accepts it). If no
C++ compiler works, `available()` is False, a warning says why once, and `rasterize(backend="auto")` falls back
to the PyTorch reference (and `losses.ssim` to its PyTorch version).
"""

from __future__ import annotations

import hashlib
import platform
import warnings
from pathlib import Path
from types import ModuleType

import torch

from langsurf.errors import LangsurfError
from langsurf.runtime import cache_root
from langsurf.splat.constants import KERNEL_CONSTANTS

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
    return cache_root() / "torch_extensions"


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


def cflags(source: str, arch: list[str]) -> list[str]:
    """The compiler flags of csrc/<source>: optimisation, `arch` (-march flags) and the shared constants."""
    defines = [f"-DLANGSURF_{name}={value!r}" for name, value in KERNEL_CONSTANTS[source].items()]
    return _BASE_FLAGS + arch + defines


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
        extra_cflags=cflags(source, arch),
        extra_ldflags=["-pthread"],
        build_directory=str(build_dir),
        verbose=False,
    )


def extension(source: str) -> ModuleType:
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


def available(source: str) -> bool:
    """True when the C++ kernel builds and loads here (warns once, with the reason, when it does not)."""
    try:
        extension(source)
        return True
    except LangsurfError as exc:
        if source not in _warned:
            warnings.warn(f"{exc}; falling back to {_KERNELS[source][3]}", stacklevel=2)
            _warned.add(source)
        return False
