"""Every experiment runs end to end at the "test" size (the point-mass world: real learner,
library, transfer matrix, predictor F and retrieval) and writes its table, raw numbers and plot;
artefacts are built once per session (shared with test_adapt and test_continual). Retrieval and
library size run by default; adaptation + ablations, continual and the insertion-env smoke preset
are marked slow."""

import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import srsa_jax  # noqa: F401  (XLA flags before jax)

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # experiments/ is not installed
from experiments import (
    ablations,
    adaptation,
    common,
    continual,
    library_size,
    point_mass_world,
    presets,
    reports,
    retrieval,
)
from srsa_jax.adapt import success_series
from srsa_jax.errors import SrsaError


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
    assert art.library.task_ids() == sorted(point_mass_world.point_mass_angles())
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
    retrieval.run("test", out, cache=cache, print_fn=reports.quiet)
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
    adaptation.run("test", out, cache=cache, print_fn=reports.quiet)
    text, data = _report(out, "adaptation-dense")
    assert "## dense reward" in text and data["reward"] == "dense"
    sparse_text, _ = _report(out, "adaptation-sparse")
    assert "## sparse reward" in sparse_text
    runs = data["runs"]["dense"]
    seeds = art.world.preset.seeds
    tests = len(art.split(0).test)
    assert len(runs["SRSA"]) == len(runs["AutoMate"]) == seeds * tests
    assert all(r["retrieval"]["source_id"] for r in runs["SRSA"])
    assert all(r["retrieval"]["source_id"] is None for r in runs["AutoMate"])
    ablations.run("test", out, cache=cache, print_fn=reports.quiet)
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
    continual.run("test", out, cache=cache, print_fn=reports.quiet)
    text, data = _report(out, "continual")
    assert "SRSA to 0.8" in text and "AutoMate to 0.8" in text
    methods = {r["method"] for res in data["results"]["SRSA"] for r in res["tasks"].values()}
    assert {"geometry", "srsa"} <= methods


def test_library_size_from_its_command_line(shared, capsys):
    cache, out, art = shared
    assert library_size.main(["--preset", "test", "--out", str(out), "--cache", str(cache)]) == 0
    assert "library-size.md" in capsys.readouterr().out
    text, data = _report(out, "library-size")
    assert set(data["values"]) == {str(s) for s in art.world.preset.library_sizes}
    # The retrieved skill's success never beats the best skill of the whole prior set.
    (target,) = art.split(0).test
    best = max(art.matrix.entry(s, target) for s in art.split(0).train)
    assert all(v <= best + 1e-9 for by_target in data["values"].values() for v in by_target[target])
    for size, by_target in data["values"].items():  # one target: its mean is the mean over them
        assert data["mean_over_targets"][size] == pytest.approx(np.mean(by_target[target]))
    assert "mean over targets" in text


def test_library_size_plot_draws_each_target_and_their_mean(tmp_path, monkeypatch):
    drawn = {}
    monkeypatch.setattr(reports, "plot", lambda fn, curves, path, **kw: drawn.update(curves, **kw))
    values = {"10": {"a": [0.0, 0.2], "b": [0.4, 0.4]}, "50": {"a": [1.0, 0.6], "b": [0.0, 0.2]}}
    library_size.plot_values(values, ["a", "b"], tmp_path / "p.png", "test")
    assert drawn["a"] == ([10, 50], pytest.approx([0.1, 0.8]))
    assert drawn["mean over targets"] == ([10, 50], pytest.approx([0.25, 0.45]))
    assert drawn["bands"]["b"] == (pytest.approx([0.4, 0.0]), pytest.approx([0.4, 0.2]))
    assert drawn["highlight"] == "mean over targets"


@pytest.mark.slow
def test_smoke_preset_on_the_insertion_env(tmp_path):
    """The real insertion env, procedural smoke tasks (CPU: tens of minutes, compiles)."""
    retrieval.run("smoke", tmp_path / "results", cache=tmp_path / "cache")
    _report(tmp_path / "results", "retrieval")


