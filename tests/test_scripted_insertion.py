"""The scripted insertion controller: its action logic by hand, and its success rate (slow)."""

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import srsa_jax  # noqa: F401  (sets the XLA CPU flag before a backend starts)
from envs import insertion, scene, scripted
from srsa_jax.tasks import SMOKE_TASK_IDS, get_task
from srsa_jax.tools import diagnose


def _fake(tip_pos, goal_pos, tip_quat=(0.0, 1.0, 0.0, 0.0), goal_quat=(0.0, 1.0, 0.0, 0.0)):
    obs = np.zeros(28, np.float32)
    obs[7:10], obs[10:14], obs[14:17], obs[17:21] = tip_pos, tip_quat, goal_pos, goal_quat
    env = types.SimpleNamespace(config=insertion.default_config())
    state = types.SimpleNamespace(obs={"state": jnp.asarray(obs)})
    return env, state


def test_misaligned_moves_sideways_without_descending():
    env, state = _fake(tip_pos=(0.5, 0.0, 0.06), goal_pos=(0.5 + 0.002, -0.001, 0.03))
    a = np.asarray(scripted.scripted_insertion_action(env, state))
    scale = env.config.action_scale_pos
    expected = np.clip(scripted.LATERAL_GAIN * np.array([0.002, -0.001]) / scale, -1.0, 1.0)
    np.testing.assert_allclose(a[:2], expected, rtol=1e-4)
    assert a[2] == 0.0  # 2.2 mm off: hold height (below the 3 mm lift threshold)
    np.testing.assert_allclose(a[3:], 0.0, atol=1e-6)


def test_far_off_rises_and_clips():
    env, state = _fake(tip_pos=(0.5, 0.0, 0.06), goal_pos=(0.52, 0.0, 0.03))
    a = np.asarray(scripted.scripted_insertion_action(env, state))
    np.testing.assert_allclose(a[:3], [1.0, 0.0, 0.3], atol=1e-6)


def test_aligned_descends_and_corrects_rotation():
    angle = 0.006  # rad about world z
    goal_quat = (0.0, np.cos(angle / 2), np.sin(angle / 2), 0.0)  # z-rotation of the down pose
    env, state = _fake(tip_pos=(0.5, 0.0, 0.06), goal_pos=(0.5002, 0.0, 0.03), goal_quat=goal_quat)
    a = np.asarray(scripted.scripted_insertion_action(env, state))
    assert a[2] == -1.0
    np.testing.assert_allclose(a[3:], [0.0, 0.0, angle / env.config.action_scale_rot], atol=1e-4)


def test_batched():
    env, _ = _fake((0, 0, 0), (0, 0, 0))
    obs = jnp.zeros((3, 5, 28)).at[..., 10:14].set(jnp.array([0.0, 1.0, 0.0, 0.0]))
    obs = obs.at[..., 17:21].set(jnp.array([0.0, 1.0, 0.0, 0.0]))
    a = scripted.scripted_insertion_action(env, types.SimpleNamespace(obs={"state": obs}))
    assert a.shape == (3, 5, 6)


TIGHT_WIDE = "rect60-w24-d20-c0.20-f0.8"
HIGH_FRICTION = "hex-w14-d15-c0.50-f10"


@pytest.fixture(scope="module")
def two_task_env():
    return insertion.make_env([TIGHT_WIDE, HIGH_FRICTION])


@pytest.fixture(scope="module")
def diagnosed(two_task_env):
    """Four scripted episodes of each of two tasks in one env, diagnosed (tools.diagnose)."""
    return diagnose.diagnose_tasks(two_task_env, episodes=4, seed=0, batch_size=8)


def test_diagnosis_agrees_with_the_scripted_table_episode_for_episode(two_task_env, diagnosed):
    # One compiled rollout serves both (envs.scripted.runner): a latched success is an
    # "inserted ..." outcome, so the table's rates are the diagnosis's inserted fractions.
    rates = scripted.success_rates(two_task_env, episodes=4, seed=0, batch_size=8)
    for task_id, rows in diagnosed.items():
        inserted = [r.outcome.startswith("inserted") for r in rows]
        assert rates[task_id] == pytest.approx(np.mean(inserted)), (task_id, rows)


def test_tight_wide_plug_goes_in_instead_of_resting_on_the_rim(diagnosed):
    # 24 mm wide, 0.2 mm clearance, friction 0.8: with the lateral error left by the impedance
    # loop alone (~0.3 mm) the plug rested on the rim in 8 of 8 episodes of the full table
    # (lateral gain 1); at gain 1 these four episodes go in 2 times.
    outcomes = [r.outcome for r in diagnosed[TIGHT_WIDE]]
    assert outcomes.count("inserted") >= 3, outcomes


def test_high_friction_plug_stops_on_the_socket_floor(diagnosed):
    # Friction 10 under a pyramidal cone: without physics.stiffness_friction its contacts were
    # 400x softer than at friction 0.5 and the plug sank 16.7 mm through the socket floor.
    for r in diagnosed[HIGH_FRICTION]:
        assert r.outcome == "inserted", r
        assert r.height_mm > -1.0 and r.contacts["plug-socket"][1] < 1.0, r


