"""`make bench-learner`: learner throughput in f32 and bf16, and (--easy-task) how fast it learns.

Stages (--only, comma-separated; default point-mass,procedural, plus easy-task with --easy-task):
  point-mass  learner samples/s on the point-mass env, whose physics costs next to nothing: solo
              runs at the gpu preset (--solo-envs) and populations at the paper preset (--members
              x --envs-per-member), each in every --dtypes compute dtype (network.compute_dtype)
  procedural  training env steps/s of a population over the procedural set (member i on task i)
  easy-task   --seeds members on the easy task at --easy-preset (gpu: 4096 envs a seed; paper:
              256, the paper's epoch), evaluated every --eval-every iterations: env steps to
              --target deterministic success per seed, under easy_task.<--easy-dtype> of the
              record (easy_task.paper-<dtype> for the paper preset)
Writes <out>/learner.json and learner.md (provenance stamp and command) after every run; runs of
a learner.json of the same commit and card that this call does not repeat are kept. A run whose
estimate no longer fits --minutes is skipped and said so. On a CPU the sizes are tiny.

    python -m srsa_jax.tools.learner_bench --out results/bench [--only point-mass] [--minutes 8]
"""

import argparse
import math
import sys
import time
from pathlib import Path

import jax

import srsa_jax  # noqa: F401  (XLA flags before jax starts a backend)
from srsa_jax import provenance
from srsa_jax.agents import networks, point_mass
from srsa_jax.agents.config import preset_config
from srsa_jax.agents.trainer import MemberInit
from srsa_jax.config import add_override_option
from srsa_jax.errors import SrsaError
from srsa_jax.io import atomic_write_json, atomic_write_text, read_json
from srsa_jax.tools.timing import time_trainer

STAGES = ("point-mass", "procedural", "easy-task")
EASY_TASK = "round8-w12-d15-c0.50-f0.5"
# Seconds a run needs on one H100 (compile included), to skip what cannot fit the budget.
NEED_S = {"point-mass": 90.0, "procedural": 150.0, "env-build": 70.0, "easy-task": 240.0}
# The sizes an option left out takes: on a GPU, and with --cpu-smoke (the default on a CPU).
GPU_SIZES = {
    "solo_envs": "4096,16384",
    "members": "64",
    "envs_per_member": 256,
    "procedural_members": 117,
    "iterations": 5,
    "easy_envs": None,  # the --easy-preset's num_envs (gpu 4096, paper 256)
    "step_cap": 40e6,
}
CPU_SIZES = {
    "solo_envs": "32",
    "members": "2",
    "envs_per_member": 16,
    "procedural_members": 2,
    "iterations": 1,
    "easy_envs": 16,
    "step_cap": 16 * 32 * 4,
}


def _ints(text: str) -> list[int]:
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise SrsaError(f"{text!r} is not a comma-separated list of integers") from None


def _config(preset: str, envs: int, dtype: str, overrides) -> object:
    config = preset_config(preset, [*overrides, f"network.compute_dtype={dtype!r}"])
    config.num_envs = envs
    config.ppo.minibatch_size = min(config.ppo.minibatch_size, envs * config.ppo.horizon)
    return config


class Bench:
    """The record being built: runs keyed by name, written out after each."""

    def __init__(self, args, argv):
        self.args = args
        self.out = Path(args.out)
        self.deadline = time.monotonic() + 60.0 * args.minutes
        self.record = {**provenance.stamp(), "backend": jax.default_backend()}
        self.record["command"] = "python -m srsa_jax.tools.learner_bench " + " ".join(argv)
        self.runs: dict[str, dict] = {}
        old = self.out / "learner.json"
        if old.exists():
            previous = read_json(old)
            if all(previous.get(k) == self.record[k] for k in ("card", "commit")):
                self.runs = {r["name"]: r for r in previous.get("runs", [])}
                self.record["easy_task"] = previous.get("easy_task") or {}

    def fits(self, name: str, need_s: float) -> bool:
        left = self.deadline - time.monotonic()
        if self.args.cpu_smoke or left >= need_s:
            return True
        print(f"[learner-bench] skip {name}: needs ~{need_s:.0f} s, {left:.0f} s left", flush=True)
        return False

    def add(self, name: str, stage: str, dtype: str, timed: dict, **extra) -> None:
        name = f"{name}-{self.args.tag}" if self.args.tag else name
        run = {"name": name, "tag": self.args.tag, "stage": stage, "dtype": dtype, **extra, **timed}
        run["command"] = self.record["command"]  # runs of earlier calls keep their own
        self.runs[name] = run
        print(
            f"[learner-bench] {name}: {run['env_steps_per_s']:,.0f} samples/s, first "
            f"iteration {run['first_iteration_s']:.1f} s",
            flush=True,
        )
        self.write()

    def write(self) -> None:
        runs = list(self.runs.values())
        record = {**self.record, "runs": runs}
        learner = {}
        for r in runs:
            if r["stage"] == "point-mass":
                key = "-".join(x for x in (r["label"], r.get("tag")) if x)
                learner.setdefault(key, {})[r["dtype"]] = r["env_steps_per_s"]
        record["learner_samples_per_s"] = learner
        procedural = [r for r in runs if r["stage"] == "procedural"]
        if procedural:
            best = max(procedural, key=lambda r: r["env_steps_per_s"])
            record["training_env_steps_per_s"] = best["env_steps_per_s"]
            record["training_best_run"] = best["name"]
        if runs:
            worst = max(runs, key=lambda r: r["first_iteration_s"])
            record["first_iteration_s"] = worst["first_iteration_s"]
            record["first_iteration_run"] = worst["name"]
        self.out.mkdir(parents=True, exist_ok=True)
        atomic_write_json(self.out / "learner.json", record)
        atomic_write_text(self.out / "learner.md", markdown(record))


