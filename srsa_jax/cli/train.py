"""`srsa train`: train a specialist (or fine-tune one with --init) on an insertion task."""

import argparse
from pathlib import Path

from srsa_jax.config import add_override_option


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "train",
        help="train a PPO+SIL policy on a task",
        description="Train a recurrent PPO + SIL policy on one insertion task (seed Table 1).",
    )
    p.add_argument("--task", required=True, help="task id (see `srsa tasks list`)")
    p.add_argument("--preset", default="gpu", help="gpu (4096 envs) or cpu-smoke (8 envs)")
    p.add_argument("--envs", type=int, help="number of parallel envs (overrides the preset)")
    p.add_argument("--steps", type=int, help="total env steps")
    p.add_argument("--seed", type=int, help="random seed")
    p.add_argument(
        "--minutes", type=float, help="wall-clock budget, compilation included (then eval + save)"
    )
    p.add_argument(
        "--reward",
        default="dense",
        help="dense (keypoint) | sparse (success once) | automate (AutoMate's SDF + imitation "
        "reward with its start-height curriculum)",
    )
    p.add_argument(
        "--init", type=Path, help="start from this policy checkpoint (run or step folder)"
    )
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--no-sil", action="store_true", help="plain PPO (the AutoMate baseline)")
    p.add_argument("--out", type=Path, help="run folder (default runs/<task>)")
    add_override_option(p, "--set", "learner config")
    add_override_option(p, "--env-set", "env config")
    p.set_defaults(func=run)


def learner_config(args: argparse.Namespace):
    """The learner config from defaults, the preset, --set and the shorthand flags."""
    from srsa_jax.agents.config import preset_config

    config = preset_config(args.preset, args.set)
    if args.envs is not None:
        config.num_envs = args.envs
        config.ppo.minibatch_size = min(config.ppo.minibatch_size, args.envs * config.ppo.horizon)
    if args.steps is not None:
        config.total_env_steps = args.steps
    if args.seed is not None:
        config.seed = args.seed
    if args.minutes is not None:
        config.time_limit_s = 60.0 * args.minutes
    if args.no_sil:
        config.sil.enabled = False
    return config


def run(args: argparse.Namespace) -> int:
    import jax

    import envs
    from envs.insertion import reward_config
    from srsa_jax.agents.train import train
    from srsa_jax.progress import Heartbeat

    config = learner_config(args)
    env_config = reward_config(args.reward, args.env_set)
    config.episode_length = int(env_config.episode_length)
    out = args.out or Path("runs", args.task).absolute()
    with Heartbeat(f"building the env of {args.task}") as beat:
        beat.say(f"building the env of {args.task} (an AutoMate task is decomposed the first time)")
        env = envs.make_env([args.task], env_config)
        beat.say(
            f"compiling the env reset and the training iteration on {jax.default_backend()}: "
            "the first iteration's line comes after it (minutes on a CPU, about a minute on a GPU)"
        )
        beat.set("compiling the env reset and the training iteration")

        def say(line):
            beat.say(line)
            if line.startswith("it "):
                beat.set("training (with evaluations and saves)")

        summary = train(
            env,
            config,
            out,
            init_path=args.init,
            resume=args.resume,
            extra_meta={"task_id": args.task, "env_config": env_config.to_dict()},
            print_fn=say,
        )
    rate = summary.eval_success_rate
    steady = summary.steady_env_steps_per_s
    # the log lines' rate: the windows after the first (the compile), evaluations excluded
    after_compile = "" if steady is None else f", {steady:,.0f}/s after the first window"
    print(
        f"done: {summary.env_steps:,} env steps in {summary.wall_time_s:.0f} s "
        f"({summary.env_steps_per_s:,.0f}/s overall{after_compile}); deterministic success "
        f"{'n/a' if rate is None else f'{rate:.3f}'}; best {summary.best_checkpoint}; "
        f"summary {out}/summary.json"
    )
    return 0
