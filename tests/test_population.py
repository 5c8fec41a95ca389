"""Populations: members are independent (a member equals the same seed trained alone, whatever the
others do), per-member SIL and sparse reward, and a killed population resumes exactly."""

import json
import os
import re
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

import srsa_jax  # noqa: F401  (XLA flags before jax starts a backend)
from srsa_jax.agents import checkpoint, point_mass, population
from srsa_jax.agents import trainer as trainer_lib
from srsa_jax.agents.config import default_config
from srsa_jax.agents.trainer import MemberInit, Trainer
from srsa_jax.config import apply_overrides

SMALL = [
    "num_envs=16",
    "ppo.horizon=8",
    "ppo.sequence_length=4",
    "ppo.minibatch_size=32",
    "ppo.num_epochs=2",
    "ppo.learning_rate=1e-3",
    "sil.batch_size=32",
    "sil.capacity=256",
    "network.lstm_size=16",
    "network.actor_hidden_sizes=(32,)",
    "network.critic_hidden_sizes=(32,)",
]
ITERATIONS = 3


def small_config(*extra):
    return apply_overrides(default_config(), SMALL + list(extra))


@pytest.fixture(scope="module")
def env():
    cfg = point_mass.default_config()
    cfg.num_tasks = 3
    cfg.episode_length = 8
    return point_mass.PointMass(cfg)


def run(trainer, state, iterations=ITERATIONS):
    for _ in range(iterations):
        state, metrics = trainer.iteration(state)
    return state, metrics


def leaves(tree, index):
    return jax.tree.leaves(trainer_lib.member(tree, index))


def assert_close(a, b):
    for x, y in zip(a, b, strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)


@pytest.fixture(scope="module")
def solo(env):
    trainer = Trainer(env, small_config())
    state, _ = run(trainer, trainer.init_population([MemberInit(seed=0, task_index=0)]))
    return state


@pytest.fixture(scope="module")
def trio(env):
    return Trainer(env, small_config(), members=3)


def test_member_equals_the_same_seed_alone(trio, solo):
    members = [MemberInit(0, 0), MemberInit(1, 1), MemberInit(2, 2)]
    state, metrics = run(trio, trio.init_population(members))
    assert_close(leaves(state.params, 0), leaves(solo.params, 0))
    assert_close(leaves(state.normalizer, 0), leaves(solo.normalizer, 0))
    # the others learned something else
    assert not np.allclose(leaves(state.params, 1)[0], leaves(state.params, 0)[0])
    assert np.asarray(metrics["episodes"]).shape == (1, 3)


def test_other_members_task_seed_and_init_leave_member_zero_alone(trio, solo):
    other = trio.init_params(jax.random.PRNGKey(99))
    members = [MemberInit(0, 0), MemberInit(7, 2, params=other), MemberInit(5, 0, sil=False)]
    state, _ = run(trio, trio.init_population(members))
    assert_close(leaves(state.params, 0), leaves(solo.params, 0))


def test_member_without_sil_equals_a_run_without_sil(env, trio):
    alone = Trainer(env, small_config("sil.enabled=False"))
    ref, _ = run(alone, alone.init_population([MemberInit(seed=3, task_index=1)]))
    members = [MemberInit(0, 0), MemberInit(3, 1, sil=False), MemberInit(2, 2)]
    state, _ = run(trio, trio.init_population(members))
    assert_close(leaves(state.params, 1), leaves(ref.params, 0))


def test_sparse_member_is_paid_once_per_success():
    cfg = point_mass.default_config()
    cfg.episode_length, cfg.goal_radius = 8, 0.8  # a random policy succeeds often
    trio = Trainer(point_mass.PointMass(cfg), small_config(), members=3)
    members = [MemberInit(0, 0, sparse_reward=True), MemberInit(1, 0), MemberInit(2, 0)]
    state = trio.init_population(members)
    step = jax.pmap(trio._rollout, axis_name=trainer_lib.DEVICE_AXIS)
    keys = jax.vmap(lambda k: jax.random.split(k, 3)[0])(state.rng[0])[None]
    _, rollout = step(state, keys)
    rewards = np.asarray(rollout.rewards[0])  # [P, T, E]
    success = np.asarray(rollout.success[0])
    assert set(np.unique(rewards[0])) <= {0.0, 1.0}
    # one episode per env in the horizon: the return is the episode's success
    np.testing.assert_array_equal(rewards[0].sum(axis=0), success[0, -1])
    assert success[0, -1].sum() > 0, "no random-policy success to test against"
    assert not set(np.unique(rewards[1])) <= {0.0, 1.0}  # dense members keep the env's reward


