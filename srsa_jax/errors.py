"""One exception type for bad input: the CLI prints its message as one line, without a traceback."""


class SrsaError(Exception):
    """A user-facing error: the message names the thing that is wrong and how to fix it."""
