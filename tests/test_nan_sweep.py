"""The NaN/penetration sweep counts non-finite states once per env-episode and reads the
deepest constraint depth, overall and per pair kind, on a fake env whose task 1 blows up and task
2 penetrates 2 mm."""

import jax
import jax.numpy as jnp
from brax.envs.base import State
from flax import struct

from srsa_jax.tools import nan_sweep


@struct.dataclass
class Contact:
    dist: jax.Array
    includemargin: jax.Array
    geom: jax.Array


@struct.dataclass
class Impl:
    contact: Contact


@struct.dataclass
class Data:
    qpos: jax.Array
    qvel: jax.Array
    _impl: Impl
    t: jax.Array
    task: jax.Array


class FakeEnv:
    task_ids = ("t0", "t1", "t2")
    num_tasks = 3
    action_size = 2
    n_substeps = 4
    num_geoms, plug_geoms, socket_geoms, finger_geoms, table_geoms = 5, (1,), (2,), (3,), (4,)

    def _state(self, t, task):
        blown = (task == 1) & (t >= 3)
        qvel = jnp.where(blown, jnp.nan, 0.0) * jnp.ones(2)
        # plug-socket 0.5 mm deep on task 0; plug-other 2 mm on task 2; table-plug 0.8 mm on
        # task 1 (5 mm once blown, not counted); socket-finger 0.3 mm on task 0
        dist = jnp.array(
            [
                jnp.where(task == 0, -0.0005, 0.01),
                jnp.where(task == 2, -0.002, 0.003),
                jnp.where(task == 1, jnp.where(blown, -0.005, -0.0008), 0.004),
                jnp.where(task == 0, -0.0003, 0.002),
            ]
        )
        # the plug-socket contact of task 0 is with a socket piece eroded by 0.4 mm: 0.9 mm of
        # hull overlap is 0.5 mm of constraint depth
        dist = dist.at[0].add(jnp.where(task == 0, -0.0004, 0.0))
        margin = jnp.array([-0.0004, 0.0, 0.0, 0.0])
        geom = jnp.array([[1, 2], [1, 0], [4, 1], [2, 3]])
        data = Data(jnp.zeros(3), qvel, Impl(Contact(dist, margin, geom)), t, task)
        zero = jnp.zeros(())
        return State(data, {"state": jnp.zeros(1)}, zero, zero, {})

    def reset_task(self, rng, task_index):
        return self._state(jnp.int32(0), task_index)

    def step(self, state, action):
        d = state.pipeline_state
        return self._state(d.t + 1, d.task)


def test_sweep_counts_each_blown_episode_once_and_the_deepest_contact():
    env = FakeEnv()
    steps = 2 * 6 * 5 * env.n_substeps  # two episodes of 6 envs x 5 policy steps
    result = nan_sweep.sweep_group(env, steps, 6, 5, seed=0, minutes=None, print_fn=lambda *_: 0)
    assert result["steps"] == steps and result["episodes"] == 12
    assert result["nan_count"] == 4  # 2 envs on task 1, 2 episodes
    assert result["nan_by_task"] == {"t1": 4}
    assert result["max_penetration_mm"] == 2.0
    assert result["max_plug_socket_penetration_mm"] == 0.5
    assert result["max_penetration_by_pair_mm"] == {
        "plug-socket": 0.5,
        "plug-finger": 0.0,
        "finger-socket": 0.3,
        "table": 0.8,
        "other": 2.0,
    }
    assert result["max_plug_socket_hull_overlap_mm"] == 0.9
    assert next(iter(result["deepest_tasks_mm"])) == "t2"
    assert result["episodes_over_1mm"] == 4
    assert result["episodes_over_1mm_by_task"] == {"t2": 4}  # its 2 envs, in both episodes
    record = {"card": "cpu", "commit": "abc", "date": "d", "command": "nan_sweep", "tasks": 3}
    record.update(steps=steps, batch=6, episode_length=5, nan_count=4, episodes_over_1mm=4)
    record.update(max_penetration_mm=2.0, max_plug_socket_penetration_mm=0.5)
    record["groups"] = {"procedural": {**result, "env_build_s": 1.5}}
    table = nan_sweep.markdown(record)
    assert "**4 NaN, deepest penetration 2.000 mm**" in table
    by_pair = "plug-socket 0.500, finger-socket 0.300, table 0.800, other 2.000 (plug-socket hull "
    by_pair += "overlap 0.900)"
    assert f"| procedural | 3 | {steps:,} | 4 | 2.000 | {by_pair} | t2 2.000" in table
    assert "Env-episodes deeper than 1 mm by task: t2 4." in table


