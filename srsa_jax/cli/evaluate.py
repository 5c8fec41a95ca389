"""`srsa eval`: deterministic success rate of a saved policy on a task, with a Wilson interval."""

import argparse
import math
import time
from pathlib import Path

from srsa_jax.config import add_override_option

EVAL_CHUNKS = 5  # progress lines: the episodes run in this many batches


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
    p.add_argument("--reward", default="dense", help="dense | sparse | automate (the return's)")
    p.add_argument("--json", type=Path, help="also write the result to this JSON file")
    add_override_option(p, "--env-set", "env config")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import envs
    from envs.insertion import reward_config
    from srsa_jax.agents.checkpoint import load_policy_params
    from srsa_jax.agents.evaluate import evaluate_policy
    from srsa_jax.errors import SrsaError

    if args.episodes <= 0:
        raise SrsaError(f"--episodes {args.episodes}: give a positive number of episodes")
    import jax

    from srsa_jax.progress import Heartbeat, format_duration

    params = load_policy_params(args.policy)
    env_config = reward_config(args.reward, args.env_set)
    with Heartbeat(f"building the env of {args.task}") as beat:
        beat.say(f"building the env of {args.task} (an AutoMate task is decomposed the first time)")
        env = envs.make_env([args.task], env_config)
        chunk = math.ceil(args.episodes / EVAL_CHUNKS)
        beat.say(
            f"evaluating {args.episodes} episodes, {chunk} at a time, on "
            f"{jax.default_backend()}; the first batch waits for the compile (minutes on a "
            "CPU, about a minute on a GPU)"
        )
        beat.set("compiling the env and the evaluation rollout")
        start = time.monotonic()
        first = []  # (time, episodes) after the first batch, which holds the compile

        def progress(done, total, successes):
            now = time.monotonic()
            left = None
            if first:
                left = (total - done) * (now - first[0]) / max(done - first[1], 1)
            else:
                first.extend((now, done))
            beat.say(
                f"  {done}/{total} episodes, {successes} successes, "
                f"{format_duration(time.monotonic() - start)} so far, left {format_duration(left)}"
            )
            beat.set("evaluating")

        result = evaluate_policy(
            env,
            params,
            args.episodes,
            args.seed,
            episode_length=int(env_config.episode_length),
            chunk=chunk,
            progress=progress,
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
