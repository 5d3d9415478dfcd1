"""LangSurf: language-embedded surface Gaussians, as a toolchain of independent subcommands."""

__version__ = "0.1.0"