def test_minutes_stop_a_group_after_its_compile_and_the_table_says_so():
    env = FakeEnv()
    steps = 3 * 6 * 5 * env.n_substeps
    result = nan_sweep.sweep_group(env, steps, 6, 5, seed=0, minutes=0.0, print_fn=lambda *_: 0)
    assert result["steps"] == steps // 3 and result["stopped_by_minutes"]
    full = nan_sweep.sweep_group(env, steps, 6, 5, seed=0, minutes=60.0, print_fn=lambda *_: 0)
    assert full["steps"] == steps and not full["stopped_by_minutes"]
    record = {"card": "cpu", "commit": "abc", "date": "d", "command": "nan_sweep", "tasks": 3}
    record.update(steps=result["steps"], steps_requested=steps, batch=6, episode_length=5)
    record.update(nan_count=0, episodes_over_1mm=0, max_penetration_mm=2.0)
    record.update(max_plug_socket_penetration_mm=0.5)
    record["groups"] = {"automate": {**result, "env_build_s": 1.5, "run_s": 1.0}}
    assert f"{steps:,} were asked for; --minutes stopped automate short" in nan_sweep.markdown(
        record
    )


def test_task_groups_split_procedural_and_automate():
    groups = nan_sweep.task_groups("procedural", None)
    assert [name for name, _ in groups] == ["procedural"] and len(groups[0][1]) == 117


def test_a_sweep_keeps_the_groups_of_an_earlier_record_with_the_same_settings(tmp_path):
    import argparse
    import json

    from envs import scene

    device = argparse.Namespace(device_kind="cpu")
    args = argparse.Namespace(tasks="all", set=[], seed=0)
    record = {"card": "cpu", "task_set": "all", "steps_requested": 100, "batch": 4}
    record.update(episode_length=8, env_overrides=[], seed=0, scene=scene.SCENE_VERSION)
    record["depth"] = nan_sweep.DEPTH
    record["groups"] = {"procedural": {"tasks": 117, "commit": "abc"}}
    path = tmp_path / nan_sweep.RESULT_FILE
    path.write_text(json.dumps(record))
    kept = nan_sweep.earlier_groups(path, args, device, 100, 4, 8)
    assert kept == {"procedural": {"tasks": 117, "commit": "abc"}}
    short = {"procedural": {"tasks": 117, "commit": "abc", "stopped_by_minutes": True}}
    path.write_text(json.dumps({**record, "groups": short}))
    assert nan_sweep.earlier_groups(path, args, device, 100, 4, 8) == {}
    path.write_text(json.dumps(record))
    assert nan_sweep.earlier_groups(path, args, device, 200, 4, 8) == {}  # other steps
    path.write_text(json.dumps({**record, "scene": "1"}))  # swept on another scene's physics
    assert nan_sweep.earlier_groups(path, args, device, 100, 4, 8) == {}
    record.pop("depth")  # a record whose penetration was the raw contact distance
    path.write_text(json.dumps(record))
    assert nan_sweep.earlier_groups(path, args, device, 100, 4, 8) == {}
    assert nan_sweep.earlier_groups(tmp_path / "none.json", args, device, 100, 4, 8) == {}


def test_pair_kinds_of_the_insertion_scene():
    from envs.insertion import make_env

    env = nan_sweep.insertion_geoms(make_env("round10-w6-d5-c0.10-f10"))
    kinds = nan_sweep.pair_kinds(env)
    m = env.mj_model
    plug, socket, pad = env.plug_geoms[0], env.socket_geoms[3], m.geom("left_pad").id
    table, link = m.geom("table").id, m.geom("link7_c").id

    def kind(a, b):
        return nan_sweep.PAIR_KINDS[kinds[a, b]]

    assert kind(socket, plug) == kind(plug, socket) == "plug-socket"
    assert kind(plug, pad) == "plug-finger" and kind(pad, socket) == "finger-socket"
    assert kind(table, plug) == kind(pad, table) == kind(table, link) == "table"
    assert kind(link, plug) == kind(plug, plug) == "other"


