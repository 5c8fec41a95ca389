"""Continual learning (Algorithm 2): the batch plan, the retrieval schedule, and a run on the
point-mass world that is interrupted after batch 1 and resumed without retraining batch 1, with
geometry retrieval first and F on the library's own transfer matrix once the library is big
enough."""

import json
import sys
from pathlib import Path

import pytest

import srsa_jax  # noqa: F401  (XLA flags before jax)

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # experiments/ is not installed
from experiments import reports
from srsa_jax import continual, continual_run
from srsa_jax.errors import SrsaError
from srsa_jax.library import SkillLibrary

IDS = ["pm-rot000", "pm-rot020", "pm-rot070", "pm-rot160"]


def test_plan_batches_by_hand():
    cfg = continual.default_config()
    cfg.initial, cfg.batch, cfg.order_seed = 2, 2, -1
    ids = [f"t{i}" for i in range(7)]
    plan = continual.plan_batches(ids, cfg)
    assert plan.initial == ["t0", "t1"]
    assert plan.batches == [["t2", "t3"], ["t4", "t5"], ["t6"]]
    cfg.order_seed = 3
    shuffled = continual.plan_batches(ids, cfg)
    assert (
        sorted(shuffled.order) == ids and shuffled.order == continual.plan_batches(ids, cfg).order
    )
    cfg.initial = 7
    with pytest.raises(SrsaError, match="leave none"):
        continual.plan_batches(ids, cfg)


def test_a_run_under_a_lower_batch_cap_is_the_same_run():
    """continual_batches only says how far a run goes: its batches under a cap are a prefix of
    those under a higher one, so a state written under either is the same run; any other
    setting is another run."""
    cfg = continual.default_config()
    cfg.initial, cfg.batch, cfg.order_seed = 2, 2, 1
    ids = [f"t{i}" for i in range(9)]
    cfg.max_batches = 3
    stored = json.loads(json.dumps(continual.identity_of(ids, cfg)))
    stored["config"]["max_batches"] = 3  # as states wrote it before the cap left the identity
    three = continual.plan_batches(ids, cfg)
    cfg.max_batches = 2
    assert continual.same_run(stored, continual.identity_of(ids, cfg))
    assert continual.plan_batches(ids, cfg).batches == three.batches[:2]
    cfg.batch = 3
    assert not continual.same_run(stored, continual.identity_of(ids, cfg))
    assert not continual.same_run(None, continual.identity_of(ids, cfg))


def test_retrieval_schedule():
    cfg = continual.default_config()
    assert continual.method_for(cfg, 39) == "geometry"
    assert continual.method_for(cfg, 40) == "srsa"
    cfg.strategy = "automate"
    assert continual.method_for(cfg, 90) == "none"
    tuned = continual.adapt_config_for(cfg, "none")
    assert tuned.from_scratch and not tuned.sil
    assert not continual.initial_config(cfg).sil


class Interrupted(Exception):
    pass


