"""`srsa disassembly`: scripted disassembly trajectories of a task set, one file per task."""

import argparse
import time
from pathlib import Path

from srsa_jax.config import add_override_option, apply_overrides
from srsa_jax.progress import format_duration


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "disassembly",
        help="collect scripted disassembly trajectories (for the dynamics and action features)",
    )
    parser.add_argument(
        "--tasks", required=True, help="task set (procedural, smoke, ...), an id, or ids a,b,c"
    )
    parser.add_argument("--out", required=True, type=Path, help="the dataset directory")
    parser.add_argument("--trajectories", type=int, default=100, help="successful ones a task")
    parser.add_argument("--steps", type=int, default=128, help="policy steps a trajectory")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--tasks-per-call", type=int, default=None,
        help="tasks rolled out side by side in one call (default: 1 on CPU, 64 on a GPU)",
    )  # fmt: skip
    parser.add_argument("--automate-dir", default=None, help="the AutoMate directory")
    add_override_option(parser, "--set", "disassembly config", "env.physics.iterations=6")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from envs import disassembly
    from envs.insertion import make_env
    from srsa_jax.tasks import get_task, task_set

    cfg = apply_overrides(disassembly.default_config(), args.set)
    if args.tasks_per_call is not None:
        cfg.tasks_per_call = args.tasks_per_call
    task_ids = task_set(args.tasks, args.automate_dir)
    pending = [t for t in task_ids if not (args.out / f"{t}.npz").is_file()]
    print(
        f"{len(task_ids)} tasks, {len(task_ids) - len(pending)} already in {args.out}; "
        f"{args.trajectories} trajectories of {args.steps} steps each",
        flush=True,
    )
    env = None
    if pending:
        started = time.perf_counter()
        print(f"building the env of {len(pending)} tasks ...", flush=True)
        env = make_env([get_task(t, args.automate_dir) for t in pending], cfg.env)
        print(f"built in {format_duration(time.perf_counter() - started)}; compiling on the first "
              "task", flush=True)  # fmt: skip

    def report(p: disassembly.TaskProgress) -> None:
        if p.skipped:
            return
        print(p.line(), flush=True)

    paths = disassembly.collect_disassembly(
        task_ids, args.out, num_trajectories=args.trajectories, steps=args.steps, seed=args.seed,
        config=cfg, progress=report, env=env,
    )  # fmt: skip
    failed = [t for t in task_ids if t not in paths]
    print(f"{len(paths)} of {len(task_ids)} tasks in {args.out}")
    if failed:
        print(f"no successful trajectory for {len(failed)} tasks: {', '.join(failed[:10])}")
        return 1
    return 0
