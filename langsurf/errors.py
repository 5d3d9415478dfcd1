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
