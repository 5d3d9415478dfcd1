"""LangSurf: language-embedded surface Gaussians, as a toolchain of independent subcommands."""

import os

# torch's OpenMP threads busy-wait between parallel regions by default, taking the cores that the CPU
# rasterizer's own threads need right after (measured: 4x the CPU time with 2 threads). Must be set before
# torch is first imported; a user's explicit setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