def test_train_population_exports_loadable_members(env, tmp_path):
    config = small_config(
        f"total_env_steps={2 * 16 * 8}", "eval.episodes=16", "checkpoint.interval=1"
    )
    members = [
        population.MemberSpec("a", MemberInit(0, 0), {"task_id": "t0"}),
        population.MemberSpec("b", MemberInit(1, 2), {"task_id": "t2"}),
    ]
    summary = population.train_population(env, config, members, tmp_path, print_fn=lambda *_: 0)
    assert summary.iterations == 2 and len(summary.members) == 2
    for m in summary.members:
        assert 0 <= m["eval"]["success_rate"] <= 1 and m["eval"]["episodes"] == 16
        bundle = checkpoint.load_agent_bundle(m["policy"])
        assert bundle.meta["task_id"] == m["task_id"]
    assert json.loads((tmp_path / "summary.json").read_text())["epochs"] == 2 * 16 * 8 / 8192
    assert (tmp_path / "learning_curves.png").stat().st_size > 0


KILL_SCRIPT = """
import sys, time
import srsa_jax
from srsa_jax import compile_cache
compile_cache.enable()  # the three runs compile one program: the later two read it back
from srsa_jax.agents import point_mass, population
from srsa_jax.agents.config import default_config
from srsa_jax.agents.trainer import MemberInit
from srsa_jax.config import apply_overrides

cfg = point_mass.default_config(); cfg.num_tasks = 3; cfg.episode_length = 8
env = point_mass.PointMass(cfg)
config = apply_overrides(default_config(), {small} + ["total_env_steps={steps}",
    "eval.episodes=0", "checkpoint.interval=1", "checkpoint.keep=2", "log_interval=1"])
members = [population.MemberSpec("a", MemberInit(0, 0)),
           population.MemberSpec("b", MemberInit(1, 1))]

def slow_print(*args):
    print(*args, flush=True)
    time.sleep(float(sys.argv[2]))

population.train_population(env, config, members, sys.argv[1], print_fn=slow_print)
"""


def test_killed_population_resumes_with_nothing_lost(tmp_path):
    steps = 5 * 16 * 8
    script = tmp_path / "run.py"
    script.write_text(KILL_SCRIPT.format(small=SMALL, steps=steps))
    env_vars = {**os.environ, "PYTHONPATH": os.getcwd(), "SRSA_XLA_CACHE": str(tmp_path / "xla")}
    env_vars.pop("JAX_COMPILATION_CACHE_DIR", None)
    killed, whole = tmp_path / "killed", tmp_path / "whole"
    proc = subprocess.Popen(
        [sys.executable, str(script), str(killed), "1.5"],
        env=env_vars,
        stdout=subprocess.PIPE,
        text=True,
    )
    for line in proc.stdout:
        if line.startswith("it 3/"):
            break
    time.sleep(0.5)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert (killed / "population").is_dir()
    assert not (killed / "summary.json").exists()
    resumed = subprocess.run(
        [sys.executable, str(script), str(killed), "0"],
        env=env_vars,
        capture_output=True,
        text=True,
        check=True,
    )
    assert "resumed the population at iteration" in resumed.stdout
    # its first iteration read the program the killed run compiled back from the disk cache
    cache = re.search(r"first iteration .*persistent cache (\d+) hits?, (\d+) miss", resumed.stdout)
    assert cache and int(cache.group(1)) >= 1, resumed.stdout
    subprocess.run(
        [sys.executable, str(script), str(whole), "0"],
        env=env_vars,
        check=True,
        capture_output=True,
    )
    for name in ("a", "b"):
        got = checkpoint.load_agent_bundle(killed / "members" / name)
        want = checkpoint.load_agent_bundle(whole / "members" / name)
        assert_close(jax.tree.leaves(got.params), jax.tree.leaves(want.params))
    summary = json.loads((killed / "summary.json").read_text())
    assert summary["iterations"] == 5
    iterations = [r["iteration"] for r in summary["history"]]
    assert iterations == sorted(set(iterations)), "an iteration was counted twice"


