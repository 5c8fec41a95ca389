"""Ray fan-out on a local Ray (2 CPUs): real `srsa` commands, Python callables (one trains the
learner on the point mass), failures reported per job; jobs files; transfer-matrix shards merged
into exactly the one-run matrix."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from srsa_jax import cluster
from srsa_jax.cli import main
from srsa_jax.errors import SrsaError

TASKS = ["round8-w12-d15-c0.50-f0.5", "round8-w12-d15-c0.50-f2", "round8-w8-d10-c0.30-f1"]


@pytest.fixture(scope="module")
def ray_local():
    ray = pytest.importorskip("ray")
    # Ray workers cannot import this test module (tests/ is not a package on their path), so its
    # functions travel by value, as a script's functions do.
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    cluster.init_ray(num_cpus=2, num_gpus=0)
    yield ray
    ray.shutdown()


def _train_point_mass(seed: int) -> dict:
    """Two learner iterations on the point mass, in the Ray worker; returns what it reached."""
    import srsa_jax  # noqa: F401  (XLA flags)
    from srsa_jax.agents import point_mass, train
    from srsa_jax.agents.config import default_config
    from srsa_jax.config import apply_overrides

    config = apply_overrides(
        default_config(),
        [
            f"seed={seed}",
            "num_envs=8",
            "ppo.horizon=8",
            "ppo.minibatch_size=64",
            "ppo.num_epochs=1",
            "sil.enabled=False",
            "network.lstm_size=8",
            "network.actor_hidden_sizes=(8,)",
            "network.critic_hidden_sizes=(8,)",
        ],
    )
    trainer = train.Trainer(point_mass.PointMass(), config)
    state = trainer.init_state(seed)
    for _ in range(2):
        state, metrics = trainer.iteration(state)
    leaves = [np.asarray(x) for x in __import__("jax").tree.leaves(state.params)]
    return {
        "iteration": int(state.iteration[0, 0]),
        "reward_mean": float(metrics["reward_mean"][0, 0]),
        "param_sum": float(sum(np.sum(x) for x in leaves)),
    }


def test_fan_out_runs_commands_and_callables_and_reports_each_failure(ray_local, tmp_path):
    def twice(x):  # a local function: Ray pickles it by value
        return 2 * x

    jobs = [cluster.Job(f"show-{i}", ("srsa", "tasks", "show", t)) for i, t in enumerate(TASKS)]
    jobs += [
        cluster.Job("unknown-task", ("srsa", "tasks", "show", "no-such-task")),
        cluster.Job("raises", call="math:sqrt", args=(-1.0,)),
        cluster.Job("twice", function=twice, args=(21,)),
        cluster.Job("sleeps", ("sleep", "30"), timeout_s=1),
        cluster.Job("learner", function=_train_point_mass, args=(3,)),
    ]
    seen = []
    results = cluster.run_jobs(jobs, log_dir=tmp_path / "logs", on_result=seen.append)
    assert [r.name for r in results] == [j.name for j in jobs]
    assert sorted(r.name for r in seen) == sorted(j.name for j in jobs)
    by_name = {r.name: r for r in results}
    for i, task in enumerate(TASKS):
        r = by_name[f"show-{i}"]
        assert r.ok and r.returncode == 0 and task in r.stdout, r
    bad = by_name["unknown-task"]
    assert not bad.ok and bad.returncode == 2
    assert bad.error.startswith("exit 2: srsa: error: unknown task id 'no-such-task'")
    assert not by_name["raises"].ok and by_name["raises"].error == "ValueError: math domain error"
    assert "Traceback" in by_name["raises"].stderr
    assert by_name["twice"].ok and by_name["twice"].value == 42
    assert not by_name["sleeps"].ok and by_name["sleeps"].error == "timed out after 1 s"
    learner = by_name["learner"]
    assert learner.ok, learner.stderr
    assert learner.value["iteration"] == 2 and np.isfinite(learner.value["param_sum"])
    # The same training in this process gives the same numbers: the worker ran the real learner.
    assert learner.value == pytest.approx(_train_point_mass(3), rel=1e-6)
    log = (tmp_path / "logs" / "unknown-task.log").read_text()
    assert "FAILED (exit 2" in log and "unknown task id" in log
    summary = json.loads((tmp_path / "logs" / "results.json").read_text())
    assert [s["ok"] for s in summary] == [r.ok for r in results]
    assert "stdout" not in summary[0]


def test_cli_cluster_run_from_a_jobs_file(ray_local, tmp_path, capsys):
    jobs_file = tmp_path / "jobs.json"
    jobs_file.write_text(
        json.dumps(
            [
                {"name": "a", "command": ["srsa", "tasks", "show", TASKS[0]]},
                {"name": "b", "command": f"srsa tasks show {TASKS[1]}"},
                {"name": "c", "call": "math:factorial", "args": [5]},
            ]
        )
    )
    assert main(["cluster", "run", "--jobs", str(jobs_file), "--logs", str(tmp_path / "l")]) == 0
    out = capsys.readouterr().out
    assert "3 ok, 0 failed" in out and "a: ok in" in out
    jobs_file.write_text(json.dumps([{"name": "x", "command": ["false"]}]))
    assert main(["cluster", "run", "--jobs", str(jobs_file)]) == 1
    assert "0 ok, 1 failed: ['x']" in capsys.readouterr().out


@pytest.mark.parametrize(
    "content, words",
    [
        ("[]", "non-empty JSON list"),
        ("{", "is not JSON"),
        ('[{"name": "a"}]', "exactly one of command, function or call"),
        ('[{"name": "a", "command": ["x"], "gpus": 1}]', "unknown job field"),
        ('[{"name": "a", "command": ["x"]}, {"name": "a", "command": ["y"]}]', "two jobs"),
        ('[{"name": "a/b", "command": ["x"]}]', "plain file name"),
        ('[{"name": "a", "call": "math.sqrt"}]', "is not 'module:function'"),
    ],
)
def test_bad_jobs_files_are_one_line_errors(tmp_path, content, words):
    path = tmp_path / "jobs.json"
    path.write_text(content)
    with pytest.raises(SrsaError, match=words):
        cluster.load_jobs(path)


def test_cluster_run_without_ray_says_how_to_install_it(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray then raises ImportError
    jobs_file = tmp_path / "jobs.json"
    jobs_file.write_text(json.dumps([{"name": "a", "command": ["true"]}]))
    assert main(["cluster", "run", "--jobs", str(jobs_file)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "pip install -e '.[cluster]'" in err


def test_job_lists_for_specialists_seeds_and_transfer_shards(tmp_path, capsys):
    jobs = cluster.specialist_jobs(TASKS[:2], "runs", preset="cpu-smoke", seed=4)
    # absolute: a Ray worker does not run where the jobs were made
    assert jobs[1].command == (
        "srsa", "train", "--task", TASKS[1], "--preset", "cpu-smoke",
        "--out", str(Path("runs").absolute() / TASKS[1]), "--resume", "--seed", "4",
    )  # fmt: skip
    assert jobs[0].num_gpus == 1.0
    seeds = cluster.seed_jobs("pm", ["srsa", "train", "--seed", "{seed}"], [0, 7])
    assert [j.name for j in seeds] == ["pm-seed0", "pm-seed7"] and seeds[1].command[-1] == "7"
    assert cluster.split_evenly(list("abcde"), 3) == [["a", "b"], ["c", "d"], ["e"]]
    assert cluster.split_evenly(list("ab"), 5) == [["a"], ["b"]]
    shards = cluster.transfer_shard_jobs("lib", "smoke", list("abcde"), 2, "out", 10, seed=1)
    assert [j.name for j in shards] == ["transfer-shard-0", "transfer-shard-1"]
    assert (
        "a,b,c" in shards[0].command
        and str(Path("out").absolute() / "shard-1") in shards[1].command
    )
    # The jobs file the CLI writes loads back into the same jobs.
    out = tmp_path / "jobs.json"
    argv = ["cluster", "jobs", "specialists", "--tasks", ",".join(TASKS), "--preset", "cpu-smoke"]
    assert main(argv + ["--runs", "r", "--out", str(out)]) == 0
    assert cluster.load_jobs(out) == cluster.specialist_jobs(TASKS, "r", preset="cpu-smoke")
    assert (
        main(["cluster", "jobs", "seeds", "--name", "s", "--seeds", "1,2", "--", "echo", "{seed}"])
        == 0
    )
    listed = json.loads(capsys.readouterr().out)
    assert [j["command"] for j in listed] == [["echo", "1"], ["echo", "2"]]
    # Shards take the sources in the order one transfer-matrix run would (by target position).
    argv = ["cluster", "jobs", "transfer", "--targets", ",".join(TASKS), "--shards", "2"]
    sources = ",".join(reversed(TASKS))
    assert main(argv + ["--sources", sources, "--shard-root", "s", "--episodes", "4"]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert [j["command"][j["command"].index("--sources") + 1] for j in listed] == [
        ",".join(TASKS[:2]),
        TASKS[2],
    ]


def test_merged_transfer_shards_equal_the_one_run_matrix(tmp_path, capsys):
    import test_transfer as t

    from srsa_jax import transfer

    sources = t.toy_sources()
    env = t.ToyMultiTaskEnv(t.TOY_IDS)

    def run(srcs, out):
        config = transfer.TransferConfig(6, 3, 12, out)
        return transfer.evaluate_transfer(srcs, t.TOY_IDS, env, config, policy=t.TOY_POLICY)

    whole = run(sources, tmp_path / "whole")
    groups = cluster.split_evenly([s.task_id for s in sources], 2)
    dirs = []
    for k, group in enumerate(groups):
        dirs.append(cluster.shard_dir(tmp_path / "shards", k))
        run([s for s in sources if s.task_id in group], dirs[-1])
    assert main(["cluster", "merge-transfer", *map(str, dirs), "--out", str(tmp_path / "m")]) == 0
    assert "3 sources x 3 targets from 2 shards" in capsys.readouterr().out
    merged = transfer.load_partial(tmp_path / "m" / transfer.MATRIX_FILE)
    for key in ("success_sum", "counts", "return_sum"):
        np.testing.assert_array_equal(merged[key], getattr(whole, key))
    assert (
        merged["identity"]
        == transfer.load_partial(tmp_path / "whole" / "transfer_matrix.npz")["identity"]
    )
    # The merged file is a finished run of all sources: resuming it has nothing left to do.
    again = run(sources, tmp_path / "m")
    assert again.episodes_run == 0 and again.complete
    with pytest.raises(SrsaError, match="a source appears in two shards"):
        cluster.merge_transfer_shards([dirs[0], dirs[0]], tmp_path / "bad")
    with pytest.raises(SrsaError, match="has no transfer_matrix.npz"):
        cluster.merge_transfer_shards([tmp_path / "nothing"], tmp_path / "bad")
