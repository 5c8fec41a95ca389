"""The first training iteration of a population with the env's kinematics against MJX's.

    python -m srsa_jax.tools.compile_bench --tasks procedural --members 117 --out results/bench

One env is built; then, for each of --kinematics (`ours`: envs.kinematics, `mjx`:
mjx.kinematics in its place), a fresh Trainer of --members members on the first tasks of the
set times its init, first iteration (trace, compile and run, without the persistent compilation
cache) and --iterations more; `--phases` cuts the first iteration into trace and lower, XLA
compile and the first run. Writes <out>/compile-bench.{json,md}: card, commit, date, command,
and per variant init_s, first_iteration_s (lower_s, compile_s, first_run_s), env_steps_per_s.
"""

import argparse
import sys
from pathlib import Path

import jax

import srsa_jax  # noqa: F401  (XLA flags before jax starts a backend)
from srsa_jax import provenance
from srsa_jax.errors import SrsaError
from srsa_jax.io import atomic_write_json, atomic_write_text

VARIANTS = ("ours", "mjx")
PHASE_KEYS = ("lower_s", "compile_s", "first_run_s")


def _use_kinematics(variant: str) -> None:
    """Points the env's two call sites (envs.insertion, envs.substep) at `variant`'s function."""
    from mujoco import mjx

    from envs import insertion, kinematics, substep

    fn = kinematics.kinematics if variant == "ours" else mjx.kinematics
    insertion.kinematics = substep.kinematics = fn


def _split_note(timed: dict) -> str:
    if PHASE_KEYS[0] not in timed:
        return ""
    lower, compile_s, run = (timed[k] for k in PHASE_KEYS)
    return f" (trace and lower {lower:.1f} s, compile {compile_s:.1f} s, run {run:.1f} s)"


def markdown(record: dict) -> str:
    lines = [
        "# First training iteration: envs.kinematics against mjx.kinematics",
        "",
        f"{record['card']}, commit {record['commit']}, {record['date']}: `{record['command']}`",
        "",
        "| kinematics | members x envs | init (s) | first iteration (s) | of which trace and lower "
        "/ compile / run (s) | env steps/s |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for r in record["runs"]:
        split = " / ".join(f"{r[k]:.1f}" for k in PHASE_KEYS) if PHASE_KEYS[0] in r else "-"
        lines.append(
            f"| {r['kinematics']} | {r['members']} x {r['envs_per_member']} | {r['init_s']:.1f} "
            f"| {r['first_iteration_s']:.1f} | {split} | {r['env_steps_per_s']:,.0f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    from envs import make_env
    from srsa_jax.agents.config import preset_config
    from srsa_jax.agents.trainer import MemberInit
    from srsa_jax.tasks.registry import task_set
    from srsa_jax.tools.timing import time_trainer

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", default="procedural", help="task set (srsa tasks list)")
    p.add_argument("--members", type=int, default=117, help="members, on the set's first tasks")
    p.add_argument("--envs-per-member", type=int, default=256)
    p.add_argument("--preset", default="paper", help="agent preset")
    p.add_argument("--kinematics", default=",".join(VARIANTS), help="ours,mjx (in this order)")
    p.add_argument("--iterations", type=int, default=2, help="iterations timed after the first")
    p.add_argument("--out", type=Path, default=Path("results/bench"))
    p.add_argument(
        "--phases", action="store_true", help="time trace and lower, compile and run apart"
    )
    args = p.parse_args(argv)
    variants = [v for v in args.kinematics.split(",") if v]
    if not variants or any(v not in VARIANTS for v in variants):
        raise SrsaError(f"--kinematics {args.kinematics!r}: use a list of {', '.join(VARIANTS)}")
    names = task_set(args.tasks)[: args.members]
    if args.members < 1 or len(names) < args.members:
        raise SrsaError(f"--members {args.members}: the set {args.tasks!r} has {len(names)} tasks")
    config = preset_config(args.preset, [])
    config.num_envs = args.envs_per_member
    config.ppo.minibatch_size = min(config.ppo.minibatch_size, config.num_envs * config.ppo.horizon)
    print(f"[compile-bench] building the env of {len(names)} tasks", flush=True)
    env = make_env(names)
    record = {
        **provenance.stamp(),
        "command": "python -m srsa_jax.tools.compile_bench "
        + " ".join(sys.argv[1:] if argv is None else argv),
        "runs": [],
    }
    inits = [MemberInit(seed=i, task_index=i) for i in range(len(names))]
    for variant in variants:
        _use_kinematics(variant)
        jax.clear_caches()
        timed, _, _ = time_trainer(env, config, inits, args.iterations, args.phases)
        record["runs"].append({"kinematics": variant, **timed})
        print(
            f"[compile-bench] {variant}: init {timed['init_s']:.1f} s, first iteration "
            f"{timed['first_iteration_s']:.1f} s{_split_note(timed)}, "
            f"{timed['env_steps_per_s']:,.0f} env steps/s",
            flush=True,
        )
        args.out.mkdir(parents=True, exist_ok=True)
        atomic_write_json(args.out / "compile-bench.json", record)
        atomic_write_text(args.out / "compile-bench.md", markdown(record))
    _use_kinematics("ours")


if __name__ == "__main__":
    try:
        main()
    except SrsaError as e:
        sys.exit(f"compile_bench: {e}")
