"""The transfer matrix on a toy multi-task env whose every episode the test recomputes in numpy."""

import json
import os
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Env, State
from flax import struct

import srsa_jax  # noqa: F401  (XLA flags before jax)
from srsa_jax import transfer
from srsa_jax.errors import SrsaError
from srsa_jax.transfer import PolicyFns, Source

# A 1-D toy: task = (goal, gain, tolerance). The plant moves x by STEP * gain * action; success
# latches when |x - goal| < tolerance. Each specialist is a PI controller towards its own goal.
TOY_TASKS = {
    "toy-a": (0.0, 1.0, 0.05),
    "toy-b": (0.3, 0.6, 0.10),
    "toy-c": (-0.6, 1.5, 0.08),
}
TOY_IDS = list(TOY_TASKS)
STEP = 0.25
EPISODE_LENGTH = 8


@struct.dataclass
class ToySim:
    x: jax.Array
    task_index: jax.Array
    success: jax.Array


class ToyMultiTaskEnv(Env):
    def __init__(self, task_ids):
        table = np.array([TOY_TASKS[t] for t in task_ids], np.float32)
        self.goal, self.gain, self.tolerance = (jnp.asarray(table[:, i]) for i in range(3))
        self.task_ids = list(task_ids)
        self.episode_length = EPISODE_LENGTH

    def reset(self, rng):
        # As InsertionEnv.reset: split off a task-choice key, reset_task with the first half.
        rng, task_rng = jax.random.split(rng)
        return self.reset_task(rng, jax.random.randint(task_rng, (), 0, len(self.task_ids)))

    def reset_task(self, rng, task_index):
        x = jax.random.uniform(rng, (), minval=-1.0, maxval=1.0)
        sim = ToySim(x=x, task_index=jnp.asarray(task_index, jnp.int32), success=jnp.zeros(()))
        zero = jnp.zeros(())
        return State(
            sim, self._obs(sim), zero, zero, {"success": zero}, {"task_index": sim.task_index}
        )

    def step(self, state, action):
        sim = state.pipeline_state
        t = sim.task_index
        x = sim.x + STEP * self.gain[t] * jnp.clip(action[0], -1.0, 1.0)
        error = jnp.abs(x - self.goal[t])
        success = jnp.maximum(sim.success, (error < self.tolerance[t]).astype(jnp.float32))
        sim = sim.replace(x=x, success=success)
        return state.replace(
            pipeline_state=sim, obs=self._obs(sim), reward=-error, metrics={"success": success}
        )

    @staticmethod
    def _obs(sim):
        return {"state": jnp.stack([sim.x, jnp.zeros(())]), "privileged_state": sim.x[None]}

    @property
    def observation_size(self):
        return {"state": (2,), "privileged_state": (1,)}

    @property
    def action_size(self):
        return 1

    @property
    def backend(self):
        return "jax"


@struct.dataclass
class ToyPolicyParams:
    goal: jax.Array  # []
    kp: jax.Array
    ki: jax.Array


def toy_step(params, carry, obs, episode_start):
    """PI controller; carry [B] is the integral of the error, reset where an episode starts."""
    error = params.goal - obs[:, 0]
    integral = jnp.where(episode_start, 0.0, carry) + error
    return integral, (params.kp * error + params.ki * integral)[:, None]


TOY_POLICY = PolicyFns(step=toy_step, init_carry=lambda params, batch: jnp.zeros((batch,)))


def toy_params(task_id):
    return ToyPolicyParams(
        goal=jnp.float32(TOY_TASKS[task_id][0]), kp=jnp.float32(1.0), ki=jnp.float32(0.1)
    )


def toy_sources(ids=TOY_IDS):
    return [Source(t, toy_params(t), uid=f"uid-{t}") for t in ids]


