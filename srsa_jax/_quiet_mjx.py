"""Imports mujoco.mjx without the two lines it prints to stdout when the optional warp backend is
absent ("Failed to import warp: ...", "Failed to import mujoco_warp: ..."). On stdout they corrupt
what a command prints there (`srsa library list --json | jq` failed); this project does not use
warp. Anything else the import prints goes to stderr."""

import contextlib
import importlib.util
import io
import sys

_WARP_LINES = ("Failed to import warp:", "Failed to import mujoco_warp:")


def import_mjx_quietly() -> None:
    if "mujoco.mjx" in sys.modules or importlib.util.find_spec("warp") is not None:
        return
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        import mujoco.mjx  # noqa: F401
    for line in printed.getvalue().splitlines():
        if not line.startswith(_WARP_LINES):
            print(line, file=sys.stderr)
