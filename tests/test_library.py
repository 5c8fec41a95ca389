"""The skill library: crash-safe adds, bad entries skipped by id, resumable builds."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest

import srsa_jax
from srsa_jax import library as lib
from srsa_jax.agents import checkpoint, networks
from srsa_jax.cli import main as srsa_main
from srsa_jax.errors import SrsaError
from srsa_jax.library import SkillLibrary
from srsa_jax.library_build import (
    OwnTaskSuccess,
    TrainedSkill,
    build_library,
    learner_trainer,
    transfer_evaluator,
)


def save_tiny_policy(
    step_dir: Path,
    seed: int = 0,
    lstm_size: int = 8,
    with_state=False,
    obs_size=2,
    action_size=1,
    critic_obs_size=1,
    mean_scale=1.0,
) -> Path:
    """A real learner checkpoint step folder (policy/ + meta/) of a random tiny actor; its mean
    head scaled by `mean_scale` (the learner initialises it near zero)."""
    agent = networks.init_agent_params(
        jax.random.PRNGKey(seed),
        obs_size,
        critic_obs_size,
        action_size,
        lstm_size=lstm_size,
        actor_hidden_sizes=(8,),
        critic_hidden_sizes=(8,),
    )
    actor = jax.tree_util.tree_map_with_path(
        lambda path, x: x * mean_scale if "mean" in jax.tree_util.keystr(path) else x,
        agent.actor,
    )
    tree = {
        "actor": actor,
        "critic": agent.critic,
        "normalizer": checkpoint.normalizer_to_dict(
            networks.init_normalizer(obs_size, critic_obs_size)
        ),
    }
    step_dir.parent.mkdir(parents=True, exist_ok=True)
    checkpointer = ocp.StandardCheckpointer()
    checkpointer.save((step_dir / "policy").absolute(), jax.tree.map(np.asarray, tree))
    checkpointer.wait_until_finished()
    (step_dir / "meta").mkdir()
    (step_dir / "meta" / "metadata").write_text(json.dumps({"lstm_size": lstm_size}))
    if with_state:
        (step_dir / "state").mkdir()
        (step_dir / "state" / "big.bin").write_bytes(b"x" * 1000)
    return step_dir


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    root = tmp_path_factory.mktemp("checkpoints")
    return {
        "a": save_tiny_policy(root / "a" / "1", seed=1),
        "b": save_tiny_policy(root / "b" / "1", seed=2),
        "c": save_tiny_policy(root / "c" / "1", seed=3),
        "wide": save_tiny_policy(root / "wide" / "1", seed=4, lstm_size=16),
    }


def meta(rate=0.5):
    return {
        "task_set": "toy",
        "success": {"rate": rate, "episodes": 8, "interval": [0.2, 0.8]},
        "training_steps": 1024,
        "config": {"lr": 1e-4},
    }


def tree_equal(x, y) -> bool:
    leaves_x, leaves_y = jax.tree.leaves(x), jax.tree.leaves(y)
    return len(leaves_x) == len(leaves_y) and all(
        np.array_equal(a, b) for a, b in zip(leaves_x, leaves_y, strict=True)
    )


def test_add_list_get_load_remove_roundtrip(tmp_path, checkpoints):
    library = SkillLibrary(tmp_path / "lib")
    assert library.list() == [] and library.problems == []
    entry = library.add("toy-b", checkpoints["b"], meta(0.25))
    library.add("toy-a", checkpoints["a"], meta(0.75))
    assert [e.task_id for e in library.list()] == ["toy-a", "toy-b"]
    assert library.problems == []
    record = json.loads((entry.path / lib.SKILL_FILE).read_text())
    assert record["task_id"] == "toy-b" and record["task_set"] == "toy"
    assert record["success"]["rate"] == 0.25 and record["training_steps"] == 1024
    assert record["code_version"].startswith(srsa_jax.__version__)
    assert record["network_fingerprint"] == entry.network_fingerprint and entry.uid

    loaded = library.load_policy_params("toy-b")
    assert tree_equal(loaded, checkpoint.load_policy_params(checkpoints["b"]))
    assert not tree_equal(loaded, library.load_policy_params("toy-a"))

    index = json.loads((tmp_path / "lib" / lib.INDEX_FILE).read_text())
    assert [e["task_id"] for e in index["entries"]] == ["toy-a", "toy-b"]
    assert index["entries"][0]["success"] == 0.75

    with pytest.raises(SrsaError, match="already in the library"):
        library.add("toy-a", checkpoints["c"], meta())
    replaced = library.add("toy-a", checkpoints["c"], meta(0.9), overwrite=True)
    assert replaced.uid != entry.uid and replaced.success == 0.9
    assert tree_equal(
        library.load_policy_params("toy-a"), checkpoint.load_policy_params(checkpoints["c"])
    )

    library.remove("toy-b")
    assert [e.task_id for e in library.list()] == ["toy-a"]
    index = json.loads((tmp_path / "lib" / lib.INDEX_FILE).read_text())
    assert [e["task_id"] for e in index["entries"]] == ["toy-a"]
    with pytest.raises(SrsaError, match="not in the skill library"):
        library.get("toy-b")
    assert not any((tmp_path / "lib" / lib.STAGING_DIR).iterdir())


def test_add_from_a_run_folder_copies_only_the_policy(tmp_path):
    run = tmp_path / "run"
    save_tiny_policy(run / "checkpoints" / "4", seed=5, with_state=True)
    save_tiny_policy(run / "best" / "2", seed=6, with_state=False)
    entry = SkillLibrary(tmp_path / "lib").add("toy-a", run, meta())
    assert sorted(p.name for p in entry.checkpoint_path.iterdir()) == ["meta", "policy"]
    assert tree_equal(
        SkillLibrary(tmp_path / "lib").load_policy_params("toy-a"),
        checkpoint.load_policy_params(run / "best" / "2"),
    )


def test_mismatched_network_is_refused(tmp_path, checkpoints):
    library = SkillLibrary(tmp_path / "lib")
    library.add("toy-a", checkpoints["a"], meta())
    with pytest.raises(SrsaError, match="share one network"):
        library.add("toy-b", checkpoints["wide"], meta())
    assert [e.task_id for e in library.list()] == ["toy-a"]
    assert not any((tmp_path / "lib" / lib.STAGING_DIR).iterdir())


def test_failed_rename_mid_add_leaves_the_library_as_it_was(tmp_path, checkpoints, monkeypatch):
    library = SkillLibrary(tmp_path / "lib")
    library.add("toy-a", checkpoints["a"], meta())
    real_rename = os.rename

    def failing_rename(src, dst):
        if Path(dst).name == "toy-b":
            raise OSError("disk went away")
        return real_rename(src, dst)

    monkeypatch.setattr(lib.os, "rename", failing_rename)
    with pytest.raises(OSError, match="disk went away"):
        library.add("toy-b", checkpoints["b"], meta())
    monkeypatch.undo()
    assert [e.task_id for e in library.list()] == ["toy-a"] and library.problems == []
    assert not (tmp_path / "lib" / "toy-b").exists()
    assert not any((tmp_path / "lib" / lib.STAGING_DIR).iterdir())


KILL_SCRIPT = """
import os, sys
from pathlib import Path
import srsa_jax.library as lib
real_rename = os.rename
def killing_rename(src, dst):
    if Path(dst).name == sys.argv[2]:
        os._exit(9)  # a kill -9 just before the entry moves into place
    return real_rename(src, dst)
