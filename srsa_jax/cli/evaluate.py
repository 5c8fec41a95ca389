"""`srsa eval`: deterministic success rate of a saved policy on a task, with a Wilson interval."""

import argparse
from pathlib import Path

from srsa_jax.config import add_override_option


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "eval",
        help="evaluate a policy's deterministic success rate on a task",
        description="Run N deterministic episodes of a saved policy and report its success rate "
        "with a Wilson 95% interval.",
    )
    p.add_argument("--task", required=True, help="task id")
    p.add_argument(
        "--policy", required=True, type=Path, help="run folder, checkpoints folder or step folder"
    )
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--reward", choices=("dense", "sparse"), default="dense")
    p.add_argument("--json", type=Path, help="also write the result to this JSON file")
    add_override_option(p, "--env-set", "env config")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import envs
    from envs.insertion import default_config as env_default_config
    from srsa_jax.agents.checkpoint import load_policy_params
    from srsa_jax.agents.evaluate import evaluate_policy
    from srsa_jax.config import apply_overrides
    from srsa_jax.errors import SrsaError

    if args.episodes <= 0:
        raise SrsaError(f"--episodes {args.episodes}: give a positive number of episodes")
    params = load_policy_params(args.policy)
    env_config = apply_overrides(env_default_config(), args.env_set)
    env_config.reward_mode = args.reward
    env = envs.make_env([args.task], env_config)
    result = evaluate_policy(
        env, params, args.episodes, args.seed, episode_length=int(env_config.episode_length)
    )
    print(
        f"{args.task}: success {result.success_rate:.3f} ({result.successes}/{result.episodes}), "
        f"95% CI [{result.ci_low:.3f}, {result.ci_high:.3f}], mean return {result.mean_return:.3f}"
    )
    if args.json:
        from srsa_jax.io import atomic_write_json

        atomic_write_json(
            args.json,
            {"task_id": args.task, "policy": args.policy, "seed": args.seed, **result.__dict__},
        )
    return 0
