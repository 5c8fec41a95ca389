"""`srsa render`: a video (and a PNG strip) of a scripted or learned policy on one task."""

import argparse
from pathlib import Path

from srsa_jax.config import add_override_option, apply_overrides


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "render", help="render a rollout of a policy on a task to an mp4 (and a PNG strip)"
    )
    parser.add_argument("--task", required=True, help="task id (see `srsa tasks list`)")
    parser.add_argument(
        "--policy", default="scripted", help="'scripted' (the scripted insertion) or a policy path"
    )
    parser.add_argument("--out", required=True, type=Path, help="the mp4 to write")
    parser.add_argument("--episodes", type=int, default=1, help="episodes, one after another")
    parser.add_argument("--png", type=Path, default=None, help="also a strip of 8 frames")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=None, help="policy steps (default: episode)")
    parser.add_argument("--width", type=int, default=None)
    parser.add_argument("--height", type=int, default=None)
    parser.add_argument("--automate-dir", default=None, help="the AutoMate directory")
    add_override_option(parser, "--set", "env config", "reset.start_height=(0.0,0.005)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    # Heavy imports here, so `srsa --help` stays fast; envs.render picks the GL backend.
    from envs.insertion import default_config, make_env
    from srsa_jax import render
    from srsa_jax.tasks import get_task

    # Clear errors before building and compiling the env.
    render.gl_backend()
    if args.policy != "scripted" and not Path(args.policy).exists():
        render.resolve_policy(None, args.policy)  # raises the no-such-checkpoint error
    cfg = render.default_config()
    if args.width:
        cfg.width = args.width
    if args.height:
        cfg.height = args.height
    env_config = apply_overrides(default_config(), args.set)
    task = get_task(args.task, args.automate_dir)
    print(f"building and compiling the env of {task.id} ...", flush=True)
    env = make_env(task, env_config)
    result = render.render_policy(
        task.id, policy=args.policy, out=args.out, episodes=args.episodes, png=args.png,
        seed=args.seed, steps=args.steps, config=cfg, env=env,
    )  # fmt: skip
    outcome = ", ".join("success" if s else "no success" for s in result.success)
    print(
        f"wrote {result.video} ({args.episodes} x {result.frames} frames of "
        f"{result.frame_shape[1]}x{result.frame_shape[0]}, GL {result.backend}; {outcome})"
    )
    if result.strip is not None:
        print(f"wrote {result.strip}")
    return 0