def test_contacts_of_high_friction_tasks_get_the_stiffness_of_the_reference_friction():
    config = insertion.default_config()
    impratio = {
        task_id: scene.build_spec(get_task(task_id), config).compile().opt.impratio
        for task_id in (HIGH_FRICTION, TIGHT_WIDE, "round8-w12-d15-c0.50-f0.5")
    }
    # MuJoCo's pyramid rows are regularised by 2 mu^2 / impratio: (10 / 0.5)^2 brings friction
    # 10 to friction 0.5's 2 * 0.5^2; 0.8 -> 2.56; friction 0.5 keeps the configured impratio.
    assert impratio == pytest.approx(
        {HIGH_FRICTION: 400.0, TIGHT_WIDE: 2.56, "round8-w12-d15-c0.50-f0.5": 1.0}
    )
    config.physics.stiffness_friction = 0.0
    assert scene.build_spec(get_task(HIGH_FRICTION), config).compile().opt.impratio == 1.0


@pytest.mark.slow
def test_scripted_success_rate_on_smoke_tasks():
    ids = [i for i in SMOKE_TASK_IDS if get_task(i).clearance >= 0.0003]
    table = scripted.insertion_success_table(ids, episodes=16, seed=0)
    assert set(table) == set(ids)
    assert all(rate >= 0.9 for rate in table.values()), table


def test_details_table_columns_of_a_procedural_task():
    """`--details`: a procedural task's own scene has 1 plug piece, no overlap on the insertion
    path (the pieces are exact), and the exact test gets max(4 a plug piece, contacts / 4) of
    its pairs."""
    task = get_task("round8-w12-d15-c0.50-f0.5")
    d = scripted.task_details(task)
    sockets = len(task.socket_pieces)
    assert d["pieces"] == f"1 x {sockets}"
    assert d["path_interference_mm"] == 0.0
    phys = insertion.default_config().physics
    kept = max(phys.mesh_pairs_per_plug_piece, -(-phys.max_contact_points // 4))
    assert d["exact_pairs"] == (f"{kept} of {sockets}" if kept < sockets else f"all {sockets}")
    table = scripted.success_table_markdown({task.id: 0.5}, [task], 8, {task.id: d})
    header, _, row = table.splitlines()
    assert header.count("|") == row.count("|") == 10
    assert f"| {d['pieces']} | 0.000 | {d['exact_pairs']} | 0.500 | 8 |" in row


def test_episode_batches_cover_every_episode_task_by_task_with_the_last_call_padded():
    batches = scripted.episode_batches(num_tasks=3, episodes=2, batch_size=4)
    assert [b.seed_offset for b in batches] == [0, 4]
    assert [b.task_indices.tolist() for b in batches] == [[0, 0, 1, 1], [2, 2, 0, 0]]
    assert [b.episodes for b in batches] == [4, 2]
    (one,) = scripted.episode_batches(num_tasks=2, episodes=3, batch_size=64)  # fewer than a call
    assert one.task_indices.tolist() == [0, 0, 0, 1, 1, 1] and one.episodes == 6
    np.testing.assert_array_equal(one.keys(5), jax.random.split(jax.random.PRNGKey(5), 6))
    assert not np.array_equal(batches[1].keys(0), batches[0].keys(0))


def test_per_task_table_loads_each_task_when_its_turn_comes(monkeypatch, tmp_path):
    """`--per-task`: task k is loaded only after task k-1 ran and its row was written (an
    AutoMate run starts at once and keeps what finished); rollouts are faked out here."""
    import json

    import srsa_jax.tasks

    events, ids = [], list(SMOKE_TASK_IDS[:2])
    out = tmp_path / "table.md"

    def load(task_id, automate_dir=None):
        events.append(("load", task_id))
        return get_task(task_id, automate_dir)

    def rollouts(env, episodes, seed, batch_size, progress=False):
        task = env.tasks[0]
        rows = out.read_text().count("| procedural |") if out.exists() else 0
        events.append(("run", task.id, rows))
        return {task.id: 0.5}

    monkeypatch.setattr(srsa_jax.tasks, "get_task", load)
    monkeypatch.setattr(
        scripted, "make_env", lambda tasks, config=None: types.SimpleNamespace(tasks=tasks)
    )
    monkeypatch.setattr(scripted, "success_rates", rollouts)
    argv = ["--tasks", ",".join(ids), "--episodes", "2", "--per-task", "--out", str(out)]
    assert scripted.main(argv) == 0
    assert events == [("load", ids[0]), ("run", ids[0], 0), ("load", ids[1]), ("run", ids[1], 1)]
    table, summary = out.read_text().split("\n\n")
    assert [line.split(" | ")[0] for line in table.splitlines()[2:]] == [f"| {i}" for i in ids]
    assert json.loads(summary)["mean_success"] == 0.5