class ActionDrivenFakeEnv(FakeEnv):
    """The plug-socket contact sits 2 mm (under FakeEnv's 0.4 mm margin) plus a depth drawn
    from the reset key, which each step's first action moves by up to 0.1 mm: the deepest
    contact of an env-episode is its slot's draws and nothing else."""

    def _drawn(self, depth, t, task):
        state = self._state(t, task)
        dist = state.pipeline_state._impl.contact.dist.at[0].set(-0.0024 - depth)
        data = state.pipeline_state.replace(
            _impl=Impl(state.pipeline_state._impl.contact.replace(dist=dist))
        )
        return state.replace(pipeline_state=data, obs={"state": depth[None]})

    def reset_task(self, rng, task_index):
        return self._drawn(jax.random.uniform(rng, (), maxval=1e-3), jnp.int32(0), task_index)

    def step(self, state, action):
        depth = jnp.abs(state.obs["state"][0] + 1e-4 * action[0])
        return self._drawn(depth, state.pipeline_state.t + 1, state.pipeline_state.task)


def test_a_listed_deep_env_episode_replays_alone_to_its_depth():
    from srsa_jax.tools import nan_replay

    env = ActionDrivenFakeEnv()
    batch, length = 6, 5
    steps = 2 * batch * length * env.n_substeps
    result = nan_sweep.sweep_group(
        env, steps, batch, length, seed=3, minutes=None, print_fn=lambda *_: 0, deep_mm=0.0
    )
    listed = result["deep_episodes"]
    assert {(e["episode"], e["slot"]) for e in listed} == {(k, b) for k in (0, 1) for b in range(6)}
    replay = nan_replay.make_replay(env, batch, length, seed=3)
    depths = {}
    for entry in listed:
        replayed = max(d for _, d, _, _ in replay(entry["episode"], entry["slot"])) * 1e3
        assert abs(replayed - entry["depth_mm"]) < 1e-3, entry
        depths[entry["episode"], entry["slot"]] = replayed
    assert len({round(d, 4) for d in depths.values()}) > 6  # the draws differ by slot and episode
    record = {"batch": batch, "groups": {"automate": result}}
    deepest = nan_replay.pick_episode(record, "automate", None, None)
    assert deepest["depth_mm"] == max(e["depth_mm"] for e in listed)


def test_replay_arguments_that_cannot_work_are_one_line(tmp_path):
    import json

    import pytest

    from srsa_jax.errors import SrsaError
    from srsa_jax.tools import nan_replay

    missing = tmp_path / "none.json"
    with pytest.raises(SrsaError, match="is missing"):
        nan_replay.main(["--record", str(missing)])
    record = tmp_path / "nan-sweep.json"
    record.write_text(json.dumps({"batch": 4, "groups": {"procedural": {"deep_episodes": []}}}))
    cases = [
        (["--group", "automate"], "the record has procedural"),
        (["--group", "procedural"], "lists no deep env-episode"),
        (["--group", "procedural", "--episode", "1"], "go together"),
        (["--group", "procedural", "--episode", "1", "--slot", "9"], "batch is 4"),
    ]
    for argv, says in cases:
        with pytest.raises(SrsaError, match=says):
            nan_replay.main(["--record", str(record), *argv])


def test_a_saved_state_steps_again_to_the_same_depth(tmp_path):
    import pytest

    from srsa_jax.errors import SrsaError
    from srsa_jax.tools import nan_replay

    env = ActionDrivenFakeEnv()
    replay = nan_replay.make_replay(env, 6, 5, seed=1)
    steps, states, actions = replay(1, 4, keep=True)
    assert steps == replay(1, 4) and len(states) == len(actions) == 5
    path = tmp_path / "state.npz"
    nan_replay.save_state(path, states[2], actions[2], {"step": 3})
    state, action, meta = nan_replay.load_state(path, replay.template())
    assert meta == {"step": 3}
    _, again = replay.one_step(state, action)
    assert abs(again[1] - steps[3][1]) < 1e-9 and again[1] != steps[2][1]
    other = tmp_path / "other.npz"
    nan_replay.save_state(other, {"a": states[2].obs["state"]}, actions[2], {})
    with pytest.raises(SrsaError, match="another env"):
        nan_replay.load_state(other, replay.template())
    with pytest.raises(SrsaError, match="is missing"):
        nan_replay.load_state(tmp_path / "none.npz", replay.template())
    cut = tmp_path / "cut.npz"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(SrsaError, match="corrupt or incomplete"):
        nan_replay.load_state(cut, replay.template())
