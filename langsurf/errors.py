"""The exception types that reach the user, and the one way to list what went wrong."""

from collections.abc import Sequence


class LangsurfError(Exception):
    """Bad input or a stage run out of order.

    The message names the input and the fix; the CLI prints it as one line on stderr and exits with code 2.
    Any other exception is a bug and keeps its traceback.
    """


class Interrupted(Exception):
    """Ctrl-C (SIGINT) or SIGTERM stopped a long command after it kept what it could.

    The message says what was kept and how to continue; the CLI prints it on stderr and exits with code 130.
    """


def listing(items: Sequence[str], shown: int = 3) -> str:
    """The first `shown` items joined by commas, then "and N more": "a, b, c and 4 more"."""
    more = f" and {len(items) - shown} more" if len(items) > shown else ""
    return ", ".join(items[:shown]) + more


def check_range(option: str, value: float | None, low: float | None = None, high: float | None = None, *, above: bool = False) -> None:
    """Raise a LangsurfError naming `option` unless `value` is None or a finite number in [low, high]
    ((low, high] with `above`). Config dataclasses call it, so Python callers get the CLI's checks."""
    if value is None:
        return
    if value != value or value in (float("inf"), float("-inf")):
        raise LangsurfError(f"{option} {value}: must be a finite number")
    too_low = low is not None and (value <= low if above else value < low)
    if too_low or (high is not None and value > high):
        lo = "" if low is None else (f"> {low}" if above else f">= {low}")
        hi = "" if high is None else f"<= {high}"
        raise LangsurfError(f"{option} {value}: must be {' and '.join(p for p in (lo, hi) if p)}")