def reference_episode(source_id, target_id, x0, stop_at_success=False):
    """The toy episode in numpy float32: (success, return), the return up to success if
    `stop_at_success`."""
    goal_s = np.float32(TOY_TASKS[source_id][0])
    goal_t, gain, tolerance = (np.float32(v) for v in TOY_TASKS[target_id])
    x, integral, success, total = np.float32(x0), np.float32(0), False, 0.0
    for _ in range(EPISODE_LENGTH):
        if success and stop_at_success:
            break
        error = goal_s - x
        integral = integral + error
        action = np.clip(np.float32(1.0) * error + np.float32(0.1) * integral, -1, 1)
        x = np.float32(x + np.float32(STEP) * gain * action)
        distance = abs(x - goal_t)
        success = success or bool(distance < tolerance)
        total += -float(distance)
    return success, total


def reference_matrix(seed, episodes, source_ids=TOY_IDS, target_ids=TOY_IDS):
    successes = np.zeros((len(source_ids), len(target_ids)), np.int64)
    for t, target_id in enumerate(target_ids):
        for e in range(episodes):
            key = transfer.episode_reset_key(seed, e)
            x0 = float(jax.random.uniform(key, (), minval=-1.0, maxval=1.0))
            for s, source_id in enumerate(source_ids):
                successes[s, t] += reference_episode(source_id, target_id, x0)[0]
    return successes


def run(out_dir=None, episodes=8, seed=3, chunk=12, sources=None, on_chunk=None, **fields):
    return transfer.evaluate_transfer(
        sources or toy_sources(),
        TOY_IDS,
        ToyMultiTaskEnv(TOY_IDS),
        transfer.TransferConfig(episodes, seed, chunk, out_dir, **fields),
        policy=TOY_POLICY,
        on_chunk=on_chunk,
    )


def test_matrix_counts_every_episode_as_the_reference_does(tmp_path):
    result = run(tmp_path, episodes=8, seed=3, chunk=12)
    expected = reference_matrix(3, 8)
    assert result.counts.tolist() == [[8] * 3] * 3
    np.testing.assert_array_equal(result.success_sum, expected)
    # The toy is built so transfer is partial: neither all-zero nor all-one off the diagonal.
    assert 0 < expected.sum() < expected.size * 8
    assert 0 < result.success[0, 1] < 1 or 0 < result.success[1, 0] < 1
    saved = np.load(tmp_path / transfer.MATRIX_FILE)
    np.testing.assert_array_equal(saved["success"], expected / 8)
    assert saved["source_ids"].tolist() == TOY_IDS and bool(saved["complete"])
    lines = (tmp_path / transfer.CSV_FILE).read_text().splitlines()
    assert lines[0].startswith("source_id,target_id,success,successes,episodes")
    assert len(lines) == 10
    first = lines[1].split(",")
    assert first[:2] == ["toy-a", "toy-a"] and int(first[3]) == expected[0, 0]
    assert (tmp_path / transfer.HEATMAP_FILE).stat().st_size > 1000


def test_resume_after_interruption_is_bitwise_identical(tmp_path):
    whole = run(tmp_path / "whole", episodes=8, chunk=6)

    def interrupt_after_first(chunk_number, partial):
        if chunk_number == 1:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run(tmp_path / "cut", episodes=8, chunk=6, on_chunk=interrupt_after_first)
    partial = transfer.load_partial(tmp_path / "cut" / transfer.MATRIX_FILE)
    assert 0 < partial["counts"].sum() < 72 and not bool(partial["complete"])
    resumed = run(tmp_path / "cut", episodes=8, chunk=6)
    assert resumed.episodes_run == 72 - partial["counts"].sum()
    np.testing.assert_array_equal(resumed.success_sum, whole.success_sum)
    np.testing.assert_array_equal(resumed.counts, whole.counts)
    assert resumed.return_sum.tobytes() == whole.return_sum.tobytes()

    # Extending the same run to more episodes reuses the first 8 and agrees with a fresh 12.
    extended = run(tmp_path / "cut", episodes=12, chunk=9)
    assert extended.episodes_run == 36
    np.testing.assert_array_equal(extended.success_sum, reference_matrix(3, 12))


def test_resume_refuses_a_different_run(tmp_path):
    run(tmp_path, episodes=4, seed=3)
    with pytest.raises(SrsaError, match="different run"):
        run(tmp_path, episodes=4, seed=4)
    fresh = run(tmp_path, episodes=4, seed=4, fresh=True)
    np.testing.assert_array_equal(fresh.success_sum, reference_matrix(4, 4))


