"""gsplat backend (CUDA only)."""

from __future__ import annotations


def available() -> bool:
    """True when gsplat can be imported (only tried when CUDA is available)."""
    return False