def test_resumes_between_batches(tmp_path, test_artefacts):
    _, art = test_artefacts
    world = art.world
    cfg = continual.default_config()
    cfg.initial, cfg.batch, cfg.order_seed = 2, 1, -1
    cfg.geometry_until = 3  # batch 1 (library of 2): geometry; batch 2 (library of 3): F
    cfg.adapt = world.adapt_config(epochs=4)  # what is asserted is the bookkeeping, not success
    cfg.transfer.update(episodes=16, chunk_size=1024)
    work = tmp_path / "continual"
    library = SkillLibrary(work / "library")
    for task_id in IDS[:2]:  # the initial library: the shared specialists
        entry = art.library.get(task_id)
        library.add(task_id, entry.checkpoint_path, dict(entry.meta))

    def run(**kwargs):
        return continual_run.run_continual(
            IDS,
            work,
            cfg,
            library=library,
            features=world.features(),
            env_factory=lambda ids: world.env(ids, "dense"),
            print_fn=reports.quiet,
            **kwargs,
        )

    paused = run(stop_after_batches=1, time_limit_s=1e-6)  # saved after an iteration
    assert paused.batches_done == 0 and "pm-rot070" not in paused.tasks
    first = run(stop_after_batches=1)
    assert first.batches_done == 1
    assert first.trained_now == ["pm-rot070"]
    assert first.tasks["pm-rot000"]["method"] == "given"
    batch1 = first.tasks["pm-rot070"]
    assert batch1["batch"] == 1 and batch1["method"] == "geometry"
    assert batch1["source_id"] in ("pm-rot000", "pm-rot020")
    assert set(batch1["epochs_to"]) == {"0.5", "0.6", "0.7", "0.8"}
    state = json.loads((work / continual.STATE_FILE).read_text())
    assert state["batches_done"] == 1 and "pm-rot160" not in state["tasks"]

    # the state alone on another machine, with a library of the initial skills only: refused
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / continual.STATE_FILE).write_text((work / continual.STATE_FILE).read_text())
    bare = SkillLibrary(elsewhere / "library")
    for task_id in IDS[:2]:
        bare.add(task_id, art.library.get(task_id).checkpoint_path, {})
    with pytest.raises(SrsaError, match=r"its library lacks 1 skills it trained \(pm-rot070"):
        continual_run.run_continual(IDS, elsewhere, cfg, library=bare, print_fn=reports.quiet)

    second = run()
    assert second.trained_now == ["pm-rot160"], "batch 1 and the initial skills are not retrained"
    assert second.batches_done == 2
    assert second.tasks["pm-rot070"] == batch1
    last = second.tasks["pm-rot160"]
    assert last["method"] == "srsa" and last["library_size"] == 3
    # F was trained on the library's own 3 x 3 transfer matrix, measured once.
    assert list((work / "matrix").glob("*/transfer_matrix.npz"))
    assert sorted(second.plan.initial) == ["pm-rot000", "pm-rot020"]
    summary = continual.summarize(second, cfg.thresholds)
    assert set(summary) == {1, 2} and summary[2]["0.8"]["tasks"] == 1

    # A third call finds everything done.
    assert run().trained_now == []
    # Another configuration in the same work dir is refused.
    cfg.batch = 2
    with pytest.raises(SrsaError, match="other tasks or settings"):
        run()


@pytest.mark.slow  # the runs-together test trains AutoMate's batches 1-2 as one population too
def test_automate_strategy_trains_every_batch_as_one_population(tmp_path, test_artefacts):
    _, art = test_artefacts
    world = art.world
    cfg = continual.default_config()
    cfg.initial, cfg.batch, cfg.order_seed, cfg.strategy = 2, 1, -1, "automate"
    cfg.adapt = world.adapt_config(epochs=4)
    work = tmp_path / "automate"
    library = SkillLibrary(work / "library")
    for task_id in IDS[:2]:
        entry = art.library.get(task_id)
        library.add(task_id, entry.checkpoint_path, dict(entry.meta))
    result = continual_run.run_continual(
        IDS,
        work,
        cfg,
        library=library,
        env_factory=lambda ids: world.env(ids, "dense"),
        print_fn=reports.quiet,
    )
    assert result.batches_done == 2 and sorted(result.trained_now) == ["pm-rot070", "pm-rot160"]
    assert [p.name for p in (work / "runs").iterdir()] == ["b01-02"]
    records = [result.tasks[t] for t in ("pm-rot070", "pm-rot160")]
    assert [(r["batch"], r["library_size"], r["method"]) for r in records] == [
        (1, 2, "none"),
        (2, 3, "none"),
    ]
    assert {"pm-rot070", "pm-rot160"} <= set(library.task_ids())
    assert set(continual.summarize(result, cfg.thresholds)) == {1, 2}


def test_runs_train_together_and_share_their_scratch_cells(tmp_path, test_artefacts):
    _, art = test_artefacts
    world = art.world

    def make(name, strategy):
        cfg = continual.default_config()
        cfg.initial, cfg.batch, cfg.order_seed, cfg.strategy = 2, 1, -1, strategy
        cfg.geometry_until = 10  # geometry retrieval throughout: no F to fit
        cfg.adapt = world.adapt_config(epochs=4)
        library = SkillLibrary(tmp_path / name / "library")
        for task_id in set(IDS[:2]) - set(library.task_ids()):
            entry = art.library.get(task_id)
            library.add(task_id, entry.checkpoint_path, dict(entry.meta))
        return continual_run.ContinualRun(
            IDS,
            tmp_path / name,
            cfg,
            library=library,
            features=world.features(),
            env_factory=lambda ids: world.env(world.task_ids, "dense"),
            name=name,
            print_fn=reports.quiet,
        )

    runs = [make("srsa", "srsa"), make("automate-a", "automate"), make("automate-b", "automate")]
    together = tmp_path / "together"
    srsa, auto_a, auto_b = continual_run.run_together(runs, together_dir=together)
    assert srsa.batches_done == auto_a.batches_done == auto_b.batches_done == 2
    # step 1: srsa's batch 1 beside both automate runs' batches 1-2, which are the same
    # from-scratch cells and train once: 1 + 2 members
    (first,) = together.iterdir()
    members = sorted(p.name for p in (first / "members").iterdir())
    assert len(members) == 3 and sum(".automate." in m for m in members) == 2
    assert (
        auto_a.tasks["pm-rot160"]["final_eval_success"]
        == (auto_b.tasks["pm-rot160"]["final_eval_success"])
    )
    # step 2: srsa's batch 2 alone, in its own work folder
    assert [p.name for p in (tmp_path / "srsa" / "runs").iterdir()] == ["b02"]
    assert [srsa.tasks[t]["method"] for t in ("pm-rot070", "pm-rot160")] == ["geometry"] * 2
    assert auto_a.tasks["pm-rot160"]["batch"] == 2
    # a rerun finds everything done
    again = [make(n, s) for n, s in (("srsa", "srsa"), ("automate-a", "automate"))]
    assert [r.trained_now for r in continual_run.run_together(again, together_dir=together)] == [
        [],
        [],
    ]


