"""The data-parallel learner on 4 virtual CPU devices against the same learner on 1 device.

XLA must see `--xla_force_host_platform_device_count=4` before jax starts a backend, so each
check runs `_worker` in a subprocess (appending to the caller's XLA_FLAGS) and compares there.

What is the same by construction in train.py: env slot i gets `split(key, num_envs)[i]` for any
device count (so every env starts and auto-resets identically), gradients and advantage / normaliser
statistics are averaged over equal device shards (the global mean), parameters are replicated.
The action noise is drawn per global env slot, `normal(fold_in(step_key, slot), [A])`, from one loop
key on every device. What is not: (b) PPO minibatches take `S / D` sequences from each device,
so with more than one minibatch the grouping depends on D; (c) SIL's replay is sharded and sampled
per device. The equality check therefore uses one minibatch per epoch and SIL off. Before the action
noise was drawn per global env slot (one loop key on every device), it differed by 1.5e-2 here.
"""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

import srsa_jax  # noqa: F401  (XLA flags before jax)

MODULE = "test_multidevice_learner"
DEVICES = 4
ITERATIONS = 3
LEARNING_RATE = 1e-3
TINY = [
    "num_envs=16",
    "episode_length=12",
    "ppo.horizon=8",
    "ppo.minibatch_size=128",  # = num_envs x horizon: one minibatch per epoch
    "ppo.num_epochs=2",
    f"ppo.learning_rate={LEARNING_RATE}",
    f"sil.learning_rate={LEARNING_RATE}",
    "sil.batch_size=32",
    "sil.capacity=256",
    "network.lstm_size=8",
    "network.actor_hidden_sizes=(16,)",
    "network.critic_hidden_sizes=(16,)",
]


