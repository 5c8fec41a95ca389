"""Benchmark of feature and predictor training at full scale (a script, never a test).

    python -m srsa_jax.features.bench [--pools PATH.npz] [--tasks 117] [--chunks 3]

Times steady-state steps of every trainer with the default configs (2000-point clouds, batch 64;
segments batch 128; F over all tasks' sampled features) on synthetic trajectories (random walks of
the dataset's shape) and the given point-cloud pools (`pools` (K, 3, P, 3) normalised; random
blobs without one), and prints ms/step and the time the default epochs would take
(docs/benchmarks.md).
"""

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import srsa_jax  # noqa: F401
from srsa_jax.errors import SrsaError, run_cli
from srsa_jax.features import actions, behavior, data, dynamics, pipeline, pointnet, predictor


def _timed(train, steps_per_log: int, chunks: int):
    """Runs `train(on_chunk)`; returns (first chunk s, steady ms/step)."""
    stamps = [time.perf_counter()]
    train(lambda *_: stamps.append(time.perf_counter()))
    durations = np.diff(stamps)
    steady = durations[1:].mean() if len(durations) > 1 else durations[0]
    return float(durations[0]), float(steady / steps_per_log * 1e3)


def load_pools(path: str) -> np.ndarray:
    """The (K, 3, P, 3) point-cloud pools saved under the key "pools" of an .npz."""
    try:
        with np.load(path) as saved:
            pools = saved["pools"] if "pools" in saved.files else None
            keys = saved.files
    except (OSError, ValueError) as err:
        raise SrsaError(
            f"--pools {path} cannot be read ({err}): give an .npz with 'pools'"
        ) from None
    if pools is None:
        raise SrsaError(f"--pools {path} has no array 'pools' (it has {', '.join(keys) or 'none'})")
    if pools.ndim != 4 or pools.shape[1] != 3 or pools.shape[3] != 3:
        raise SrsaError(f"--pools {path}: 'pools' has shape {pools.shape}, expected (K, 3, P, 3)")
    return pools.astype(np.float32)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--pools", default=None)
    parser.add_argument("--tasks", type=int, default=117)
    parser.add_argument("--chunks", type=int, default=3)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    config = pipeline.default_config()
    if args.pools:
        pools = load_pools(args.pools)[: args.tasks]
    else:
        pools = rng.normal(size=(args.tasks, 3, 4000, 3)).astype(np.float32)
    num_tasks = pools.shape[0]
    states = np.cumsum(rng.normal(size=(num_tasks, 100, 128, 7)), axis=2).astype(np.float32)
    acts = rng.uniform(-1, 1, size=(num_tasks, 100, 128, 6)).astype(np.float32)
    batch = data.TrajectoryBatch(jnp.asarray(states / 10), jnp.asarray(acts))
    print(f"device {jax.devices()[0].device_kind}, {num_tasks} tasks, pool {pools.shape[2]} points")
    key = jax.random.PRNGKey(0)
    parts = pools.reshape(-1, *pools.shape[2:])

    rows = []
    for name, module_config, steps_per_epoch, run in [
        ("geometry", config.geometry, -(-len(parts) // config.geometry.batch_size),
         lambda c, cb: pointnet.train_geometry(key, parts, c, cb)),
        ("dynamics", config.dynamics, -(-num_tasks * 100 // 128),
         lambda c, cb: dynamics.train_dynamics(key, batch, c, cb)),
        ("action", config.action, -(-num_tasks * 100 // 128),
         lambda c, cb: actions.train_actions(key, batch, c, cb)),
        ("behavior", config.behavior, -(-num_tasks * 100 // 128),
         lambda c, cb: behavior.train_behavior(key, batch, c, cb)),
    ]:  # fmt: skip
        steps_per_log = 50
        trial = module_config.copy_and_resolve_references()
        trial.steps_per_log = steps_per_log
        trial.epochs = max(1, -(-steps_per_log * args.chunks // steps_per_epoch))
        first, ms = _timed(lambda cb, c=trial, r=run: r(c, cb), steps_per_log, args.chunks)
        total = module_config.epochs * steps_per_epoch * ms / 1e3
        rows.append((name, first, ms, module_config.epochs, steps_per_epoch, total))

    # F with encoder fine-tuning: features of every task sampled at each step.
    encoders_config = config
    task_data = pipeline.TaskData(
        task_ids=tuple(f"t{i}" for i in range(num_tasks)),
        pools=jnp.asarray(pools),
        states=batch.states,
        actions=batch.actions,
        fingertip_pos=batch.states[..., :3],
    )
    init = pointnet.make_autoencoder(config.geometry).init(key, jnp.zeros((1, 16, 3)))
    seg = data.sample_segments(key, batch.states, batch.actions, 2, config.dynamics.horizon)
    encoder_params = {
        "geometry": init["params"]["encoder"],
        "dynamics": dynamics.make_model(config.dynamics, 7).init(key, seg)["params"]["encoder"],
        "action": actions.make_model(config.action, 6).init(key, seg)["params"]["encoder"],
    }
    success = rng.uniform(size=(num_tasks, num_tasks)).astype(np.float32)
    ids = task_data.task_ids
    matrix = data.TransferMatrix(success, np.ones_like(success), ids, ids)
    pairs = predictor.make_pairs(matrix, ids, ids)
    predictor_config = predictor.default_config()
    feature_fn = pipeline.training_feature_fn(task_data, encoders_config, predictor_config)
    steps_per_epoch = -(-len(pairs.source) // predictor_config.batch_size)
    trial = predictor_config.copy_and_resolve_references()
    trial.steps_per_log = 10
    trial.epochs = max(1, -(-10 * args.chunks // steps_per_epoch))
    first, ms = _timed(
        lambda cb: predictor.train_predictor(pairs, feature_fn, encoder_params, trial, cb),
        10,
        args.chunks,
    )
    total = predictor_config.epochs * steps_per_epoch * ms / 1e3
    rows.append(("predictor", first, ms, predictor_config.epochs, steps_per_epoch, total))

    print(f"{'model':10s} {'compile+1st s':>13s} {'ms/step':>8s} {'epochs':>7s} "
          f"{'steps/ep':>8s} {'default run':>11s}")  # fmt: skip
    for name, first, ms, epochs, per_epoch, total in rows:
        print(f"{name:10s} {first:13.1f} {ms:8.3f} {epochs:7d} {per_epoch:8d} {total / 60:9.1f} m")


if __name__ == "__main__":
    run_cli(main, "python -m srsa_jax.features.bench")