def test_library_build_as_population_adds_every_task_once(env, tmp_path):
    from srsa_jax.library import SkillLibrary
    from srsa_jax.specialists import build_library_population

    config = small_config(f"total_env_steps={2 * 16 * 8}", "eval.episodes=16")
    library = SkillLibrary(tmp_path / "lib")
    ids = ["pm-0", "pm-1", "pm-2"]
    report = build_library_population(
        library, ids, env, config, members=2, print_fn=lambda *_: None
    )
    assert sorted(report.added) == ids and len(report.populations) == 2
    assert sorted(library.task_ids()) == ids
    for task_id in ids:
        entry = library.get(task_id)
        assert entry.success == report.success[task_id]
        assert 0.0 <= report.success[task_id] <= 1.0
        library.load_policy_params(task_id)
    assert not list((tmp_path / "lib" / ".work").glob("population-*"))
    again = build_library_population(library, ids, env, config, print_fn=lambda *_: None)
    assert again.added == [] and sorted(again.already_present) == ids


def test_library_build_pauses_and_the_next_call_continues(env, tmp_path):
    from srsa_jax.library import SkillLibrary
    from srsa_jax.specialists import build_library_population

    config = small_config(f"total_env_steps={3 * 16 * 8}", "eval.episodes=8", "log_interval=1")
    library = SkillLibrary(tmp_path / "lib")
    ids = ["pm-0", "pm-1"]
    paused = build_library_population(
        library, ids, env, config, print_fn=lambda *_: None, pause_at=time.time()
    )
    assert paused.paused and paused.added == [] and library.task_ids() == []
    assert paused.epochs == pytest.approx(16 * 8 / 8192), "paused after its first iteration"
    done = build_library_population(library, ids, env, config, print_fn=lambda *_: None)
    assert not done.paused and sorted(done.added) == ids
    history = done.populations[0]["history"]
    assert [r["iteration"] for r in history] == [1, 2, 3], "resumed, none counted twice"

    early = build_library_population(
        SkillLibrary(tmp_path / "early"),
        ids,
        env,
        config,
        print_fn=lambda *_: None,
        finish_at=time.time(),
    )
    assert not early.paused and sorted(early.added) == ids, "finished early, evaluated"
    assert early.epochs == pytest.approx(16 * 8 / 8192)


def test_a_library_build_in_two_calls_writes_one_record_of_both(tmp_path):
    """The paused call keeps its stage in the ledger and writes no record; the call that
    finishes writes the record (both stages, per task its success) and its table."""
    from srsa_jax.library import SkillLibrary
    from srsa_jax.specialists import PopulationBuildReport, record_stage

    library, path = SkillLibrary(tmp_path / "lib"), tmp_path / "r.json"
    success = {"pm-0": 0.25, "pm-1": 0.875}
    history = [{"epochs": 2.0, "train_success": [0.1, 0.5]}]

    def call(epochs, paused, minutes):
        report = PopulationBuildReport(
            added=[] if paused else list(success),
            already_present=[],
            success={} if paused else success,
            epochs=epochs,
            envs_per_member=16,
            eval_episodes=8,
            wall_time_s=1.0,
            populations=[] if paused else [{"tasks": list(success), "history": history}],
            paused=paused,
        )
        kwargs = dict(record_path=path, command="build", tasks="pm", preset="test")
        record_stage(library, report, started=time.time() - 60 * minutes, **kwargs)

    call(1.0, True, 3.0)
    assert not path.exists()
    assert len(json.loads((library.path / ".work" / "stages.json").read_text())["stages"]) == 1
    call(2.0, False, 1.0)
    record = json.loads(path.read_text())
    assert [s["epochs"] for s in record["stages"]] == [1.0, 2.0]
    assert record["gpu_minutes"] == pytest.approx(4.0, abs=0.05), "both calls' wall time"
    assert record["success"] == success and record["fraction_at_0.8"] == 0.5
    assert record["mean_success"] == pytest.approx(0.5625) and record["card"]
    table = path.with_suffix(".md").read_text()
    assert "| pm-0 | 0.250 |\n| pm-1 | 0.875 |" in table, "worst first"
    assert path.with_name("r-curves.png").stat().st_size > 0
    assert not (library.path / ".work" / "stages.json").exists()