def _known_answer_world(n: int = 30, seed: int = 0):
    """Tasks on a circle: a skill transfers by the angle between tasks, while each feature
    vector is dominated by a nuisance unrelated to transfer (as mesh scale can be)."""
    from srsa_jax.features.data import TransferMatrix
    from srsa_jax.features.record import TaskFeatures

    rng = np.random.default_rng(seed)
    theta = rng.uniform(0, 2 * np.pi, n)
    gap = np.abs(np.angle(np.exp(1j * (theta[:, None] - theta[None, :]))))
    success = np.exp(-((gap / 0.6) ** 2)).astype(np.float32)
    ids = [f"t{k:02d}" for k in range(n)]
    matrix = TransferMatrix(success, np.full((n, n), 100, np.float32), tuple(ids), tuple(ids))
    signal = np.stack([np.cos(theta), np.sin(theta)], 1) @ rng.normal(size=(2, 160))
    vectors = (signal + 4.0 * rng.normal(size=(n, 4)) @ rng.normal(size=(4, 160))).astype(
        np.float32
    )
    records = {
        t: TaskFeatures(t, v[:96], v[96:128], v[128:], v[None, :16], v[None, :8])
        for t, v in zip(ids, vectors, strict=True)
    }
    return ids, matrix, vectors, records


def _fit_known_answer(ids, matrix, vectors, records, train):
    import jax
    import jax.numpy as jnp

    from srsa_jax.features import predictor
    from srsa_jax.retrieval import TrainedPredictor

    pairs = predictor.make_pairs(matrix, ids, list(train), sources=list(train))
    cfg = predictor.default_config()
    cfg.update(epochs=300, batch_size=128, steps_per_log=100, learning_rate=3e-3)
    base = jnp.asarray(vectors / vectors.std())

    def feature_fn(params, key):
        return base * params["scale"] + 0.02 * jax.random.normal(key, base.shape)

    result = predictor.train_predictor(pairs, feature_fn, {"scale": jnp.ones(())}, cfg)
    params = predictor.seed_params(result.params, 0)
    samples = np.asarray(base)[:, None] * float(params["encoders"]["scale"])
    with_samples = {t: r.with_srsa_samples(samples[k]) for k, (t, r) in enumerate(records.items())}
    return TrainedPredictor(params["predictor"], cfg.hidden), with_samples


def test_srsa_retrieval_beats_random_and_l2_on_a_known_answer():
    """F learns that transfer follows the angle and not the nuisance that L2 distance follows."""
    from srsa_jax import retrieval
    from srsa_jax.features.data import split_tasks

    ids, matrix, vectors, records = _known_answer_world()
    means = {"srsa": [], "l2": [], "random": [], "oracle": []}
    for seed in range(3):
        split = split_tasks(ids, 0.2, seed)
        predictor, with_samples = _fit_known_answer(ids, matrix, vectors, records, split.train)
        for method in ("srsa", "l2", retrieval.RANDOM):
            evaluation = retrieval.evaluate_retrieval(
                method, matrix, split, with_samples, predictor=predictor
            )
            means[method].append(evaluation.mean_success)
        means["oracle"].append(evaluation.mean_oracle)
    srsa, l2, rand, oracle = (float(np.mean(means[k])) for k in ("srsa", "l2", "random", "oracle"))
    assert srsa > rand + 0.2, means
    assert srsa > l2 + 0.15, means
    assert srsa > 0.6 * oracle, means


