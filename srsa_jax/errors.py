"""One exception type for bad input: the CLI prints its message as one line, without a traceback."""

import sys
from collections.abc import Callable


class SrsaError(Exception):
    """A user-facing error: the message names the thing that is wrong and how to fix it."""


def run_cli(main: Callable[[], int | None], prog: str) -> None:
    """Exit with `main()`'s status; an SrsaError becomes `prog: error: ...` on stderr, status 2."""
    try:
        status = main()
    except SrsaError as err:
        print(f"{prog}: error: {err}", file=sys.stderr)
        sys.exit(2)
    sys.exit(status or 0)
