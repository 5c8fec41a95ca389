"""How many plug x socket piece pairs could hold an active contact, per env and step.

The measurement behind `physics.mesh_pairs_per_plug_piece` (envs/scene.py). Rolls out
`--batch` envs of `--tasks` for one episode, even envs under the scripted insertion, odd ones
under uniform random actions, and after every policy step counts per env the pairs whose
face-axis gap (`collision._face_separation`) is within their contact margin, and for comparison the
pairs whose bounding spheres overlap. Prints the maxima and histograms, and the number of pairs
the env sends to the exact test; a maximum above that number means contacts are dropped. It
also counts the env's contacts inside their margin (the constraint rows that can push) against
`max_contact_points`, the contacts the env keeps. The largest batch mean, against
`sat_pairs_per_env`, says whether the batch-wide SAT gather fits in one round (else that
substep runs the SAT in more rounds: slower, same contacts), and the largest batch mean of
overlapping spheres, against `gap_pairs_per_env`, the same of the face-axis gap's gather.
"""

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

import srsa_jax  # noqa: F401  (sets the XLA CPU flag; before any jax computation)
from envs import collision, scene
from envs.insertion import default_config, make_env
from envs.scripted import scripted_insertion_action
from srsa_jax.config import add_override_option, apply_overrides


def _pair_counts(env, d, task_index):
    """(pairs within their margin along a face axis, pairs with overlapping spheres) of one env."""
    m = env.bank.model(task_index)
    plug, socket = np.asarray(env.index.plug_geoms), np.asarray(env.index.socket_geoms)
    pp, ss = (g.ravel() for g in np.meshgrid(plug, socket, indexing="ij"))
    dataid = np.asarray(env.bank.base.geom_dataid)

    def hulls(pair_geoms):
        stack, rows = collision.stack_hulls(m, dataid[pair_geoms])
        return collision.convex_info(m, d, stack, pair_geoms, rows)

    gap = jax.vmap(collision._face_separation)(hulls(pp), hulls(ss))
    within = gap <= m.geom_margin[pp] + m.geom_margin[ss]
    centres = jnp.linalg.norm(d.geom_xpos[pp] - d.geom_xpos[ss], axis=-1)
    spheres = centres < m.geom_rbound[pp] + m.geom_rbound[ss]
    return within.sum(), spheres.sum()


def count_pairs(env, batch: int, seed: int = 0) -> dict:
    """Per-step pair counts over one episode of `batch` envs (half scripted, half random)."""
    scripted = jnp.arange(batch) % 2 == 0
    reset_key, action_key = jax.random.split(jax.random.PRNGKey(seed))

    @jax.jit
    def run():
        state = jax.vmap(env.reset)(jax.random.split(reset_key, batch))

        def body(state, key):
            noise = jax.random.uniform(key, (batch, 6), minval=-1.0, maxval=1.0)
            action = jnp.where(scripted[:, None], scripted_insertion_action(env, state), noise)
            state = jax.vmap(env.step)(state, action)
            counts = jax.vmap(lambda d, t: _pair_counts(env, d, t))(
                state.pipeline_state, state.info["task_index"]
            )
            return state, (*counts, jax.vmap(collision.active_contacts)(state.pipeline_state))

        keys = jax.random.split(action_key, env.config.episode_length)
        return jax.lax.scan(body, state, keys)[1]

    within, spheres, active = (np.asarray(x) for x in run())
    # The batch-wide gather of touching pairs (collision._gathered) takes more than one
    # round when the batch's mean exceeds sat_pairs_per_env (these counts are over all pairs,
    # so an upper bound on the kept ones).
    # Likewise the face-axis gap's gather over the pairs with near spheres, against
    # gap_pairs_per_env (the env's sphere test adds the pair's margin, 0 on the procedural set).
    out = {
        "max_batch_mean_within_margin": round(float(within.mean(axis=1).max()), 3),
        "max_batch_mean_spheres_overlapping": round(float(spheres.mean(axis=1).max()), 3),
    }
    for name, cols in (("scripted", slice(0, None, 2)), ("random", slice(1, None, 2))):
        out[name] = {
            "max_within_margin": int(within[:, cols].max()),
            "max_spheres_overlapping": int(spheres[:, cols].max()),
            "mean_within_margin": round(float(within[:, cols].mean()), 3),
            "mean_spheres_overlapping": round(float(spheres[:, cols].mean()), 3),
            "histogram_within_margin": np.bincount(within[:, cols].ravel()).tolist(),
            "max_active_contacts": int(active[:, cols].max()),
            "histogram_active_contacts": np.bincount(active[:, cols].ravel()).tolist(),
        }
    return out


def main(argv=None) -> int:
    from srsa_jax.tasks import get_task, task_set

    parser = argparse.ArgumentParser(
        prog="python -m srsa_jax.tools.pair_count", description=__doc__
    )
    parser.add_argument("--tasks", default="procedural", help="task set or comma-separated ids")
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--automate-dir", default=None)
    add_override_option(parser, "--set", "env config")
    args = parser.parse_args(argv)
    ids = task_set(args.tasks, args.automate_dir)
    config = apply_overrides(default_config(), args.set)
    env = make_env([get_task(t, args.automate_dir) for t in ids], config)
    t0 = time.perf_counter()
    result = count_pairs(env, args.batch, args.seed)
    layout = env.layout
    result.update(
        tasks=len(ids),
        pairs=layout.num_plug_pieces * layout.num_socket_pieces,
        exact_pairs=scene.exact_mesh_pairs(config.physics, layout),
        sat_pairs_per_env=float(config.physics.sat_pairs_per_env),
        gap_pairs_per_env=float(config.physics.gap_pairs_per_env),
        max_contact_points=int(config.physics.max_contact_points),
        wall_s=round(time.perf_counter() - t0, 1),
    )
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    from srsa_jax.errors import run_cli

    run_cli(main, "python -m srsa_jax.tools.pair_count")
