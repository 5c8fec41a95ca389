"""`make automate-scratch`: AutoMate tasks trained from scratch (PPO, AutoMate's reward and
curriculum), seeds x tasks as one population, and results/automate/scratch.{json,md} with the
paper's AutoMate success beside each task.

    python -m srsa_jax.tools.automate_scratch --out runs/automate-scratch --pause-after 25

--pause-after checkpoints and exits 0 without evaluating; the same command continues the run.
At the end every member is evaluated deterministically on its task (curriculum off: the full task).
A record already at --results with the same settings keeps its other tasks, so `--tasks 01029`,
`--tasks 01036` and `--tasks 01079` may run on three machines into one table.
"""

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

import srsa_jax  # noqa: F401  (XLA flags before jax starts a backend)
from srsa_jax import compile_cache, provenance
from srsa_jax.config import add_override_option
from srsa_jax.errors import SrsaError
from srsa_jax.io import atomic_write_json, atomic_write_text, read_json

PROG = "python -m srsa_jax.tools.automate_scratch"
# The paper's AutoMate (PPO from scratch) success (%) after 1000 epochs, dense reward (Table 2).
PAPER_AUTOMATE = {"01029": 53.4, "01036": 89.0, "01079": 74.3}
MIN_EVAL_EPISODES = 100


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default=",".join(PAPER_AUTOMATE), help="task ids, a,b,c")
    parser.add_argument("--seeds", type=int, default=5, help="seeds a task (0, 1, ...)")
    parser.add_argument("--epochs", type=float, default=1000, help="paper epochs a member")
    parser.add_argument("--preset", default="paper", help="learner preset")
    parser.add_argument("--envs", type=int, help="envs a member (default: the preset's, 256)")
    parser.add_argument("--episodes", type=int, help="evaluation episodes a member (>= 100)")
    parser.add_argument("--out", type=Path, default=Path("runs/automate-scratch"))
    parser.add_argument(
        "--pause-after", type=float, help="minutes: then checkpoint and exit 0 (no evaluation)"
    )
    parser.add_argument("--minutes", type=float, help="finish early: evaluate what it has then")
    parser.add_argument(
        "--results", type=Path, default=Path("results/automate/scratch"), help="record stem"
    )
    add_override_option(parser, "--set", "learner config")
    add_override_option(parser, "--env-set", "env config")
    args = parser.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)  # the command, for the record
    return args


def scratch_config(args: argparse.Namespace):
    """The learner config: the preset, PPO without SIL (AutoMate), the epochs, envs, episodes."""
    from srsa_jax.agents.config import PAPER_EPOCH_SAMPLES, preset_config

    config = preset_config(args.preset, ["sil.enabled=False", *args.set])
    if args.envs is not None:
        config.num_envs = args.envs
        config.ppo.minibatch_size = min(config.ppo.minibatch_size, args.envs * config.ppo.horizon)
    config.total_env_steps = max(1, math.ceil(args.epochs * PAPER_EPOCH_SAMPLES))
    config.eval.episodes = max(MIN_EVAL_EPISODES, int(config.eval.episodes))
    if args.episodes is not None:
        if args.episodes < MIN_EVAL_EPISODES:
            raise SrsaError(f"--episodes {args.episodes}: give at least {MIN_EVAL_EPISODES}")
        config.eval.episodes = args.episodes
    if args.minutes is not None:
        config.time_limit_s = 60.0 * args.minutes
    return config


def scratch_members(task_ids, seeds: int):
    """One member a (task, seed): named <task>.s<seed>, PPO from a random policy."""
    from srsa_jax.agents.population import MemberSpec
    from srsa_jax.agents.trainer import MemberInit

    return [
        MemberSpec(
            f"{task}.s{seed}",
            MemberInit(seed=seed, task_index=i, sil=False),
            {"task_id": task, "seed": seed},
        )
        for i, task in enumerate(task_ids)
        for seed in range(seeds)
    ]


# The settings two records must share for their tasks to stand in one table.
SETTINGS = ("reward", "curriculum", "sil", "epochs", "envs_per_run", "eval_episodes")