def test_diagonal_equals_single_pair_evaluation():
    matrix = run(episodes=16, seed=11, chunk=64)
    for i, task_id in enumerate(TOY_IDS):
        single = transfer.evaluate_single(
            toy_params(task_id),
            task_id,
            16,
            11,
            env=ToyMultiTaskEnv([task_id]),
            policy=TOY_POLICY,
        )
        assert single.successes == matrix.success_sum[i, i]
        assert single.episodes == 16
        assert single.mean_return == pytest.approx(matrix.mean_return[i, i], rel=1e-6)
        assert single.interval[0] <= single.rate <= single.interval[1]
        # The same pair on the matrix's own multi-task env (the task found by id, not index 0).
        on_matrix_env = transfer.evaluate_single(
            toy_params(task_id), task_id, 16, 11, env=ToyMultiTaskEnv(TOY_IDS), policy=TOY_POLICY
        )
        assert on_matrix_env.successes == matrix.success_sum[i, i]
        assert on_matrix_env.mean_return == pytest.approx(matrix.mean_return[i, i], rel=1e-6)


def test_same_policy_twice_in_one_chunk_gives_identical_rows():
    sources = toy_sources(["toy-b", "toy-a", "toy-b"])
    result = run(episodes=8, chunk=1024, sources=sources)
    assert result.success_sum[0].tolist() == result.success_sum[2].tolist()
    assert result.return_sum[0].tobytes() == result.return_sum[2].tobytes()
    assert result.success_sum[0].tolist() != result.success_sum[1].tolist()


def test_plan_covers_each_remaining_episode_once_in_prefix_order():
    rng = np.random.default_rng(0)
    counts = rng.integers(0, 6, size=(5, 4))
    layout = transfer.plan_layout(5, 4, 6, chunk_size=7, num_devices=2)
    assert layout.sources_per_chunk == 5 and layout.slots_per_source == 2
    seen = {}
    progress = counts.copy()
    for plan in transfer.plan_chunks(counts, 6, layout):
        rows, cols = np.nonzero(plan.valid)
        for r, c in zip(rows, cols, strict=True):
            s, t, e = plan.source_rows[r], plan.target_index[r, c], plan.episode_index[r, c]
            assert e == progress[s, t], "episodes of a pair must run in order"
            progress[s, t] += 1
            seen[(s, t, e)] = seen.get((s, t, e), 0) + 1
    assert (progress == 6).all()
    assert len(seen) == int((6 - counts).sum()) and set(seen.values()) == {1}


def test_wilson_interval_by_hand():
    low, high = transfer.wilson_interval(8, 10)
    assert float(low) == pytest.approx(0.490157, abs=2e-6)
    assert float(high) == pytest.approx(0.943319, abs=2e-6)
    low, high = transfer.wilson_interval(0, 0)
    assert (float(low), float(high)) == (0.0, 1.0)


def test_reset_keys_are_those_of_a_split_seed():
    key = jax.random.PRNGKey(5)
    for episode in (0, 3, 9):
        expected = jax.random.split(jax.random.split(key, 10)[episode])[0]
        assert (transfer.episode_reset_key(5, episode) == expected).all()
    assert not (transfer.episode_reset_key(5, 3) == transfer.episode_reset_key(6, 3)).all()


def tiny_learner_policies(count, obs_size=2, action_size=1):
    """Randomly initialised policies of the learner's real LSTM actor (tiny widths)."""
    from srsa_jax.agents import networks

    policies = []
    for i in range(count):
        agent = networks.init_agent_params(
            jax.random.PRNGKey(100 + i),
            obs_size,
            1,
            action_size,
            lstm_size=8,
            actor_hidden_sizes=(8,),
            critic_hidden_sizes=(8,),
        )
        # Scale the (near-zero) mean head up so the random policies actually move the toy.
        actor = jax.tree_util.tree_map_with_path(
            lambda path, x: x * 300.0 if "mean" in jax.tree_util.keystr(path) else x, agent.actor
        )
        normalizer = networks.sub_normalizer(networks.init_normalizer(obs_size, 1), "state")
        policies.append(networks.PolicyParams(normalizer=normalizer, actor=actor))
    return policies


