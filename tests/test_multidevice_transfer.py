"""The transfer matrix sharded over 4 virtual CPU devices equals the 1-device matrix.

transfer.make_chunk_rollout shard_maps the slot axis of every chunk over a mesh of the local
devices; every slot is an independent episode seeded by (seed, episode) alone, so the sharded
matrix must count the same successes and the same returns (to float32 rounding of the policy's
batched matmuls, whose batch is a quarter as wide per device).
"""

import json

import numpy as np
from test_multidevice_learner import DEVICES, run_in_subprocess

SOURCES = 3
EPISODES = 12
SEED = 4
CHUNK = 16  # slots per chunk, split 4 ways; several chunks per run


def _matrices() -> dict:
    """The toy 3 x 3 matrix with the learner's tiny LSTM actors on 1 device and on DEVICES."""
    import jax
    import test_transfer as t

    import srsa_jax  # noqa: F401
    from srsa_jax import transfer

    assert jax.local_device_count() == DEVICES, jax.devices()
    sources = [
        transfer.Source(task, params)
        for task, params in zip(t.TOY_IDS, t.tiny_learner_policies(SOURCES), strict=True)
    ]
    out = {}
    for name, devices in (("one", jax.local_devices()[:1]), ("all", jax.local_devices())):
        result = transfer.evaluate_transfer(
            sources,
            t.TOY_IDS,
            t.ToyMultiTaskEnv(t.TOY_IDS),
            transfer.TransferConfig(EPISODES, SEED, CHUNK),
            devices=devices,
        )
        out[name] = {
            "success_sum": result.success_sum.tolist(),
            "counts": result.counts.tolist(),
            "return_sum": result.return_sum.tolist(),
        }
    # The chunk program really runs on every device: its outputs are split over all of them.
    mesh = transfer.local_mesh()
    layout = transfer.plan_layout(SOURCES, len(t.TOY_IDS), EPISODES, CHUNK, mesh.size)
    rollout = transfer.make_chunk_rollout(
        t.ToyMultiTaskEnv(t.TOY_IDS),
        transfer.default_policy_fns(),
        t.EPISODE_LENGTH,
        mesh,
        layout.slots_per_source,
    )
    shape = (layout.sources_per_chunk, layout.queue)
    stacked = jax.tree.map(lambda *x: np.stack(x), *[s.params for s in sources])
    zeros = np.zeros(shape, np.int32)
    outcome = rollout(stacked, zeros, zeros, np.ones(shape, bool), np.uint32(0))
    out["output_devices"] = len(outcome.success.sharding.device_set)
    out["slots_per_source"] = layout.slots_per_source
    return out


def test_sharded_matrix_on_four_devices_equals_one_device():
    r = run_in_subprocess("test_multidevice_transfer", "_matrices")
    print(json.dumps(r))
    assert r["output_devices"] == DEVICES
    assert r["slots_per_source"] % DEVICES == 0
    one, four = r["one"], r["all"]
    assert four["counts"] == one["counts"] == [[EPISODES] * 3] * 3
    successes = np.array(one["success_sum"])
    assert 0 < successes.sum() < 9 * EPISODES, "the toy policies must neither all fail nor pass"
    assert four["success_sum"] == one["success_sum"]
    # Returns are sums of EPISODE_LENGTH float32 rewards of size <= 2: per-device batches may
    # round the policy's matmuls in other last bits, hence a relative 1e-5, not bitwise.
    np.testing.assert_allclose(four["return_sum"], one["return_sum"], rtol=1e-5, atol=1e-5)
