"""`make bench-population`: a population of P members x E envs against one solo run, same call.

Env steps/s while training (rollout + GAE + PPO + SIL, all members), the first iteration's time
(compile) and peak GPU memory. Members take the set's tasks in order. A benchmark, not a test.

    python -m srsa_jax.tools.population_bench --tasks procedural --envs-per-member 256 \
        --solo-envs 4096 --json results/bench/population.json
"""

import argparse
import sys
import time

import srsa_jax  # noqa: F401  (XLA flags before jax starts a backend)
from srsa_jax import provenance
from srsa_jax.agents import point_mass
from srsa_jax.agents.config import preset_config
from srsa_jax.agents.trainer import MemberInit
from srsa_jax.config import add_override_option
from srsa_jax.io import atomic_write_json
from srsa_jax.tools.timing import time_trainer


def learner_config(envs: int, overrides) -> object:
    config = preset_config("paper", overrides)
    config.num_envs = envs
    return config


def time_population(env, config, tasks: list[int], iterations: int) -> dict:
    inits = [MemberInit(seed=i, task_index=t) for i, t in enumerate(tasks)]
    timed, _, _ = time_trainer(env, config, inits, iterations)
    return {
        "members": len(tasks),
        "envs_per_member": config.num_envs,
        "init_s": round(timed["init_s"], 1),
        "compile_s": round(timed["first_iteration_s"], 1),
        "iteration_s": round(timed["iteration_s"], 3),
        "env_steps_per_s": round(timed["env_steps_per_s"]),
        "peak_memory_gb": timed["peak_memory_gb"],
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default="procedural", help="task set or comma-separated ids")
    parser.add_argument("--members", type=int, help="default: one per task of the set")
    parser.add_argument("--envs-per-member", type=int, default=256)
    parser.add_argument("--solo-envs", type=int, default=4096, help="0: no solo run")
    parser.add_argument("--iterations", type=int, default=5)
    parser.add_argument("--point-mass", action="store_true", help="the learner alone (tiny env)")
    add_override_option(parser, "--set", "learner config")
    parser.add_argument("--json", help="write the record here")
    args = parser.parse_args(argv)
    if args.point_mass:
        cfg = point_mass.default_config()
        cfg.num_tasks = 4
        env, names = point_mass.PointMass(cfg), ["point_mass"]
        count = args.members or 117
        tasks = [i % 4 for i in range(count)]
    else:
        from envs import make_env
        from srsa_jax.tasks.registry import task_set

        names = task_set(args.tasks)
        count = min(args.members or len(names), len(names))
        names = names[:count]
        t0 = time.time()
        print(f"building the env of {len(names)} tasks (minutes for a large set)", flush=True)
        env = make_env(names)
        print(f"env built in {time.time() - t0:.0f} s", flush=True)
        tasks = list(range(count))
    record = {**provenance.stamp(), "tasks": args.tasks, "point_mass": args.point_mass}
    pop = time_population(
        env, learner_config(args.envs_per_member, args.set), tasks, args.iterations
    )
    print("population", pop, flush=True)
    record.update(pop)
    if args.solo_envs:
        solo = time_population(env, learner_config(args.solo_envs, args.set), [0], args.iterations)
        print("solo", solo, flush=True)
        record.update({f"solo_{k}": v for k, v in solo.items()})
    record["command"] = "python -m srsa_jax.tools.population_bench " + " ".join(
        sys.argv[1:] if argv is None else argv
    )
    if args.json:
        atomic_write_json(args.json, record)
    print(record)


if __name__ == "__main__":
    main()