def test_diagonal_equals_learner_evaluate_policy_on_a_single_task_env():
    from srsa_jax.agents.evaluate import evaluate_policy

    policies = tiny_learner_policies(3)
    sources = [Source(t, p) for t, p in zip(TOY_IDS, policies, strict=True)]
    matrix, full_length = (
        transfer.evaluate_transfer(
            sources,
            TOY_IDS,
            ToyMultiTaskEnv(TOY_IDS),
            transfer.TransferConfig(16, 2, 1024, stop_at_success=stop),
        )
        for stop in (True, False)
    )
    assert 0 < matrix.success_sum.sum() < 9 * 16
    np.testing.assert_array_equal(matrix.success_sum, full_length.success_sum)
    for i, task_id in enumerate(TOY_IDS):
        single = evaluate_policy(ToyMultiTaskEnv([task_id]), policies[i], 16, 2)
        assert single.successes == matrix.success_sum[i, i]
        # The learner's evaluation sums all EPISODE_LENGTH rewards, as full-length episodes do.
        assert single.mean_return == pytest.approx(full_length.mean_return[i, i], rel=1e-5)


MULTI_DEVICE_SCRIPT = """
import json, sys
import srsa_jax, jax
sys.path.insert(0, {tests!r})
import test_transfer as t
assert jax.device_count() == 2, jax.devices()
r = t.run(episodes=6, chunk=10)
print(json.dumps(r.success_sum.tolist()))
"""