def test_srsa_adaptation_beats_scratch_at_equal_epochs(shared, tmp_path):
    """The adaptation grid (one population) on the 0-degree point mass, sparse reward: the
    retrieved 20-degree skill fine-tuned with SIL is ahead of PPO from scratch at every epoch.
    Its library lacks the retrieved skill (a machine without the study's library): the grid
    trains it first."""
    from srsa_jax.library import SkillLibrary

    _, _, full = shared
    library = SkillLibrary(tmp_path / "library")
    for task_id in ("pm-rot070", "pm-rot160"):
        entry = full.library.get(task_id)
        library.add(task_id, entry.checkpoint_path, dict(entry.meta))
    art = common.Artefacts(full.world, library, full.matrix)
    fixed = art.world.preset.test_tasks
    art.world.preset.test_tasks = ("pm-rot000",)
    out, cfg = tmp_path / "results", art.world.preset
    try:
        runs = adaptation.grid_runs(
            art,
            rewards=("sparse",),
            seeds=(0,),
            print_fn=reports.quiet,
            on_reward=lambda reward, runs: adaptation.write_reward_report(
                art, reward, runs, out, grid=True
            ),
        )
        # a later process takes the finished grid from its report, training nothing
        identity = adaptation.grid_identity(art)
        assert identity == {
            "preset": cfg.preset,
            "test_tasks": ["pm-rot000"],
            "seeds": cfg.seeds,
            "epochs": cfg.epochs,
        }
        done = adaptation.finished_report(out, "sparse", identity)
        assert adaptation.grid_runs(art, rewards=("sparse",), done=done) == done
        assert not adaptation.finished_report(out, "sparse", {**identity, "seeds": 9, "epochs": 1})
    finally:
        art.world.preset.test_tasks = fixed
    assert [r.to_json() for r in done["sparse"]["SRSA"]] == [
        r.to_json() for r in runs["sparse"]["SRSA"]
    ]
    assert library.task_ids() == ["pm-rot020", "pm-rot070", "pm-rot160"]
    by_variant = runs["sparse"]
    assert set(by_variant) == {"SRSA", "SRSA-noSIL", "SRSA-noRetr", "AutoMate"}
    (srsa,), (scratch,) = by_variant["SRSA"], by_variant["AutoMate"]
    assert srsa.source_id == "pm-rot020" and scratch.source_id is None
    assert srsa.zero_shot_success >= 0.5
    srsa_curve, scratch_curve = (
        dict(zip(*success_series(r.curve), strict=True)) for r in (srsa, scratch)
    )
    assert srsa_curve.keys() == scratch_curve.keys() and len(srsa_curve) >= 4
    late = sorted(srsa_curve)[len(srsa_curve) // 2 :]
    assert np.mean([srsa_curve[e] for e in late]) > np.mean([scratch_curve[e] for e in late]) + 0.3


def test_study_stages_skip_when_done_and_splits_are_checked(shared, tmp_path):
    from experiments import study
    from srsa_jax.errors import SrsaError

    cache, _, _ = shared
    out = tmp_path / "results"
    record = study.run_stage("retrieval", "test", cache, out, minutes=5, print_fn=reports.quiet)
    assert record["stage"] == "retrieval" and record["commit"]
    data = json.loads((out / "retrieval.json").read_text())
    assert {"card", "commit", "date"} <= set(data) and data["preset"] == "test"
    assert {"srsa+success", "random", "oracle"} <= set(data["scores"])
    assert study.run_stage("retrieval", "test", cache, out, print_fn=reports.quiet) == {
        "skipped": True
    }
    common.set_budget(-1)
    try:
        with pytest.raises(common.Unfinished, match="rerun"):
            common.check_time("fits")
    finally:
        common.set_budget(None)
    assert presets.fixed_test_tasks("pm-rot070", ["pm-rot000", "pm-rot070"], "test") == (
        "pm-rot070",
    )
    with pytest.raises(SrsaError, match="--split 'nope'"):
        presets.fixed_test_tasks("nope", ["pm-rot000", "pm-rot070"], "test")
    with pytest.raises(SrsaError, match="--preset full"):
        presets.fixed_test_tasks("paper", ["pm-rot000"], "test")


def test_study_matrix_in_shards_of_the_skills_at_hand_equals_the_whole_matrix(
    shared, tmp_path, capsys
):
    """A work folder holding half the library gets those rows as a shard and an Unfinished run
    (saying what it builds and compiles, then its progress a chunk); once the other half is
    unpacked the shards merge into the matrix the whole library gives."""
    from experiments import study
    from srsa_jax.features.data import load_transfer_matrix
    from srsa_jax.library import SkillLibrary

    _, _, art = shared
    ids = sorted(art.library.task_ids())
    work, library = tmp_path / "work", SkillLibrary(tmp_path / "work" / "library")

    def add(task_ids):
        for task_id in task_ids:
            entry = art.library.get(task_id)
            library.add(task_id, entry.checkpoint_path, dict(entry.meta), overwrite=True)

    add(ids[:2])
    assert study.run_stage("matrix", "test", work, tmp_path / "r", print_fn=reports.quiet) is None
    assert not (work / "stages" / "matrix.json").exists()
    said = capsys.readouterr().out
    assert "first chunk compiles" in said and f"pairs {2 * len(ids)}/{2 * len(ids)}" in said
    add(ids[2:])
    record = study.run_stage("matrix", "test", work, tmp_path / "r", print_fn=reports.quiet)
    assert record["pairs"] == len(ids) ** 2
    merged = load_transfer_matrix(work / "transfer" / "transfer_matrix.npz")
    assert (
        sorted(merged.source_ids) == ids
        and len(list((work / "transfer" / "shards").iterdir())) == 2
    )
    for source in ids:
        for target in ids:
            assert merged.entry(source, target) == art.matrix.entry(source, target), (
                source,
                target,
            )
    # A finished matrix copied to a machine without the library is recorded, not recomputed.
    elsewhere = tmp_path / "elsewhere"
    shutil.copytree(work / "transfer", elsewhere / "transfer", ignore=shutil.ignore_patterns("sh*"))
    record = study.run_stage("matrix", "test", elsewhere, tmp_path / "r2", print_fn=reports.quiet)
    assert record["pairs"] == len(ids) ** 2
    saved = json.loads((tmp_path / "r2" / "transfer_matrix.json").read_text())
    assert saved["sources"] == len(ids) and saved["preset"] == "test"
    assert (tmp_path / "r2" / "transfer_matrix.npz").is_file()
    # An empty work folder takes the recorded copy (from git) as it is, the record unchanged.
    written = (tmp_path / "r2" / "transfer_matrix.md").read_text()
    record = study.run_stage("matrix", "test", tmp_path / "w3", tmp_path / "r2", print_fn=print)
    assert record["from"] == str(tmp_path / "r2" / "transfer_matrix.npz")
    taken = load_transfer_matrix(tmp_path / "w3" / "transfer" / "transfer_matrix.npz")
    assert np.array_equal(taken.success, merged.success)
    assert (tmp_path / "r2" / "transfer_matrix.md").read_text() == written


def test_matrix_report_summarises_own_off_diagonal_and_friction_blocks():
    from experiments import matrix_report
    from srsa_jax.features.data import TransferMatrix

    ids = ("a-c0.50-f0.5", "b-c0.50-f0.5", "c-c0.10-f10")
    success = np.array([[0.9, 0.6, 0.0], [0.2, 1.0, 0.1], [0.0, 0.4, 0.3]])
    matrix = TransferMatrix(success, np.full((3, 3), 100.0), ids, ids)
    info = matrix_report.summary(matrix)
    assert info["own_success_mean"] == pytest.approx((0.9 + 1.0 + 0.3) / 3)
    assert info["off_diagonal_mean"] == pytest.approx((0.6 + 0.0 + 0.2 + 0.1 + 0.0 + 0.4) / 6)
    assert info["best_other_source"]["c-c0.10-f10"] == ["b-c0.50-f0.5", 0.1]
    assert info["best_other_source"]["b-c0.50-f0.5"] == ["a-c0.50-f0.5", 0.6]
    blocks = matrix_report.friction_blocks(matrix)
    assert blocks["0.5"]["0.5"] == pytest.approx(0.4) and blocks["10"]["0.5"] == pytest.approx(0.2)
    assert blocks["0.5"]["10"] == pytest.approx(0.05)


def test_study_stages_parse_in_the_study_order():
    from experiments import study
    from srsa_jax.errors import SrsaError

    assert study.parse_stages("all") == list(study.STAGES)
    assert study.parse_stages("matrix, library") == ["library", "matrix"]
    with pytest.raises(SrsaError, match="unknown stage matrx"):
        study.parse_stages("library,matrx")


def test_a_stage_after_another_process_s_stage_waits_for_its_marker(tmp_path):
    import threading

    from experiments import study

    said = []
    assert not study.wait_for_stage(tmp_path, "matrix", time.time() + 0.3, said.append, 0.05)
    assert "another process runs it" in said[0]
    marker = tmp_path / "stages" / "matrix.json"
    marker.parent.mkdir()
    writer = threading.Timer(0.2, marker.write_text, args=("{}",))
    writer.start()
    started = time.time()
    assert study.wait_for_stage(tmp_path, "matrix", None, said.append, 0.05)
    assert time.time() - started >= 0.15
    writer.join()


def test_a_second_lane_waits_only_for_the_stages_it_reads():
    from experiments import study

    # features beside library,matrix start at once; fits and what follows wait for the matrix
    assert not study.needs("features", "matrix") and not study.needs("features", "library")
    assert study.needs("fits", "matrix") and study.needs("library_size", "matrix")
    assert study.needs("retrieval", "library")  # through the matrix
    assert not study.needs("continual", "matrix")
    for stage, deps in study.NEEDS.items():
        assert all(study.STAGES.index(d) < study.STAGES.index(stage) for d in deps), stage


def test_a_report_names_the_experiments_command_this_process_runs(tmp_path, monkeypatch):
    study_py = str(Path(reports.__file__).with_name("study.py"))
    argv = [study_py, "--preset", "test", "--stage", "retrieval", "--work", "my work"]
    monkeypatch.setattr(sys, "argv", argv)
    reports.write_report(tmp_path, "r", "R", "test", ["x"], {})
    expected = "python -m experiments.study --preset test --stage retrieval --work 'my work'"
    assert json.loads((tmp_path / "r.json").read_text())["command"] == expected
    assert f"`{expected}`" in (tmp_path / "r.md").read_text()
    # this machine's folders under the working directory read as the user would type them
    monkeypatch.chdir(tmp_path)
    here = str(tmp_path / "runs" / "study")
    monkeypatch.setattr(sys, "argv", [study_py, "--work", here, f"--out={here}/r", "--x", "/opt"])
    reports.write_report(tmp_path, "r", "R", "test", ["x"], {})
    command = json.loads((tmp_path / "r.json").read_text())["command"]
    assert command == "python -m experiments.study --work runs/study --out=runs/study/r --x /opt"
    monkeypatch.setattr(sys, "argv", ["/usr/bin/pytest", "-q"])
    reports.write_report(tmp_path, "r", "R", "test", ["x"], {}, command="make it")
    assert json.loads((tmp_path / "r.json").read_text())["command"] == "make it"


def test_adaptation_table_has_the_curve_epochs_and_the_final_deterministic_eval():
    from types import SimpleNamespace

    def run(task, seed, train, final):
        curve = [{"epoch": e, "train_success": v} for e, v in zip((50, 100), train, strict=True)]
        return SimpleNamespace(
            target_id=task, seed=seed, curve=curve, epochs=100, final_eval_success=final
        )

    runs = {"SRSA": [run("a", 0, (0.2, 0.4), 0.5), run("a", 1, (0.4, 0.6), 0.7)]}
    table = adaptation.success_table(runs, ["a"], (50, 100), "train_success")
    rows = [line.split(" | ") for line in table.splitlines()[2:]]
    assert [r[1] for r in rows] == ["50", "100", "100 (deterministic eval)"]
    assert rows[0][2] == reports.mean_std([0.2, 0.4]) and rows[2][2] == reports.mean_std([0.5, 0.7])


def test_study_set_overrides_a_preset_size_and_refuses_unknown_keys():
    from experiments import presets

    try:
        assert presets.set_overrides(["transfer_episodes=50"]) == {"transfer_episodes": 50}
        assert presets.preset_config("procedural").transfer_episodes == 50
        assert presets.preset_config("full").transfer_episodes == 50
        with pytest.raises(SrsaError, match="needs a value of type int"):
            presets.set_overrides(["transfer_episodes=many"])
        with pytest.raises(SrsaError, match="KEY one of"):
            presets.set_overrides(["episodes=5"])
        with pytest.raises(SrsaError, match="cannot be set"):
            presets.set_overrides(["library_sizes=5"])
    finally:
        presets.set_overrides([])
    assert presets.preset_config("procedural").transfer_episodes == 100


def test_continual_batches_caps_the_batches_of_a_run():
    """--set continual_batches=N: a run adds N batches after its initial library, and every
    strategy's run plans the same tasks."""
    from types import SimpleNamespace

    from experiments import presets
    from srsa_jax import continual as continual_lib

    ids = [f"t{i:03d}" for i in range(117)]

    def plan(strategy):
        world = SimpleNamespace(
            preset=presets.preset_config("procedural"),
            adapt_config=lambda **_: common.adaptation.default_config(),
        )
        config = continual.continual_config(world, strategy, 0)
        return continual_lib.plan_batches(ids, config)

    try:
        presets.set_overrides(["continual_batches=4"])
        plans = [plan("srsa"), plan("automate")]
    finally:
        presets.set_overrides([])
    for capped in plans:
        assert len(capped.initial) == 17 and [len(b) for b in capped.batches] == [10] * 4
    assert plans[0].batches == plans[1].batches
    assert len(plan("srsa").batches) == 10  # the preset's own setting: every batch


def test_record_cache_encodes_again_when_the_encoders_config_changes(tmp_path):
    from ml_collections import ConfigDict

    from experiments import stored
    from srsa_jax.features import store
    from srsa_jax.features.record import TaskFeatures
    from srsa_jax.io import atomic_write_json

    encoded = []

    class Space:
        def records(self, ids):
            encoded.extend(ids)
            z = np.zeros(2, np.float32)
            return {t: TaskFeatures(t, z, z, z, z[None], z[None]) for t in ids}

    def describe(config, encoders_id):
        atomic_write_json(
            tmp_path / "features" / store.DESCRIPTION_FILE,
            {"encoders_id": encoders_id, "config": config.to_dict()},
        )

    config = ConfigDict({"epochs": 5, "sizes": (32, 32)})
    describe(config, "first")
    cache = stored.RecordCache(Space, tmp_path / "records", tmp_path / "features", config)
    assert cache.encoders_id() == "first"
    cache.records(["a", "b"])
    cache.records(["a", "b"])
    assert encoded == ["a", "b"]  # the second call reads the files
    changed = ConfigDict({"epochs": 6, "sizes": (32, 32)})
    stale = stored.RecordCache(Space, tmp_path / "records", tmp_path / "features", changed)
    assert stale.encoders_id() == ""  # the saved encoders are of the old config
    describe(changed, "second")  # what the space's training would write
    stale.records(["a"])
    assert encoded == ["a", "b", "a"]


def test_retrieval_names_the_card_that_measured_its_matrix(tmp_path):
    from experiments import retrieval

    assert retrieval.matrix_provenance(tmp_path) is None
    record = {"card": "NVIDIA H100 80GB HBM3", "commit": "abc", "date": "2026-12-24", "sources": 3}
    (tmp_path / "transfer_matrix.json").write_text(json.dumps(record))
    assert retrieval.matrix_provenance(tmp_path) == {
        "card": "NVIDIA H100 80GB HBM3",
        "commit": "abc",
        "date": "2026-12-24",
    }


def test_continual_saved_reports_the_batches_every_run_has_done(tmp_path, capsys):
    """--saved reads the runs' state.json files: the table covers the batches every run has
    done (a batch only the baseline finished stays out of the "all" row), and a state written
    with other settings, broken, or none, is a one-line error."""
    from srsa_jax import continual as continual_lib
    from srsa_jax.io import atomic_write_json

    world = common.make_world("test", tmp_path / "cache")
    specs = continual._specs(world)

    def record(task_id, batch, to_08):
        return {"task_id": task_id, "batch": batch, "epochs": 10, "epochs_to": {"0.8": to_08}}

    def write(done_by, identity_of=continual_lib.identity_of):
        for name, cfg, work, plan in specs:
            done = done_by[name]
            tasks = {t: record(t, 0, None) for t in plan.initial}
            for number, batch in enumerate(plan.batches[:done], 1):
                for t in batch:
                    tasks[t] = record(t, number, 3.0 if name == "SRSA" else (9.0, None)[number - 1])
            state = {
                "identity": identity_of(world.task_ids, cfg),
                "tasks": tasks,
                "batches_done": done,
            }
            atomic_write_json(work / continual_lib.STATE_FILE, state)

    with pytest.raises(SrsaError, match="run the continual stage first"):
        continual.run("test", tmp_path / "out", cache=tmp_path / "cache", saved=True)
    write({"SRSA": 1, "AutoMate": 2})
    out = tmp_path / "out"
    argv = ["--preset", "test", "--cache", str(tmp_path / "cache"), "--out", str(out), "--saved"]
    assert continual.main(argv) == 0
    assert "continual.md" in capsys.readouterr().out
    text, data = _report(out, "continual")
    assert data["batches_reported"] == 1 and data["batches_planned"] == len(specs[0][3].batches)
    rows = {line.split("|")[1].strip(): line for line in text.splitlines() if line.startswith("|")}
    assert "2" not in rows and "covers the 1 that every run has done" in text
    srsa_08, automate_08 = (c.strip() for c in rows["all"].split("|")[-3:-1])
    assert srsa_08.startswith("3.0") and automate_08.startswith("9.0")  # not 9.5 with batch 2
    try:  # under a lower cap the same states are finished runs: the cap's batches only
        presets.set_overrides(["continual_batches=1"])
        specs = continual._specs(world)
        write({"SRSA": 2, "AutoMate": 2})
        continual.run("test", out, cache=tmp_path / "cache", saved=True)
    finally:
        presets.set_overrides([])
    data = json.loads((out / "continual.json").read_text())
    assert data["batches_reported"] == data["batches_planned"] == 1
    assert "every run has done" not in (out / "continual.md").read_text()
    _, _, broken, _ = specs[0]
    atomic_write_json(broken / continual_lib.STATE_FILE, {"batches_done": 1})
    with pytest.raises(SrsaError, match=r"state\.json is corrupt or incomplete \(no identity"):
        continual.run("test", out, cache=tmp_path / "cache", saved=True)
    write({"SRSA": 1, "AutoMate": 1}, identity_of=lambda ids, cfg: {"tasks": list(ids)[:1]})
    with pytest.raises(SrsaError, match="--set of the run that wrote it"):
        continual.run("test", out, cache=tmp_path / "cache", saved=True)