def run_in_subprocess(
    module: str, function: str, *args, devices: int = DEVICES, timeout: int = 600
) -> dict:
    """`module.function(*args)` (a module in tests/) run in a fresh Python with `devices` virtual
    CPU devices: its JSON-able result."""
    env = dict(os.environ)
    flag = f"--xla_force_host_platform_device_count={devices}"
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + flag).strip()
    env["JAX_PLATFORMS"] = "cpu"
    script = (
        f"import sys, json; sys.path.insert(0, {os.path.dirname(__file__)!r}); "
        f"import {module} as m; print('RESULT ' + json.dumps(m.{function}(*{args!r})))"
    )
    done = subprocess.run(
        [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=timeout
    )
    assert done.returncode == 0, done.stderr[-4000:]
    line = [x for x in done.stdout.splitlines() if x.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT ") :])


# ----- inside the subprocess -----


def _flat(tree) -> list:
    import jax

    return [np.asarray(x) for x in jax.tree.leaves(tree)]


def _learner_runs(sil: bool) -> dict:
    """Trains ITERATIONS iterations on 1 and on DEVICES devices; differences and checks."""
    import jax

    from srsa_jax.agents import point_mass, train
    from srsa_jax.agents.config import default_config
    from srsa_jax.config import apply_overrides

    assert jax.local_device_count() == DEVICES, jax.devices()
    config = apply_overrides(default_config(), TINY + [f"sil.enabled={sil}"])
    env = point_mass.PointMass()
    results = {}
    for devices in (1, DEVICES):
        trainer = train.Trainer(env, config, devices)
        state = trainer.init_state(config.seed)
        initial = jax.device_get(state)  # the iteration donates (reuses) its input's buffers
        for _ in range(ITERATIONS):
            state, metrics = trainer.iteration(state)
        results[devices] = (trainer, initial, state, jax.device_get(metrics))
    _, init1, one, metrics1 = results[1]
    trainer4, init4, four, metrics4 = results[DEVICES]

    def by_slot(x):  # [D, P=1, E/D, ...] -> [E, ...]
        x = np.asarray(x)
        return x.reshape(-1, *x.shape[3:])

    replicated = (four.params, four.ppo_opt_state, four.normalizer)
    spread = max(float(np.max(np.abs(leaf - leaf[:1]), initial=0.0)) for leaf in _flat(replicated))
    initial_obs_equal = all(
        np.array_equal(by_slot(a), by_slot(b))
        for a, b in zip(_flat(init4.env_state.obs), _flat(init1.env_state.obs), strict=True)
    )
    p1, p4, p0 = (_flat(jax.tree.map(lambda x: x[0], s.params)) for s in (one, four, init1))
    param_diff = max(float(np.max(np.abs(a - b))) for a, b in zip(p1, p4, strict=True))
    param_change = max(float(np.max(np.abs(a - b))) for a, b in zip(p1, p0, strict=True))
    n1, n4 = (_flat(jax.tree.map(lambda x: x[0], s.normalizer)) for s in (one, four))
    normalizer_rel = max(
        float(np.max(np.abs(a - b) / (np.abs(a) + 1e-6))) for a, b in zip(n1, n4, strict=True)
    )
    obs_diff = max(
        float(np.max(np.abs(by_slot(a) - by_slot(b))))
        for a, b in zip(_flat(four.env_state.obs), _flat(one.env_state.obs), strict=True)
    )
    return {
        "replica_spread": spread,
        "initial_obs_equal": bool(initial_obs_equal),
        "initial_params_equal": all(
            np.array_equal(np.asarray(a)[0], np.asarray(b)[0])
            for a, b in zip(
                jax.tree.leaves(init1.params), jax.tree.leaves(init4.params), strict=True
            )
        ),
        "param_diff": param_diff,
        "param_change": param_change,
        "normalizer_rel": normalizer_rel,
        "final_obs_diff": obs_diff,
        "reward_mean": [
            float(metrics1["reward_mean"][0, 0]),
            float(metrics4["reward_mean"][0, 0]),
        ],
        "envs_per_device": trainer4.layout.envs_per_device,
        "finite": bool(all(np.all(np.isfinite(x)) for x in p4)),
    }


# ----- the tests -----


def test_four_devices_match_one_device():
    r = run_in_subprocess(MODULE, "_learner_runs", False)
    print(json.dumps(r))
    assert r["envs_per_device"] == 4
    assert r["initial_obs_equal"] and r["initial_params_equal"]
    assert r["replica_spread"] == 0.0  # pmean gives every device the same bits
    # An Adam step moves a parameter by at most ~learning_rate, so after ITERATIONS x epochs
    # steps the parameters have moved by up to ~6e-3 (param_change checks the run did move).
    # Means over 4 shards instead of one batch reorder float32 sums (~1e-7 relative each), and
    # Adam's m / sqrt(v) amplifies that only where a gradient sits at the noise floor; measured:
    # 6e-8, about one float32 ulp of a parameter near 0.5. The bound, 1e-6 (a thousandth of one
    # step, ~8 ulps at 1.0), keeps a 16x margin; a different noise draw moves parameters by a
    # whole step (control test: 1.5e-2).
    assert r["param_change"] > 2 * LEARNING_RATE
    assert r["param_diff"] < 1e-3 * LEARNING_RATE, r
    assert r["normalizer_rel"] < 1e-4, r
    assert r["final_obs_diff"] < 1e-4, r
    assert abs(r["reward_mean"][0] - r["reward_mean"][1]) < 1e-5


@pytest.mark.slow  # ~60 s on 2 cores; test_four_devices_match_one_device covers the sharding
def test_four_devices_with_sil_stay_replicated_and_sample_their_own_shards():
    """SIL on: each device samples its own replay shard, so the result differs from 1 device,
    but the replicas stay bitwise identical and env slots start identically."""
    r = run_in_subprocess(MODULE, "_learner_runs", True)
    print(json.dumps(r))
    assert r["initial_obs_equal"] and r["initial_params_equal"]
    assert r["replica_spread"] == 0.0
    assert r["finite"]