def point_mass_stage(bench: Bench, sizes: dict, dtypes: list[str]) -> None:
    args = bench.args
    cfg = point_mass.default_config()
    cfg.num_tasks = 4
    env = point_mass.PointMass(cfg)
    solo = [("gpu", n, 1, f"solo-{n}") for n in _ints(sizes["solo_envs"])]
    per_member = sizes["envs_per_member"]
    population = [
        ("paper", per_member, m, f"population-{m}x{per_member}") for m in _ints(sizes["members"])
    ]
    plan = solo[:1] + population + solo[1:]  # what a short budget should get first
    for preset, envs, members, label in plan:
        for dtype in dtypes:
            name = f"{label}-{dtype}"
            if not bench.fits(name, NEED_S["point-mass"]):
                continue
            config = _config(preset, envs, dtype, args.set)
            inits = [MemberInit(seed=i, task_index=i % 4) for i in range(members)]
            timed, _, _ = time_trainer(env, config, inits, sizes["iterations"])
            bench.add(name, "point-mass", dtype, timed, preset=preset, label=label)


def procedural_stage(bench: Bench, sizes: dict, dtypes: list[str]) -> None:
    if not bench.fits("procedural", NEED_S["env-build"] + NEED_S["procedural"]):
        return
    from envs import make_env
    from srsa_jax.tasks.registry import task_set

    names = task_set("procedural")[: sizes["procedural_members"]]
    t0 = time.monotonic()
    print(f"[learner-bench] building the env of {len(names)} procedural tasks", flush=True)
    env = make_env(names)
    print(f"[learner-bench] env built in {time.monotonic() - t0:.0f} s", flush=True)
    per_member = sizes["envs_per_member"]
    for dtype in dtypes:
        name = f"procedural-{len(names)}x{per_member}-{dtype}"
        if not bench.fits(name, NEED_S["procedural"]):
            continue
        config = _config("paper", per_member, dtype, bench.args.set)
        inits = [MemberInit(seed=i, task_index=i) for i in range(len(names))]
        timed, _, _ = time_trainer(env, config, inits, sizes["iterations"])
        bench.add(name, "procedural", dtype, timed, preset="paper")


def easy_task_stage(bench: Bench, sizes: dict, dtype: str) -> None:
    """Seeds 0..n-1 of the easy task as one population; evaluation every --eval-every."""
    import envs
    from envs.insertion import default_config as env_default_config
    from srsa_jax.agents.population import make_population_evaluator, population_policies
    from srsa_jax.agents.trainer import Trainer

    args = bench.args
    if not bench.fits("easy-task", NEED_S["easy-task"]):
        return
    env_config = env_default_config()
    env_config.reward_mode = "dense"
    env = envs.make_env([EASY_TASK], env_config)
    preset = args.easy_preset
    envs_per_seed = sizes["easy_envs"] or int(preset_config(preset).num_envs)
    config = _config(preset, envs_per_seed, dtype, args.set)
    config.episode_length = int(env_config.episode_length)
    seeds = list(range(args.seeds))
    trainer = Trainer(env, config, members=len(seeds))
    state = trainer.init_population([MemberInit(seed=s) for s in seeds])
    evaluate = make_population_evaluator(
        trainer.raw_env, int(config.eval.episodes), trainer.episode_length, config.success_key
    )
    samples = trainer.layout.env_steps_per_iteration  # a member's, each iteration
    cap = max(1, math.ceil(sizes["step_cap"] / samples))
    reached: list[int | None] = [None] * len(seeds)
    history, t0 = [], time.monotonic()
    result = {
        "task": EASY_TASK,
        "preset": preset,
        "dtype": dtype,
        "seeds": seeds,
        "envs": config.num_envs,
        "target": args.target,
        "eval_episodes": int(config.eval.episodes),
    }
    for it in range(1, cap + 1):
        state, metrics = trainer.iteration(state)
        if it == 1:
            jax.block_until_ready(metrics)
            result["first_iteration_s"] = round(time.monotonic() - t0, 2)
        if it % args.eval_every and it != cap:
            continue
        policies = population_policies(state)
        rates = [e["success_rate"] for e in evaluate(policies, state.settings.task_index[0], it)]
        wall = time.monotonic() - t0
        history.append(
            {"iteration": it, "env_steps": it * samples, "wall_s": round(wall, 1), "success": rates}
        )
        for m, rate in enumerate(rates):
            if reached[m] is None and rate >= args.target:
                reached[m] = it * samples
        print(
            f"[learner-bench] easy task it {it} ({it * samples:,} steps a seed, {wall:.0f} s): "
            f"deterministic success {rates}",
            flush=True,
        )
        out_of_time = time.monotonic() >= bench.deadline and not args.cpu_smoke
        if all(r is not None for r in reached) or out_of_time:
            break
    result.update(env_steps_to_target=reached, history=history, wall_s=round(wall, 1))
    result["command"] = bench.record["command"]
    key = dtype if preset == "gpu" else f"{preset}-{dtype}"  # by preset and compute dtype
    bench.record.setdefault("easy_task", {})[key] = result
    bench.write()


