"""Progress reporting from stages to whoever called them (the CLI draws bars, tests pass nothing)."""

from __future__ import annotations

from typing import Protocol


class Progress(Protocol):
    def __call__(self, task: str, done: int, total: int | None = None, **metrics: float | int | str) -> None:
        """Report that `done` of `total` units of `task` are finished, with optional metrics (loss=...)."""


def no_progress(task: str, done: int, total: int | None = None, **metrics: float | int | str) -> None:
    """A Progress that reports nothing."""