def test_adaptation_grid_is_one_population_of_its_cells(env, tmp_path):
    from srsa_jax.adapt_grid import adapt_grid, grid_cells, grid_members
    from srsa_jax.library import SkillLibrary
    from srsa_jax.specialists import build_library_population

    config = small_config(f"total_env_steps={2 * 16 * 8}", "eval.episodes=8", "log_interval=1")
    library = SkillLibrary(tmp_path / "lib")
    build_library_population(library, ["pm-0", "pm-1"], env, config, print_fn=lambda *_: 0)
    index = {"pm-0": 0, "pm-1": 1, "pm-2": 2}

    def retriever(target, sources):  # pm-1 ranks first for every target
        return sorted(((s, float(s == "pm-1")) for s in sources), key=lambda x: -x[1])

    cells = grid_cells(["pm-2"], [0, 1], ["srsa", "automate", "srsa-nosil"], ["dense", "sparse"])
    members = grid_members(cells, library, index, retriever)
    assert len(members) == 12
    skill = checkpoint.load_agent_bundle(library.get("pm-1").checkpoint_path)
    for cell, m in zip(cells, members, strict=True):
        assert m.init.task_index == 2 and m.init.seed == cell.seed
        assert m.init.sparse_reward == (cell.reward == "sparse")
        assert m.init.sil == (cell.method == "srsa")
        if cell.method == "automate":
            assert m.init.params is None and m.meta["retrieval"]["source_id"] is None
        else:
            assert m.meta["retrieval"]["source_id"] == "pm-1"
            assert_close(jax.tree.leaves(m.init.params), jax.tree.leaves(skill.params))
    with pytest.raises(Exception, match="unknown method"):
        grid_cells(["pm-2"], [0], ["srsa-typo"], ["dense"])

    results = adapt_grid(
        library,
        cells[:4],
        env,
        config,
        tmp_path / "grid",
        target_index=index,
        retriever=retriever,
        print_fn=lambda *_: 0,
    )
    assert [r.variant for r in results] == ["SRSA", "SRSA", "AutoMate", "AutoMate"]
    assert all(r.curve and 0 <= r.final_eval_success <= 1 for r in results)
    assert len(json.loads((tmp_path / "grid" / "grid.json").read_text())) == 4


def test_populations_of_one_setup_share_their_compiled_trainer(env, tmp_path):
    """A second population of the same env, settings and size takes the first one's Trainer (no
    new trace or compile) and learns exactly what a Trainer of its own would."""
    from srsa_jax.agents import compiled

    compiled.clear()
    config = small_config(f"total_env_steps={2 * 16 * 8}", "eval.episodes=8")
    first = [
        population.MemberSpec("a", MemberInit(0, 0)),
        population.MemberSpec("b", MemberInit(1, 1)),
    ]
    second = [
        population.MemberSpec("c", MemberInit(5, 2)),
        population.MemberSpec("d", MemberInit(6, 0)),
    ]
    quiet = lambda *_: 0  # noqa: E731
    population.train_population(env, config, first, tmp_path / "one", print_fn=quiet)
    shared = compiled.trainer_for(env, config, 2)
    population.train_population(env, config, second, tmp_path / "two", print_fn=quiet)
    assert compiled.trainer_for(env, config, 2) is shared and len(compiled._TRAINERS) == 1
    assert compiled.trainer_for(env, config, 3) is not shared
    assert compiled.trainer_for(env, small_config("ppo.num_epochs=1"), 2) is not shared
    own = Trainer(env, config, members=2)
    population.train_population(env, config, second, tmp_path / "own", print_fn=quiet, trainer=own)
    for name in ("c", "d"):
        got = checkpoint.load_agent_bundle(tmp_path / "two" / "members" / name)
        want = checkpoint.load_agent_bundle(tmp_path / "own" / "members" / name)
        assert_close(jax.tree.leaves(got.params), jax.tree.leaves(want.params))
    compiled.clear()
