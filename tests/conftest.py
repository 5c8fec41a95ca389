"""Fixtures shared by test files."""

import fcntl
import os

import pytest

# the env tests' shared world: its module-scoped fixtures (env, wrapped, start, pushed_down)
pytest_plugins = ("env_world",)

# the tests' own compilation cache (below) stays in place when they call a command's main()
os.environ.setdefault("SRSA_XLA_CACHE", "off")
# The suite is compile-bound on CPU: without LLVM's optimisations XLA compiles the MJX and
# learner programs much faster, and at the tests' small batches they run about as fast. Set
# before jax starts a backend; the tests' subprocesses inherit it. Users' runs keep XLA's
# default.
_O0 = "--xla_backend_optimization_level=0"
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_O0}".strip()


@pytest.fixture(scope="session", autouse=True)
def _compilation_cache(tmp_path_factory):
    """A persistent XLA compilation cache for the run, one per pytest-xdist worker (JAX's cache
    files are written unlocked, so two processes never share one). Tests build some programs
    again: a fine-tuning run and its from-scratch baseline on one point-mass task compile the
    same ~17-s training iteration (another task's is another program: its rotation is a
    constant of it). In test_adapt.py and test_continual.py together: 228 s -> 180 s."""
    import jax

    jax.config.update("jax_compilation_cache_dir", str(tmp_path_factory.getbasetemp() / "xla"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    yield
    jax.config.update("jax_compilation_cache_dir", None)


@pytest.fixture(scope="session")
def test_artefacts(tmp_path_factory):
    """(cache dir, experiments.common.Artefacts) of the "test" world: the point-mass specialists
    and their transfer matrix. Under pytest-xdist the workers share one cache: the first builds
    it under a lock while the others wait, then they load it (a build is minutes on 2 cores)."""
    from experiments import common, reports

    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # the run's directory above the workers' own
    cache = root / "test-artefacts"
    with open(root / "test-artefacts.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            return cache, common.artefacts("test", cache, print_fn=reports.quiet)
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
