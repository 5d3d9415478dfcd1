"""Process-wide settings that the langsurf commands (and benchmarks) apply at start-up."""

from __future__ import annotations

import ctypes
import ctypes.util
import os
from pathlib import Path


def cache_root() -> Path:
    """Where langsurf keeps what it can rebuild (compiled kernels, decoded relevancy grids): $LANGSURF_CACHE,
    default ~/.cache/langsurf."""
    return Path(os.environ.get("LANGSURF_CACHE", Path.home() / ".cache" / "langsurf"))


_M_TRIM_THRESHOLD = -1  # glibc malloc.h
_M_MMAP_THRESHOLD = -3


def keep_freed_memory() -> bool:
    """Make glibc malloc keep freed memory for reuse instead of returning it to the OS.

    Every training iteration allocates and frees the same few-MB images and buffers; by default glibc serves
    them with fresh mmaps or trims them from the heap, so each iteration page-faults on them again (~650
    faults per rasterizer forward+backward at 320x240, ~1 ms). With these settings allocations below 256 MB
    come from the heap and the heap is trimmed only past 1 GB free. Returns False where this is not glibc.
    """
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError, TypeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    return bool(mallopt(_M_MMAP_THRESHOLD, 256 << 20)) and bool(mallopt(_M_TRIM_THRESHOLD, 1 << 30))
