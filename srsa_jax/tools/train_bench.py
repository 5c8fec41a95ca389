"""`make bench-train`: training env steps/s (rollout + GAE + PPO epochs + SIL) on this backend.

Uses the insertion env (envs.make_env) when it is importable, else the point-mass test env.
A benchmark script, not a test: it prints, it asserts nothing.

    python -m srsa_jax.tools.train_bench [--task ID] [--envs 1024 4096] [--iterations 5] [--no-sil]
"""

import argparse
import json

import jax

import srsa_jax  # noqa: F401  (XLA flags before jax starts a backend)
from srsa_jax.agents import point_mass
from srsa_jax.agents.config import preset_config
from srsa_jax.agents.trainer import MemberInit
from srsa_jax.config import add_override_option
from srsa_jax.tools.timing import time_trainer


def make_env(task: str | None, use_point_mass: bool):
    if not use_point_mass:
        try:
            import envs
        except ImportError:
            envs = None
        if envs is not None and hasattr(envs, "make_env"):
            from srsa_jax.tasks.registry import list_task_ids

            task_id = task or list_task_ids("procedural")[0]
            env = envs.make_env([task_id], envs.default_config())
            return env, task_id
    return point_mass.PointMass(), "point_mass"


def bench_one(env, num_envs: int, iterations: int, sil: bool, overrides) -> dict:
    config = preset_config("gpu", overrides)
    config.num_envs = num_envs
    config.ppo.minibatch_size = min(config.ppo.minibatch_size, num_envs * config.ppo.horizon)
    config.sil.enabled = sil
    timed, _, _ = time_trainer(env, config, [MemberInit(seed=0)], iterations)
    return {
        "num_envs": num_envs,
        "devices": timed["devices"],
        "sil": sil,
        "init_s": timed["init_s"],
        "first_iteration_s (compile)": timed["first_iteration_s"],
        "iteration_s": timed["iteration_s"],
        "env_steps_per_s": timed["env_steps_per_s"],
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", help="insertion task id (default: the first procedural task)")
    parser.add_argument("--envs", type=int, nargs="+")
    parser.add_argument("--iterations", type=int, default=5)
    parser.add_argument("--no-sil", action="store_true")
    parser.add_argument("--point-mass", action="store_true", help="bench the tiny test env")
    add_override_option(parser, "--set", "learner config")
    parser.add_argument("--json", help="write the results to this file")
    args = parser.parse_args(argv)
    env, name = make_env(args.task, args.point_mass)
    backend = jax.default_backend()
    sizes = args.envs or ([1024, 4096] if backend == "gpu" else [16])
    print(f"bench-train: env {name}, backend {backend}, devices {jax.devices()}")
    results = []
    for n in sizes:
        r = bench_one(env, n, args.iterations, not args.no_sil, args.set)
        results.append(r)
        print(json.dumps(r))
    if args.json:
        from srsa_jax.io import atomic_write_json

        atomic_write_json(args.json, {"env": name, "backend": backend, "results": results})


if __name__ == "__main__":
    from srsa_jax.errors import run_cli

    run_cli(main, "python -m srsa_jax.tools.train_bench")