lib.os.rename = killing_rename
lib.SkillLibrary(sys.argv[1]).add(sys.argv[2], sys.argv[3], {"task_set": "toy"},
                                  overwrite=True)
"""


def kill_mid_add(library_dir, task_id, checkpoint_dir):
    script = KILL_SCRIPT
    done = subprocess.run(
        [sys.executable, "-c", script, str(library_dir), task_id, str(checkpoint_dir)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 9, done.stderr[-2000:]


def test_killed_add_is_ignored_then_cleaned_up(tmp_path, checkpoints):
    library = SkillLibrary(tmp_path / "lib")
    library.add("toy-a", checkpoints["a"], meta())
    kill_mid_add(tmp_path / "lib", "toy-b", checkpoints["b"])
    staged = list((tmp_path / "lib" / lib.STAGING_DIR).iterdir())
    assert len(staged) == 1 and (staged[0] / lib.SKILL_FILE).exists()  # fully staged, not moved
    assert [e.task_id for e in library.list()] == ["toy-a"] and library.problems == []
    library.add("toy-c", checkpoints["c"], meta())  # the next writer removes the dead staging
    assert not any((tmp_path / "lib" / lib.STAGING_DIR).iterdir())
    assert [e.task_id for e in library.list()] == ["toy-a", "toy-c"]


def test_killed_replace_keeps_the_old_entry(tmp_path, checkpoints):
    library = SkillLibrary(tmp_path / "lib")
    old = library.add("toy-a", checkpoints["a"], meta())
    # Killed after the old entry moved to .trash, before the new one moved into place.
    kill_mid_add(tmp_path / "lib", "toy-a", checkpoints["b"])
    assert not (tmp_path / "lib" / "toy-a").exists()
    assert [e.uid for e in library.list()] == [old.uid]  # readers still find it
    assert tree_equal(
        library.load_policy_params("toy-a"), checkpoint.load_policy_params(checkpoints["a"])
    )
    library.cleanup()  # what the next writer does first
    assert (tmp_path / "lib" / "toy-a").is_dir() and library.get("toy-a").uid == old.uid
    assert not any((tmp_path / "lib" / lib.TRASH_DIR).iterdir())
    assert not any((tmp_path / "lib" / lib.STAGING_DIR).iterdir())


def test_bad_entries_are_reported_by_id_and_skipped(tmp_path, checkpoints):
    library = SkillLibrary(tmp_path / "lib")
    for task_id, name in (("toy-a", "a"), ("toy-b", "b"), ("toy-c", "c"), ("toy-d", "a")):
        library.add(task_id, checkpoints[name], meta())
    other = SkillLibrary(tmp_path / "other")
    other.add("toy-w", checkpoints["wide"], meta())
    shutil.copytree(tmp_path / "other" / "toy-w", tmp_path / "lib" / "toy-w")
    shutil.rmtree(tmp_path / "lib" / "toy-b" / lib.CHECKPOINT_DIR)
    (tmp_path / "lib" / "toy-c" / lib.SKILL_FILE).write_text('{"task_id": "toy-c", ')
    # An entry whose checkpoint no longer matches its record: caught when loading.
    shutil.rmtree(tmp_path / "lib" / "toy-d" / lib.CHECKPOINT_DIR)
    shutil.copytree(checkpoints["wide"], tmp_path / "lib" / "toy-d" / lib.CHECKPOINT_DIR)

    assert [e.task_id for e in library.list()] == ["toy-a", "toy-d"]
    reasons = {p.task_id: p.reason for p in library.problems}
    assert set(reasons) == {"toy-b", "toy-c", "toy-w"}
    assert "missing checkpoint" in reasons["toy-b"]
    assert (
        reasons["toy-c"].startswith("library entry ")
        and "skill.json is corrupt" in reasons["toy-c"]
    )
    assert "mismatched network" in reasons["toy-w"]
    with pytest.raises(SrsaError, match="differs from the one recorded"):
        library.load_policy_params("toy-d")
    with pytest.raises(SrsaError, match="unusable"):
        library.get("toy-b")
    with pytest.raises(SrsaError, match=r"toy-c/skill.json is corrupt or incomplete"):
        library.get("toy-c")
    index = library.rebuild_index()
    assert {p["task_id"] for p in index["problems"]} == {"toy-b", "toy-c", "toy-w"}


def test_cli_list_show_remove(tmp_path, checkpoints, capsys):
    library = SkillLibrary(tmp_path / "lib")
    library.add("toy-a", checkpoints["a"], meta(0.625))
    library.add("toy-b", checkpoints["b"], meta())
    (tmp_path / "lib" / "toy-b" / lib.SKILL_FILE).write_text("not json")
    assert srsa_main(["library", "list", "--library", str(tmp_path / "lib")]) == 0
    out = capsys.readouterr().out
    assert "toy-a" in out and "0.625" in out and "bad entry toy-b: library entry" in out
    assert srsa_main(["library", "show", "toy-a", "--library", str(tmp_path / "lib")]) == 0
    assert json.loads(capsys.readouterr().out)["success"]["rate"] == 0.625
    assert srsa_main(["library", "remove", "toy-b", "--library", str(tmp_path / "lib")]) == 0
    assert srsa_main(["library", "show", "toy-b", "--library", str(tmp_path / "lib")]) == 2
    assert "not in the skill library" in capsys.readouterr().err


def test_readers_refuse_a_path_that_is_no_library(tmp_path, checkpoints, capsys):
    run_folder = tmp_path / "runs"
    for name in ("easy-task", "hard-task"):
        (run_folder / name).mkdir(parents=True)
    (tmp_path / "notes.txt").write_text("a file")
    cases = {
        run_folder: "is not a skill library: it has no index.json and none of its 2 entries",
        tmp_path / "typo": "no skill library at",
        tmp_path / "notes.txt": "is a file, not a directory",
    }
    readers = (
        ["library", "list"],
        ["transfer-matrix", "--targets", "smoke"],
        ["cluster", "jobs", "transfer", "--targets", "smoke", "--shards", "2", "--shard-root", "s"],
    )
    for path, expected in cases.items():
        for argv in readers:
            assert srsa_main([*argv, "--library", str(path)]) == 2
            err = capsys.readouterr().err.strip()
            assert expected in err and len(err.splitlines()) == 1, err
            if argv[0] == "cluster":  # the shards' sources may also be named
                assert err.endswith("or name the sources with --sources A,B,..."), err
    assert sorted(p.name for p in run_folder.iterdir()) == ["easy-task", "hard-task"]
    empty = tmp_path / "empty"
    empty.mkdir()
    assert srsa_main(["library", "list", "--library", str(empty)]) == 0
    assert "is empty" in capsys.readouterr().out
    assert srsa_main(["library", "index", "--library", str(empty)]) == 0  # then a library
    SkillLibrary(empty).add("toy-a", checkpoints["a"], meta(0.5))
    assert SkillLibrary(empty).require_existing().task_ids() == ["toy-a"]


def test_build_resumes_after_a_kill_and_skips_present_tasks(tmp_path, checkpoints):
    calls = []

    def trainer(task_id, work_dir, resume):
        calls.append((task_id, resume))
        if task_id == "toy-b" and not resume:
            (work_dir / "partial").write_text("half trained")
            raise KeyboardInterrupt  # killed mid-training
        if task_id == "toy-b":
            assert (work_dir / "partial").exists()  # resumes the same work dir
        shutil.copytree(checkpoints[task_id[-1]], work_dir / "best" / "3")
        return TrainedSkill(work_dir, training_steps=4096, config={"preset": "test"})

    def evaluator(params, task_id):
        assert params.actor["params"]["lstm"]["hi"]["kernel"].shape[-1] == 8
        return OwnTaskSuccess(3, 8, 0.375, (0.137, 0.694), seed=0)

    library = SkillLibrary(tmp_path / "lib")
    tasks = ["toy-a", "toy-b", "toy-c"]
    with pytest.raises(KeyboardInterrupt):
        build_library(
            library,
            tasks,
            trainer=trainer,
            evaluator=evaluator,
            task_set="toy",
            print_fn=lambda *_: None,
        )
    assert library.task_ids() == ["toy-a"]
    lines = []
    report = build_library(
        library,
        tasks,
        trainer=trainer,
        evaluator=evaluator,
        task_set="toy",
        print_fn=lines.append,
    )
    finished = [line for line in lines if "own-task success" in line]
    assert [line.split()[0] for line in finished] == ["[1/2]", "[2/2]"]
    assert all("elapsed 0:00:" in line for line in finished)
    assert finished[-1].endswith("left 0:00:00")  # nothing after the last task
    assert report.added == ["toy-b", "toy-c"] and report.already_present == ["toy-a"]
    assert calls == [("toy-a", False), ("toy-b", False), ("toy-b", True), ("toy-c", False)]
    assert library.task_ids() == tasks
    entry = library.get("toy-b")
    assert entry.meta["success"]["rate"] == 0.375 and entry.meta["training_steps"] == 4096
    assert entry.meta["task_set"] == "toy"
    assert not any((tmp_path / "lib" / lib.WORK_DIR).iterdir())


def _recording(function, calls):
    def wrapper(*args, **kwargs):
        calls.append(args[1:])
        return function(*args, **kwargs)

    return wrapper


# The resume logic does not depend on the network's size; the learner's full size compiles slowly.
TINY_NETWORK = [
    "network.lstm_size=16",
    "network.actor_hidden_sizes=(32,)",
    "network.critic_hidden_sizes=(32,)",
]


def test_build_with_the_real_learner_resumes_a_killed_training(tmp_path, monkeypatch):
    from srsa_jax.agents.point_mass import PointMass

    trainer = learner_trainer(
        "cpu-smoke",
        ["total_env_steps=1024", "checkpoint.interval=2", *TINY_NETWORK],
        env_factory=lambda task_id: PointMass(),  # it has reset_task, as the trainer needs
    )
    evaluator = transfer_evaluator(8, seed=0, env_factory=lambda task_id: PointMass())
    library = SkillLibrary(tmp_path / "lib")
    real_save = checkpoint.CheckpointStore.save

    def save_then_die(self, *args, **kwargs):
        improved = real_save(self, *args, **kwargs)
        if self.latest_step() == 2:
            raise KeyboardInterrupt  # killed right after the iteration-2 checkpoint
        return improved

    monkeypatch.setattr(checkpoint.CheckpointStore, "save", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        build_library(
            library, ["pm-a"], trainer=trainer, evaluator=evaluator, print_fn=lambda *_: None
        )
    work = library.work_dir("pm-a")
    assert (work / "checkpoints" / "2").is_dir() and library.task_ids() == []
    monkeypatch.setattr(checkpoint.CheckpointStore, "save", real_save)
    resumed = []
    monkeypatch.setattr(
        checkpoint.CheckpointStore,
        "restore_training",
        _recording(checkpoint.CheckpointStore.restore_training, resumed),
    )
    report = build_library(
        library,
        ["pm-a"],
        trainer=trainer,
        evaluator=evaluator,
        task_set="pm",
        print_fn=lambda *_: None,
    )
    assert report.added == ["pm-a"] and not work.exists()
    assert len(resumed) == 1  # the second build resumed the killed run instead of restarting
    entry = library.get("pm-a")
    assert entry.meta["training_steps"] == 1024 and entry.meta["success"]["episodes"] == 8
    assert entry.meta["config"]["preset"] == "cpu-smoke"
    own = evaluator(library.load_policy_params("pm-a"), "pm-a")
    assert own.successes == entry.meta["success"]["successes"]
