"""How many Newton iterations each env's constraint solve takes to reach the solver's tolerance,
over scripted insertion episodes, with the exact and the zoom line search.

Under `jax.vmap` the solver's while loop runs until the slowest env of the batch stops, so a
batch pays its maximum, not each env's own count. This prints both: the per-env histogram and
the histogram of the batch maximum, at the last substep of every policy step.

    python -m srsa_jax.tools.newton_iterations --tasks procedural --episodes 1 --cap 30
"""

import argparse
import json
import time

import jax
import numpy as np
from mujoco.mjx._src import solver as _mjx_solver

from envs import scripted, solver
from envs.insertion import default_config, make_env

SEARCHES = {"exact": solver.exact_line_search, "zoom": _mjx_solver._linesearch}


def iteration_counts(env, episodes: int, seed: int) -> np.ndarray:
    """(policy steps, envs) Newton iterations of each env's last substep a policy step:
    `episodes` scripted episodes of every task of `env`, all in one batch."""
    tasks = np.repeat(np.arange(len(env.tasks), dtype=np.int32), episodes)
    keys = jax.random.split(jax.random.PRNGKey(seed), len(tasks))
    run = scripted.episode_runner(env, trace=lambda env, s: s.pipeline_state._impl.solver_niter)
    return np.asarray(run(keys, tasks)[1])


def summary(counts: np.ndarray) -> dict:
    """Histograms {iterations: how many} of the per-env counts and of each step's batch max."""

    def histogram(x):
        return {int(k): int(v) for k, v in enumerate(np.bincount(x.ravel())) if v}

    return {
        "per_env": histogram(counts),
        "batch_max": histogram(counts.max(axis=1)),
        "per_env_mean": round(float(counts.mean()), 3),
        "batch_max_mean": round(float(counts.max(axis=1).mean()), 3),
        "per_env_p99": float(np.percentile(counts, 99)),
    }


def main(argv=None) -> int:
    from srsa_jax.tasks import get_task, task_set

    parser = argparse.ArgumentParser(
        prog="python -m srsa_jax.tools.newton_iterations", description=__doc__
    )
    parser.add_argument("--tasks", default="procedural")
    parser.add_argument("--episodes", type=int, default=1, help="episodes a task")
    parser.add_argument("--cap", type=int, default=30, help="physics.iterations for the count")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--automate-dir", default=None)
    args = parser.parse_args(argv)
    tasks = [get_task(t, args.automate_dir) for t in task_set(args.tasks, args.automate_dir)]
    config = default_config()
    config.physics.iterations = args.cap
    env = make_env(tasks, config)
    result = {"tasks": args.tasks, "envs": len(tasks) * args.episodes, "cap": args.cap}
    for name, search in SEARCHES.items():
        # The env's step calls env.constraint_solve when it is traced (inside `run`).
        env.constraint_solve = lambda m, d, search=search: solver.newton_solve(m, d, search)
        t0 = time.perf_counter()
        result[name] = summary(iteration_counts(env, args.episodes, args.seed))
        print(f"{name} ({time.perf_counter() - t0:.0f} s): {result[name]}", flush=True)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    from srsa_jax.errors import run_cli

    run_cli(main, "python -m srsa_jax.tools.newton_iterations")
