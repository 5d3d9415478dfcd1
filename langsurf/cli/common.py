"""What every command shares: argument types, progress display, the closing summary."""

from __future__ import annotations

import contextlib
import json
import math
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from enum import Enum
from pathlib import Path
from typing import Annotated, Any, Literal, Optional

import typer

from langsurf import scene_folder
from langsurf.progress import Progress
from langsurf.splat.rasterize import BACKENDS

DataArg = Annotated[
    Path,
    typer.Argument(help="Scene folder (default: the current folder). Artifacts are read from and written to it."),
]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON object with the summary as the last line of stdout.")]
QuietOpt = Annotated[bool, typer.Option("--quiet", "-q", help="No progress display.")]
ForceOpt = Annotated[bool, typer.Option("--force", help="Redo the stage even if its artifact is up to date.")]
BackendOpt = Annotated[
    Literal[BACKENDS],
    typer.Option(
        "--backend",
        help="Rasterizer: auto (gsplat on CUDA, else the compiled CPU kernel, else the PyTorch reference), cpu, torch, gsplat.",
    ),
]


class Background(str, Enum):
    black = "black"
    white = "white"


class EvalSplit(str, Enum):
    every8 = "every8"
    none = "none"


class Level(str, Enum):
    auto = "auto"
    max = "max"
    s = "s"
    m = "m"
    l = "l"  # noqa: E741


# The options several commands share, declared once: the same name means the same thing everywhere.
SceneOpt = Annotated[Optional[Path], typer.Option("--scene", help=f"scene.h5 with the posed photos (default DATA/{scene_folder.SCENE}).")]
TestSceneOpt = Annotated[
    Optional[Path],
    typer.Option("--test-scene", help="A second scene.h5 in the same world frame (e.g. imported from held-out photos): all its images are extra test views."),
]
ViewsOpt = Annotated[
    str, typer.Option("--views", help="test (every 8th image, held out of training), train, all, or comma-separated image indices or names.")
]
DownscaleOpt = Annotated[
    Optional[int],
    typer.Option(
        "--downscale",
        min=1,
        help="Image downscale factor, 1 = full resolution. Default: in train, the power of two that brings the longer side to <= 320 px (CPU); "
        "in render, the one the PLY was trained with.",
    ),
]
BackgroundOpt = Annotated[
    Optional[Background], typer.Option("--background", help="Background colour. Default: black in train; in render, the one the PLY was trained with.")
]
EvalSplitOpt = Annotated[EvalSplit, typer.Option("--eval-split", help="every8: every 8th image is held out for evaluation; none: train on all images.")]
SeedOpt = Annotated[int, typer.Option("--seed", min=0, help="Random seed (initialisation, order, splits).")]


def optional_value(choice: Enum | None) -> Any:
    """The value of an Enum option, None when the option was not given."""
    return None if choice is None else choice.value


class _PlainProgress:
    """Progress as plain lines on stderr (not a terminal: CI logs, pipes): start, every 10%, end."""

    def __init__(self) -> None:
        self._last_decile: dict[str, int] = {}

    def __call__(self, task: str, done: int, total: int | None = None, **metrics: Any) -> None:
        decile = 10 if total is None or total <= 0 else min(10, math.floor(10 * done / total))
        if task in self._last_decile and decile == self._last_decile[task] and (total is None or done < total):
            return
        self._last_decile[task] = decile
        extra = " ".join(f"{k}={_fmt(v)}" for k, v in metrics.items())
        count = f"{done}/{total}" if total else f"{done}"
        print(f"{task}: {count} {extra}".rstrip(), file=sys.stderr, flush=True)


class _RichProgress:
    def __init__(self, progress: Any) -> None:
        self._progress = progress
        self._tasks: dict[str, Any] = {}

    def __call__(self, task: str, done: int, total: int | None = None, **metrics: Any) -> None:
        extra = " ".join(f"{k}={_fmt(v)}" for k, v in metrics.items())
        if task not in self._tasks:
            self._tasks[task] = self._progress.add_task(task, total=total, extra=extra)
        self._progress.update(self._tasks[task], completed=done, total=total, extra=extra)


def _fmt(v: Any) -> str:
    if isinstance(v, float):  # non-finite means unknown here, as the JSON's null does
        return f"{v:.4g}" if math.isfinite(v) else "unknown"
    return str(v)


@contextlib.contextmanager
def progress_display(quiet: bool = False) -> Iterator[Progress]:
    """A Progress callback: rich bars on a terminal, plain lines otherwise, nothing with --quiet."""
    if quiet:
        yield lambda task, done, total=None, **metrics: None
        return
    if not sys.stderr.isatty():
        yield _PlainProgress()
        return
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress as RichProgress, TextColumn, TimeElapsedColumn

    with RichProgress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[extra]}"),
        console=Console(stderr=True),
        transient=False,
    ) as bar:
        yield _RichProgress(bar)


def print_view_rows(rows: Sequence[Mapping[str, Any]], columns: Sequence[tuple[str, Callable[[Mapping[str, Any]], str]]]) -> None:
    """A per-view table: the view name padded to the longest, then each column as (header, cell of a row)."""
    width = max(len(str(r["view"])) for r in rows)
    print("  ".join([f"{'view':<{width}}"] + [header for header, _ in columns]))
    for r in rows:
        print("  ".join([f"{str(r['view']):<{width}}"] + [cell(r) for _, cell in columns]))


def print_summary(title: str, summary: Mapping[str, Any], as_json: bool) -> None:
    """Close a command: a short table for people, or one JSON object as the last line of stdout.

    Field names are shared (docs/artifacts.md lists them): `up_to_date` (a boolean: nothing was redone),
    `seconds`, the written artifact under its kind (`scene`, `hcam`, `autoencoder`, `ply`) or `out` for a folder;
    a float that is unknown (NaN) is null in the JSON."""
    if as_json:
        print(json.dumps(_jsonable(summary)), flush=True)
        return
    if summary.get("up_to_date") is True:
        print("up to date (same inputs and options): nothing was redone; use --force to redo")
    print(title)
    width = max((len(k) for k in summary), default=0)
    for key, value in summary.items():
        print(f"  {key.replace('_', ' '):<{width}}  {_fmt(value)}")


def _jsonable(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if hasattr(value, "item") and callable(value.item):  # numpy / torch scalars
        return value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


class Timer:
    """Wall-clock seconds since creation."""

    def __init__(self) -> None:
        self.start = time.perf_counter()

    @property
    def seconds(self) -> float:
        return time.perf_counter() - self.start