def scratch_record(summary, task_ids, config, env_config, command: str, wall_s: float) -> dict:
    """The results record: provenance, settings and per task the seeds' success (%), the paper's
    AutoMate beside it and the card, commit, date and command of the run that measured it."""
    stamp = provenance.stamp()
    tasks = {}
    for task in task_ids:
        rows = [m for m in summary.members if m["task_id"] == task]
        rates = [100.0 * m["eval"]["success_rate"] for m in rows]
        tasks[task] = {
            "seeds": [m["seed"] for m in rows],
            "success": rates,
            "mean": float(np.mean(rates)),
            "std": float(np.std(rates)),
            "paper_automate": PAPER_AUTOMATE.get(task),
            **{k: stamp[k] for k in ("card", "commit", "date")},
            "command": command,
        }
    return {
        **stamp,
        "command": command,
        "reward": str(env_config.reward_mode),
        "curriculum": bool(env_config.curriculum.enabled),
        "sil": False,
        "epochs": summary.epochs,
        "envs_per_run": int(config.num_envs),
        "members": len(summary.members),
        "eval_episodes": int(config.eval.episodes),
        "eval_deterministic": True,
        "wall_minutes_last_stage": round(wall_s / 60.0, 2),
        "env_steps_per_s": summary.env_steps_per_s,
        "tasks": tasks,
    }


def merge_records(old: dict | None, new: dict) -> dict:
    """`new` with the tasks of `old` that it did not run, where both were measured with the same
    settings (so the three tasks may run on three machines); `new` alone otherwise."""
    if not old or any(old.get(k) != new.get(k) for k in SETTINGS):
        return new
    tasks = {t: row for t, row in old.get("tasks", {}).items() if t not in new["tasks"]}
    return {**new, "tasks": {**tasks, **new["tasks"]}}


def scratch_markdown(record: dict) -> str:
    lines = [
        "# AutoMate tasks from scratch (PPO, AutoMate's reward and curriculum)",
        "",
        f"{record['epochs']:g} paper epochs, {record['envs_per_run']} envs a run, "
        f"{record['eval_episodes']} deterministic evaluation episodes a run (curriculum off). "
        f"Last run: {record['card']}, commit {record['commit']}, {record['date']}: "
        f"`{record['command']}`",
        "",
        "| task | success per seed (%) | mean (std over seeds) | AutoMate (paper) | measured on |",
        "|---|---|---|---|---|",
    ]
    for task, row in record["tasks"].items():
        seeds = ", ".join(f"{r:.1f}" for r in row["success"])
        paper = "-" if row["paper_automate"] is None else f"{row['paper_automate']:.1f}"
        where = f"{row.get('card', record['card'])}, {str(row.get('commit', ''))[:7]}, "
        where += str(row.get("date", record["date"]))
        lines.append(
            f"| {task} | {seeds} | {row['mean']:.1f} ({row['std']:.1f}) | {paper} | {where} |"
        )
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace, make_env=None) -> int:
    """Trains (or continues) the population; writes the record unless it paused."""
    from envs.insertion import reward_config
    from srsa_jax.agents.population import train_population
    from srsa_jax.tasks import task_set

    if args.seeds < 1:
        raise SrsaError(f"--seeds {args.seeds}: give at least 1")
    if args.pause_after is not None and args.pause_after < 0:
        raise SrsaError(f"--pause-after {args.pause_after}: give minutes >= 0")
    task_ids = task_set(args.tasks)
    config = scratch_config(args)
    env_config = reward_config("automate", args.env_set)
    members = scratch_members(task_ids, args.seeds)
    started = time.time()
    pause_at = None if args.pause_after is None else started + 60.0 * args.pause_after
    print(f"building the env of {len(task_ids)} tasks; {len(members)} members", flush=True)
    if make_env is None:
        from envs import make_env
    env = make_env(list(task_ids), env_config)
    summary = train_population(
        env,
        config,
        members,
        args.out,
        resume=True,
        print_fn=lambda line: print(line, flush=True),
        pause_at=pause_at,
    )
    if summary.paused:
        print(
            f"paused at {summary.epochs:g} of {args.epochs:g} epochs; checkpoint in {args.out}: "
            "the same command continues it",
            flush=True,
        )
        return 0
    command = f"{PROG} " + " ".join(args.argv)
    record = scratch_record(summary, task_ids, config, env_config, command, time.time() - started)
    stem = Path(args.results)
    if stem.with_suffix(".json").is_file():
        record = merge_records(read_json(stem.with_suffix(".json"), "scratch record"), record)
    atomic_write_json(stem.with_suffix(".json"), record)
    atomic_write_text(stem.with_suffix(".md"), scratch_markdown(record))
    for task, row in record["tasks"].items():
        paper = row["paper_automate"]
        print(f"{task}: {row['mean']:.1f} ({row['std']:.1f}) %; paper AutoMate {paper}")
    print(f"record in {stem.with_suffix('.json')} and .md", flush=True)
    return 0


def main(argv=None) -> int:
    args = parse_args(argv)
    compile_cache.enable()
    return run(args)


if __name__ == "__main__":
    from srsa_jax.errors import run_cli

    run_cli(main, PROG)
