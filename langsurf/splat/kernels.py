"""The one place that builds the C++ kernels of csrc/: JIT-built with torch.utils.cpp_extension on first use.

Kernels: `rasterize.cpp` (the cpu rasterizer, `_cpu.py`) and `ssim.cpp` (the fused SSIM of `losses.py`). Each is
compiled with the numbers it shares with the Python code (`constants.KERNEL_CONSTANTS`) as -D macros.
The build is cached under $LANGSURF_CACHE (default ~/.cache/langsurf)/torch_extensions, keyed by the source,
the flags, torch's version and this CPU (it is built with -march=native where the compiler accepts it); an
flock serialises builds, and a torch build lock left by a killed build is removed (it would hang every run). If no
C++ compiler works, `available()` is False, a warning says why once, and `rasterize(backend="auto")` falls back
to the PyTorch reference (and `losses.ssim` to its PyTorch version).
"""

from __future__ import annotations

import fcntl
import hashlib
import platform
import sys
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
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
    build_dir = build_directory(source, arch, key)
    build_dir.mkdir(parents=True, exist_ok=True)
    with _build_lock(build_dir):
        _remove_stale_baton(build_dir)
        if not (build_dir / f"{build_dir.name}.so").is_file():
            print(f"building the CPU kernel {source} (first run, ~40 s)", file=sys.stderr, flush=True)
        return cpp_extension.load(
            name=build_dir.name,
            sources=[str(_CSRC / source)],
            extra_cflags=cflags(source, arch),
            extra_ldflags=["-pthread"],
            build_directory=str(build_dir),
            verbose=False,
        )


def build_directory(source: str, arch: list[str], key: str) -> Path:
    """The cache folder of one build; its name (also the module's) is keyed on the source and its flags, so two
    checkouts with different kernels sharing the cache never rebuild over each other."""
    content = (_CSRC / source).read_bytes() + " ".join(cflags(source, arch)).encode()
    return _cache_dir() / f"{_KERNELS[source][0]}_{key}_{hashlib.sha1(content).hexdigest()[:10]}"


@contextmanager
def _build_lock(build_dir: Path) -> Iterator[None]:
    """An flock beside the build folder, held while building or loading: the kernel frees it when its holder dies."""
    with open(build_dir.with_name(build_dir.name + ".flock"), "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _remove_stale_baton(build_dir: Path) -> None:
    """torch's own build lock (a plain file, waited on forever) left by a process killed while building.

    Every langsurf build takes `_build_lock` first, so while it is held a `lock` in the folder has no live owner."""
    baton = build_dir / "lock"
    if baton.exists():
        baton.unlink(missing_ok=True)
        print(f"removed {baton}: a build lock left by an interrupted build", file=sys.stderr, flush=True)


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
