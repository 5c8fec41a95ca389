"""Fixtures shared by test files."""

import fcntl
import os

import pytest


@pytest.fixture(scope="session")
def test_artefacts(tmp_path_factory):
    """(cache dir, experiments.common.Artefacts) of the "test" world: the point-mass specialists
    and their transfer matrix. Under pytest-xdist the workers share one cache: the first builds
    it under a lock while the others wait, then they load it (a build is minutes on 2 cores)."""
    from experiments import common

    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # the run's directory above the workers' own
    cache = root / "test-artefacts"
    with open(root / "test-artefacts.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            return cache, common.artefacts("test", cache, print_fn=common.quiet)
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
