"""The one exception type for failures caused by the user's input."""


class LangsurfError(Exception):
    """Bad input or a stage run out of order.

    The message names the input and the fix; the CLI prints it as one line on stderr and exits with code 2.
    Any other exception is a bug and keeps its traceback.
    """