def markdown(record: dict) -> str:
    lines = [
        "# Learner benchmark",
        "",
        f"{record['card']}, commit {record['commit']}, {record['date']}: `{record['command']}`",
    ]
    if record.get("runs"):
        lines += [
            "",
            "| run | dtype | members x envs | samples/s | first iteration (s) | peak GB |",
            "|---|---|---|---:|---:|---:|",
        ]
    for r in record.get("runs", []):
        lines.append(
            f"| {r['name']} | {r['dtype']} | {r['members']} x {r['envs_per_member']} | "
            f"{r['env_steps_per_s']:,.0f} | {r['first_iteration_s']:.1f} | "
            f"{r.get('peak_memory_gb')} |"
        )
    for easy in (record.get("easy_task") or {}).values():
        lines += [
            "",
            f"Easy task {easy['task']} ({easy.get('preset', 'gpu')} preset, {easy['dtype']}, "
            f"{easy['envs']} envs a seed): "
            f"env steps to {easy['target']} deterministic success per seed "
            f"{easy['env_steps_to_target']} (None: not reached); first iteration "
            f"{easy.get('first_iteration_s')} s, {easy.get('wall_s')} s in all",
        ]
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/bench", help="folder of learner.json/.md")
    parser.add_argument("--only", help=f"comma-separated stages of: {', '.join(STAGES)}")
    parser.add_argument("--easy-task", action="store_true", help="add the easy-task stage")
    parser.add_argument("--minutes", type=float, default=8.0, help="budget of the whole call")
    parser.add_argument("--dtypes", default="float32,bfloat16", help="compute dtypes to time")
    parser.add_argument("--solo-envs", help="solo point-mass batches (4096,16384)")
    parser.add_argument("--members", help="point-mass population sizes (64)")
    parser.add_argument("--envs-per-member", type=int, help="population runs (256)")
    parser.add_argument("--procedural-members", type=int, help="first tasks of the set (117)")
    parser.add_argument("--iterations", type=int, help="timed after the first (5)")
    parser.add_argument("--seeds", type=int, default=3, help="easy-task members")
    parser.add_argument("--easy-dtype", default="bfloat16", help="easy-task compute dtype")
    parser.add_argument("--easy-envs", type=int, help="easy-task envs a seed (4096; paper 256)")
    parser.add_argument(
        "--easy-preset", choices=("gpu", "paper"), default="gpu", help="easy-task learner preset"
    )
    parser.add_argument("--eval-every", type=int, default=10, help="easy-task iterations")
    parser.add_argument("--target", type=float, default=0.9, help="easy-task success to reach")
    parser.add_argument("--step-cap", type=float, help="easy-task env steps a seed (40e6)")
    parser.add_argument("--tag", default="", help="suffix of run names (a --set variant)")
    parser.add_argument("--cpu-smoke", action="store_true", help="tiny sizes (default on CPU)")
    add_override_option(parser, "--set", "learner config")
    args = parser.parse_args(argv)
    stages = args.only.split(",") if args.only else ["point-mass", "procedural"]
    if args.easy_task and "easy-task" not in stages:
        stages.append("easy-task")
    unknown = sorted(set(stages) - set(STAGES))
    if unknown:
        raise SrsaError(f"unknown stage {unknown[0]!r}; use some of: {', '.join(STAGES)}")
    dtypes = [d for d in args.dtypes.split(",") if d]
    for d in [*dtypes, args.easy_dtype]:
        networks.compute_dtype_of(d)
    args.cpu_smoke = args.cpu_smoke or jax.default_backend() == "cpu"
    defaults = CPU_SIZES if args.cpu_smoke else GPU_SIZES
    sizes = {k: v if getattr(args, k) is None else getattr(args, k) for k, v in defaults.items()}
    bench = Bench(args, argv)
    print(
        f"[learner-bench] {bench.record['card']}, stages {','.join(stages)}, sizes {sizes}",
        flush=True,
    )
    if "point-mass" in stages:
        point_mass_stage(bench, sizes, dtypes)
    if "procedural" in stages:
        procedural_stage(bench, sizes, dtypes)
    if "easy-task" in stages:
        easy_task_stage(bench, sizes, args.easy_dtype)
    bench.write()
    print(f"[learner-bench] wrote {bench.out / 'learner.json'} and learner.md", flush=True)


if __name__ == "__main__":
    from srsa_jax.errors import run_cli

    run_cli(main, "python -m srsa_jax.tools.learner_bench")