def test_cli_needs_disassembly_paths_for_srsa(tmp_path):
    from srsa_jax.cli import build_parser

    args = build_parser().parse_args(
        ["continual", "--tasks", "smoke", "--initial", "2", "--batch", "1", "--out", str(tmp_path)]
    )
    with pytest.raises(SrsaError, match="--dataset"):
        args.func(args)


def test_another_orders_automate_run_takes_the_tasks_already_trained_from_scratch(
    tmp_path, test_artefacts
):
    """The baseline needs no initial skills, and a from-scratch task is not trained again for a
    second task order: order 0 trains 020 alone and takes 160 from the first run."""
    _, art = test_artefacts
    world = art.world

    def config(order_seed):
        cfg = continual.default_config()
        cfg.initial, cfg.batch, cfg.order_seed, cfg.strategy = 2, 1, order_seed, "automate"
        cfg.adapt = world.adapt_config(epochs=4)
        return cfg

    def run(name, cfg, donors=None):
        return continual_run.run_continual(
            IDS,
            tmp_path / name,
            cfg,
            env_factory=lambda ids: world.env(world.task_ids, "dense"),
            donors=donors,
            print_fn=reports.quiet,
        )

    first = run("given-order", config(-1))  # initial 000, 020; batches 070, 160
    assert sorted(first.trained_now) == ["pm-rot070", "pm-rot160"]
    assert [p.name for p in (tmp_path / "given-order" / "runs").iterdir()] == ["b01-02"]
    assert first.tasks["pm-rot000"]["method"] == "given"

    cfg = config(0)  # initial 070, 000; batches 020, 160
    other = config(0)
    other.adapt.epochs = 5  # another learner setup: its runs share nothing
    assert continual.scratch_records(tmp_path / "given-order", other) == {}
    donors = continual.scratch_records(tmp_path / "given-order", cfg)
    assert sorted(donors) == ["pm-rot070", "pm-rot160"]
    second = run("order-0", cfg, donors)
    assert second.batches_done == 2 and second.trained_now == ["pm-rot020"]
    taken = second.tasks["pm-rot160"]
    assert taken["batch"] == 2 and taken["library_size"] == 3
    assert taken["epochs_to"] == first.tasks["pm-rot160"]["epochs_to"]
    assert taken["adopted_from"] == first.tasks["pm-rot160"]["run_dir"]
    assert (
        second.tasks["pm-rot020"]["batch"] == 1 and "adopted_from" not in second.tasks["pm-rot020"]
    )


def test_only_an_unfinished_srsa_run_needs_its_initial_skills(tmp_path):
    from experiments import continual as experiment

    cfg = continual.default_config()
    cfg.initial, cfg.batch, cfg.order_seed = 2, 1, -1
    plan = continual.plan_batches(IDS, cfg)
    assert experiment._needs_initial_skills("srsa", tmp_path, plan)
    assert not experiment._needs_initial_skills("automate", tmp_path, plan)
    (tmp_path / continual.STATE_FILE).write_text(json.dumps({"batches_done": 1}))
    assert experiment._needs_initial_skills("srsa", tmp_path, plan)
    (tmp_path / continual.STATE_FILE).write_text(json.dumps({"batches_done": 2}))
    assert not experiment._needs_initial_skills("srsa", tmp_path, plan)
