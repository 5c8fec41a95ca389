"""Every experiment runs end to end at the "test" size (the point-mass world: real learner,
library, transfer matrix, predictor F and retrieval) and writes its table, raw numbers and plot;
artefacts are built once per session (shared with test_adapt and test_continual). Retrieval and
library size run by default; adaptation + ablations, continual and the insertion-env smoke preset
are marked slow."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

import srsa_jax  # noqa: F401  (XLA flags before jax)

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # experiments/ is not installed
from experiments import ablations, adaptation, common, continual, library_size, retrieval


@pytest.fixture(scope="module")
def shared(tmp_path_factory, test_artefacts):
    cache, art = test_artefacts
    out = tmp_path_factory.mktemp("experiments") / "results"
    return cache, out, art


def _report(out, name):
    text = (out / f"{name}.md").read_text()
    assert "NOT paper numbers" in text
    assert (out / f"{name}.png").stat().st_size > 1000
    return text, json.loads((out / f"{name}.json").read_text())


def test_artefacts_are_real(shared):
    _, _, art = shared
    assert art.library.task_ids() == sorted(common.point_mass_angles())
    success = art.matrix.success
    assert success.shape == (4, 4)
    # Specialists solve their own task; a policy for a 160 degree rotation fails at 0 degrees.
    assert np.all(np.diag(success) >= 0.7)
    ids = list(art.matrix.source_ids)
    assert art.matrix.entry("pm-rot000", "pm-rot160") <= 0.2
    assert art.matrix.entry("pm-rot000", "pm-rot020") >= 0.5
    assert ids == list(art.matrix.target_ids)


def test_retrieval(shared):
    cache, out, _ = shared
    retrieval.run("test", out, cache=cache, print_fn=common.quiet)
    text, data = _report(out, "retrieval")
    for method in ("srsa", "geometry", "l2", "oracle"):
        assert f"| {method} |" in text
    oracle = data["scores"]["oracle"]
    for method, by_split in data["scores"].items():
        for split, values in by_split.items():
            assert all(v <= o + 1e-9 for v, o in zip(values, oracle[split], strict=True)), method


@pytest.mark.slow  # ~10 adaptation runs: about 2 minutes of CPU
def test_adaptation_and_ablations(shared):
    cache, out, art = shared
    adaptation.run("test", out, cache=cache, print_fn=common.quiet)
    text, data = _report(out, "adaptation")
    assert "## dense reward" in text and "## sparse reward" in text
    runs = data["runs"]["dense"]
    seeds = art.world.preset.seeds
    tests = len(art.split(0).test)
    assert len(runs["SRSA"]) == len(runs["AutoMate"]) == seeds * tests
    assert all(r["retrieval"]["source_id"] for r in runs["SRSA"])
    assert all(r["retrieval"]["source_id"] is None for r in runs["AutoMate"])
    ablations.run("test", out, cache=cache, print_fn=common.quiet)
    text, data = _report(out, "ablations")
    for variant in ablations.VARIANTS:
        assert f"| {variant} |" in text
    # The ablations reuse the adaptation experiment's SRSA and AutoMate runs.
    assert [r["wall_time_s"] for r in data["runs"]["SRSA"]] == [
        r["wall_time_s"] for r in runs["SRSA"]
    ]


@pytest.mark.slow  # two continual runs with a library transfer matrix: about 1 minute of CPU
def test_continual(shared):
    cache, out, _ = shared
    continual.run("test", out, cache=cache, print_fn=common.quiet)
    text, data = _report(out, "continual")
    assert "SRSA to 0.8" in text and "AutoMate to 0.8" in text
    methods = {r["method"] for res in data["results"]["SRSA"] for r in res["tasks"].values()}
    assert {"geometry", "srsa"} <= methods


def test_library_size_from_its_command_line(shared, capsys):
    cache, out, art = shared
    assert library_size.main(["--preset", "test", "--out", str(out), "--cache", str(cache)]) == 0
    assert "library_size.md" in capsys.readouterr().out
    text, data = _report(out, "library_size")
    assert set(data["values"]) == {str(s) for s in art.world.preset.library_sizes}
    # The retrieved skill's success never beats the best skill of the whole prior set.
    (target,) = art.split(0).test
    best = max(art.matrix.entry(s, target) for s in art.split(0).train)
    assert all(v <= best + 1e-9 for by_target in data["values"].values() for v in by_target[target])


@pytest.mark.slow
def test_smoke_preset_on_the_insertion_env(tmp_path):
    """The real insertion env, procedural smoke tasks (CPU: tens of minutes, compiles)."""
    retrieval.run("smoke", tmp_path / "results", cache=tmp_path / "cache")
    _report(tmp_path / "results", "retrieval")