def test_sharded_over_two_devices_gives_the_same_matrix():
    env = dict(os.environ)
    env["XLA_FLAGS"] = env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    script = MULTI_DEVICE_SCRIPT.format(tests=os.path.dirname(__file__))
    done = subprocess.run(
        [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr[-3000:]
    sharded = json.loads(done.stdout.strip().splitlines()[-1])
    assert sharded == reference_matrix(3, 6).tolist()


def test_transfer_matrix_from_a_library_skips_bad_entries(tmp_path):
    from test_library import save_tiny_policy

    from srsa_jax.library import SkillLibrary

    library = SkillLibrary(tmp_path / "lib")
    for i, task_id in enumerate(["toy-c", "toy-a", "toy-b"]):
        save_tiny_policy(tmp_path / "ckpt" / task_id / "1", seed=10 + i)
        library.add(task_id, tmp_path / "ckpt" / task_id / "1", {"task_set": "toy"})
    save_tiny_policy(tmp_path / "ckpt" / "broken" / "1", seed=20)
    library.add("toy-broken", tmp_path / "ckpt" / "broken" / "1", {"task_set": "toy"})
    (tmp_path / "lib" / "toy-broken" / "skill.json").write_text("{")
    # An extra source whose checkpoint was swapped for another network after it was added.
    library.add("toy-swapped", tmp_path / "ckpt" / "broken" / "1", {"task_set": "toy"})
    swapped = tmp_path / "lib" / "toy-swapped" / "checkpoint"
    shutil.rmtree(swapped)
    save_tiny_policy(swapped, seed=21, lstm_size=4)

    result = transfer.transfer_matrix(
        library,
        TOY_IDS,
        4,
        0,
        64,
        tmp_path / "out",
        env_factory=ToyMultiTaskEnv,
    )
    assert result.source_ids == TOY_IDS  # ordered as the targets (the task set), not by id
    reasons = {p.task_id: p.reason for p in result.problems}
    assert set(reasons) == {"toy-broken", "toy-swapped"}
    assert "skill.json" in reasons["toy-broken"] and "network" in reasons["toy-swapped"]
    assert result.counts.tolist() == [[4] * 3] * 3
    direct = transfer.evaluate_transfer(
        [Source(t, library.load_policy_params(t)) for t in TOY_IDS],
        TOY_IDS,
        ToyMultiTaskEnv(TOY_IDS),
        transfer.TransferConfig(4, 0, 64),
    )
    np.testing.assert_array_equal(result.success_sum, direct.success_sum)
    saved = np.load(tmp_path / "out" / transfer.MATRIX_FILE)
    assert saved["source_ids"].tolist() == TOY_IDS


def test_an_env_over_more_tasks_plays_each_target_as_its_own_task(monkeypatch):
    from srsa_jax.transfer import run as transfer_run

    monkeypatch.setattr(transfer_run, "load_sources", lambda _, ids, __: (toy_sources(ids), []))
    targets = ["toy-c", "toy-b"]

    def matrix(env_factory):
        return transfer.transfer_matrix(
            None, targets, 8, 3, 12, None, source_ids=TOY_IDS, env_factory=env_factory,
            policy=TOY_POLICY,
        )  # fmt: skip

    wider = matrix(lambda _: ToyMultiTaskEnv(TOY_IDS))  # toy-a, toy-b, toy-c
    assert wider.target_ids == targets
    expected = reference_matrix(3, 8, TOY_IDS, targets)
    assert expected[:, 0].tolist() != expected[:, 1].tolist()  # the two targets differ
    np.testing.assert_array_equal(wider.success_sum, expected)
    np.testing.assert_array_equal(matrix(ToyMultiTaskEnv).success_sum, expected)
    with pytest.raises(SrsaError, match="lacks the targets"):
        matrix(lambda _: ToyMultiTaskEnv(["toy-a", "toy-b"]))


@pytest.mark.slow
def test_real_env_and_learner_matrix_resume_and_diagonal(tmp_path):
    """3 procedural smoke tasks x 3 random real policies (saved as real checkpoints), 8 episodes.

    About 20 minutes on 2 busy CPU cores (compiles of the real env's episode)."""
    from test_library import save_tiny_policy

    from envs import make_env
    from srsa_jax.library import SkillLibrary
    from srsa_jax.tasks import SMOKE_TASK_IDS

    ids = list(SMOKE_TASK_IDS[:3])
    library = SkillLibrary(tmp_path / "lib")
    for i, task_id in enumerate(ids):
        step = save_tiny_policy(
            tmp_path / "ckpt" / task_id / "1",
            seed=30 + i,
            obs_size=28,
            action_size=6,
            critic_obs_size=44,
            mean_scale=100.0,
        )
        library.add(task_id, step, {"task_set": "smoke"})
    env = make_env(ids)

    def interrupt(chunk_number, partial):
        if chunk_number == 1:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        transfer.transfer_matrix(
            library, ids, 8, 0, 24, tmp_path / "out", env_factory=lambda _: env, on_chunk=interrupt
        )
    resumed = transfer.transfer_matrix(
        library, ids, 8, 0, 24, tmp_path / "out", env_factory=lambda _: env
    )
    whole = transfer.transfer_matrix(library, ids, 8, 0, 24, None, env_factory=lambda _: env)
    assert resumed.counts.tolist() == [[8] * 3] * 3
    np.testing.assert_array_equal(resumed.success_sum, whole.success_sum)
    assert resumed.return_sum.tobytes() == whole.return_sum.tobytes()
    assert np.isfinite(whole.return_sum).all() and len(np.unique(whole.return_sum)) == 9
    # One policy in every row of a chunk: the same outcomes. On XLA's CPU backend a slot's
    # position in the flat env batch (vector lanes vs the loop's tail) moved the last bits of the
    # real env's returns (2026-12, jax 0.10.2), so returns are compared to 1e-5.
    first = library.load_policy_params(ids[0])
    same = transfer.evaluate_transfer(
        [Source(ids[0], first)] * 3, ids, env, transfer.TransferConfig(8, 0, 24)
    )
    for row in range(3):
        assert same.success_sum[row].tolist() == whole.success_sum[0].tolist()
        np.testing.assert_allclose(same.return_sum[row], same.return_sum[0], rtol=1e-5)
        np.testing.assert_allclose(same.return_sum[row], whole.return_sum[0], rtol=1e-5)
    # Alone (a chunk of other shape) the pair meets the same initial states; float rounding of
    # the other batch shape, amplified over 128 contact-rich steps, may move its return a bit.
    single = transfer.evaluate_single(first, ids[0], 8, 0, env=env, chunk_size=8)
    assert single.successes == whole.success_sum[0, 0]
    assert single.mean_return == pytest.approx(whole.mean_return[0, 0], rel=0.02)
    # evaluate_policy's single-task env starts every episode where the matrix does.
    alone = make_env([ids[1]])
    keys = jnp.stack([transfer.episode_reset_key(0, e) for e in range(2)])
    among = jax.jit(jax.vmap(env.reset_task))(keys, jnp.array([1, 1]))
    started_alone = jax.jit(jax.vmap(alone.reset))(
        jnp.stack([jax.random.fold_in(jax.random.PRNGKey(0), e) for e in range(2)])
    )
    np.testing.assert_allclose(
        among.pipeline_state.qpos, started_alone.pipeline_state.qpos, atol=1e-5
    )


def test_cli_transfer_matrix_writes_outputs_and_resumes(tmp_path, monkeypatch, capsys):
    from test_library import save_tiny_policy

    import envs
    import srsa_jax.tasks
    from srsa_jax.cli import main as srsa_main
    from srsa_jax.library import SkillLibrary

    library = SkillLibrary(tmp_path / "lib")
    for i, task_id in enumerate(TOY_IDS):
        save_tiny_policy(tmp_path / "ckpt" / task_id / "1", seed=40 + i, mean_scale=300.0)
        library.add(task_id, tmp_path / "ckpt" / task_id / "1", {"task_set": "toy"})
    monkeypatch.setattr(envs, "make_env", lambda ids, config=None: ToyMultiTaskEnv(ids))
    monkeypatch.setattr(srsa_jax.tasks, "task_set", lambda name, automate_dir=None: TOY_IDS)
    argv = [
        "transfer-matrix",
        "--library",
        str(tmp_path / "lib"),
        "--targets",
        "toy",
        "--episodes",
        "6",
        "--chunk",
        "9",
        "--out",
        str(tmp_path / "out"),
    ]
    assert srsa_main(argv) == 0
    out = capsys.readouterr().out
    assert "pairs 9/9" in out and "episodes/s" in out and "left" in out
    for name in (transfer.MATRIX_FILE, transfer.CSV_FILE, transfer.HEATMAP_FILE):
        assert (tmp_path / "out" / name).is_file()
    first = transfer.load_partial(tmp_path / "out" / transfer.MATRIX_FILE)
    assert srsa_main(argv + ["--episodes", "10"]) == 0  # extends the saved run
    assert "36 episodes run" in capsys.readouterr().out.replace(",", "")
    extended = transfer.load_partial(tmp_path / "out" / transfer.MATRIX_FILE)
    assert extended["counts"].tolist() == [[10] * 3] * 3
    assert (extended["success_sum"] >= first["success_sum"]).all()


def test_scripted_bench_sources_are_the_scripted_insertion_at_their_own_gains():
    import types

    from envs import scripted
    from envs.insertion import default_config as env_config
    from srsa_jax.tools import transfer_bench

    cfg = env_config()
    policy = transfer_bench.scripted_policy_fns(cfg.action_scale_pos, cfg.action_scale_rot)
    sources = transfer_bench.scripted_sources(3, ["t0", "t1"])
    gains = np.stack([s.params for s in sources])
    np.testing.assert_allclose(gains, scripted.LATERAL_GAIN * np.array([0.5, 1.0, 1.5]))
    # Two slots a source: on the goal axis (aligned: descends) and 0.6 mm off it (moves sideways).
    obs = np.zeros((3, 2, 28), np.float32)
    obs[..., 10:14] = obs[..., 17:21] = (0.0, 1.0, 0.0, 0.0)
    obs[..., 14:17] = (0.5, 0.0, 0.03)
    obs[..., 7:10] = (0.5, 0.0, 0.06)
    obs[:, 1, 7] += 0.0006
    _, actions = jax.vmap(policy.step)(
        jnp.asarray(gains), jnp.zeros((3, 2)), jnp.asarray(obs), jnp.zeros((3, 2), bool)
    )
    env = types.SimpleNamespace(config=cfg)
    for i, gain in enumerate(gains):
        state = types.SimpleNamespace(obs={"state": jnp.asarray(obs[i])})
        expected = scripted.scripted_insertion_action(env, state, lateral_gain=gain)
        np.testing.assert_allclose(actions[i], expected, atol=1e-6)
    assert not np.allclose(actions[0, 1, :2], actions[2, 1, :2])  # the gains differ where it acts


def test_layout_splits_a_source_into_equal_chunks_and_reports_padding():
    # 200 episodes a source in rows of at most 163 slots: two chunks of 100, not 163 + 37.
    layout = transfer.plan_layout(100, 100, 2, chunk_size=16384, num_devices=1)
    assert (layout.sources_per_chunk, layout.slots_per_source) == (100, 100)
    for shape, chunk, devices in [((100, 100, 2), 16384, 1), ((3, 5, 3), 8, 1), ((2, 3, 1), 4, 2)]:
        layout = transfer.plan_layout(*shape, chunk_size=chunk, num_devices=devices)
        plans = list(transfer.plan_chunks(np.zeros(shape[:2], np.int64), shape[2], layout))
        used = sum(int(p.valid.sum()) for p in plans) / (len(plans) * layout.size)
        assert layout.queue == layout.slots_per_source
        assert transfer.slot_utilisation(*shape, layout) == pytest.approx(used)
    # 3 episodes a source in rows of 2 slots: 2 + 1 episodes a row, so 3 of its 4 slots run.
    assert used == pytest.approx(3 / 4)


def test_layout_queues_episodes_per_slot_in_equal_chunks():
    # The 100 x 100 x 1000 run: 163 slots a source, 8 episodes a slot, 77 equal chunks.
    layout = transfer.plan_layout(100, 100, 1000, 16384, 1, queue_per_slot=8)
    assert (layout.slots_per_source, layout.queue) == (163, 1299)
    for shape, chunk, devices, per_slot in [((3, 3, 16), 12, 1, 8), ((2, 5, 7), 8, 2, 3)]:
        layout = transfer.plan_layout(*shape, chunk, devices, per_slot)
        assert layout.queue <= per_slot * layout.slots_per_source
        assert layout.queue % devices == 0 and layout.slots_per_source % devices == 0
        plans = list(transfer.plan_chunks(np.zeros(shape[:2], np.int64), shape[2], layout))
        places = len(plans) * layout.sources_per_chunk * layout.queue
        used = sum(int(p.valid.sum()) for p in plans) / places
        assert transfer.slot_utilisation(*shape, layout) == pytest.approx(used)


@pytest.mark.parametrize("stop", [True, False])
def test_episodes_end_at_success_or_run_full_length_as_the_reference(stop):
    # 8 episodes a pair over 4 slots a source: every slot runs 6 episodes one after another.
    result = run(episodes=8, seed=5, chunk=12, stop_at_success=stop)
    assert transfer.plan_layout(3, 3, 8, 12, 1, 8 if stop else 1).slots_per_source == 4
    assert result.layout == transfer.plan_layout(3, 3, 8, 12, 1, 8 if stop else 1)
    successes = np.zeros((3, 3), np.int64)
    returns = np.zeros((2, 3, 3))  # up to success, full length
    for t, target_id in enumerate(TOY_IDS):
        for e in range(8):
            key = transfer.episode_reset_key(5, e)
            x0 = float(jax.random.uniform(key, (), minval=-1.0, maxval=1.0))
            for s, source_id in enumerate(TOY_IDS):
                for mode in (0, 1):
                    success, total = reference_episode(source_id, target_id, x0, mode == 0)
                    returns[mode, s, t] += total
                successes[s, t] += success
    np.testing.assert_array_equal(result.success_sum, successes)
    np.testing.assert_allclose(result.return_sum, returns[0 if stop else 1], rtol=1e-5)
    # The steps after success are spared: their rewards (all negative) are not in the returns.
    assert (returns[0] > returns[1] + 1e-3).any()
