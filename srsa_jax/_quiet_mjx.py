"""Drops the two lines mujoco.mjx prints to stdout when its optional warp backend is absent
("Failed to import warp: ...", "Failed to import mujoco_warp: ..."). On stdout they corrupt what a
command prints there (`srsa library list --json | jq` failed); this project does not use warp.

An import hook, so that it costs nothing until something imports mujoco.mjx (which then runs
mujoco.mjx.warp's body with stdout captured); anything else that body prints goes to stderr.
"""

import contextlib
import importlib.abc
import io
import sys

WARP_MODULE = "mujoco.mjx.warp"
_WARP_LINES = ("Failed to import warp:", "Failed to import mujoco_warp:")


class _QuietLoader(importlib.abc.Loader):
    def __init__(self, inner):
        self._inner = inner

    def create_module(self, spec):
        return self._inner.create_module(spec)

    def exec_module(self, module):
        printed = io.StringIO()
        try:
            with contextlib.redirect_stdout(printed):
                self._inner.exec_module(module)
        finally:
            for line in printed.getvalue().splitlines():
                if not line.startswith(_WARP_LINES):
                    print(line, file=sys.stderr)

    def __getattr__(self, name):  # resource readers and the like: the real loader's
        return getattr(self._inner, name)


class _QuietWarpFinder(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name != WARP_MODULE:
            return None
        for finder in sys.meta_path:
            if finder is self or not hasattr(finder, "find_spec"):
                continue
            spec = finder.find_spec(name, path, target)
            if spec is not None:
                if spec.loader is not None:
                    spec.loader = _QuietLoader(spec.loader)
                return spec
        return None


def install() -> None:
    """Puts the hook first on sys.meta_path (once)."""
    if not any(isinstance(f, _QuietWarpFinder) for f in sys.meta_path):
        sys.meta_path.insert(0, _QuietWarpFinder())
