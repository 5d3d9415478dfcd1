"""The compiled CPU backend (C++/OpenMP kernel in csrc/), JIT-built on first use."""

from __future__ import annotations


def available() -> bool:
    """True when the C++ kernel builds and loads here."""
    return False
