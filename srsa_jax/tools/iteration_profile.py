"""Where one training iteration's time goes: its phases compiled and timed one at a time.

    python -m srsa_jax.tools.iteration_profile --tasks procedural --members 117 \
        --envs-per-member 256 --json results/bench/iteration-profile.json [--trace DIR]

Phases (each a pmapped, member-vmapped piece of `Trainer._iteration`): the rollout (env and actor
steps, then the critic over the rollout), the normaliser update with GAE and the cut into LSTM
sequences, the PPO mini-epochs, and the SIL phase (episode ring, replay flush, priorities,
updates); then the whole compiled iteration (donated state, as training runs it) and the
deterministic evaluation of every member. Times are medians of --repeats calls after a first
(compiling) call. `--trace DIR` also writes a jax.profiler trace of one whole iteration
and the compiled iteration's text beside it, so `python -m srsa_jax.tools.profile DIR` charges
the device time to Python functions (set `XLA_FLAGS=--xla_gpu_enable_command_buffer=` for the
call, so the kernels show).
"""

import argparse
import statistics
import sys
import time
from pathlib import Path

import jax

import srsa_jax  # noqa: F401  (XLA flags before jax starts a backend)
from srsa_jax import compile_cache, provenance
from srsa_jax.config import add_override_option

PHASES = ("rollout", "ppo_data", "ppo", "sil")


def phase_functions(trainer) -> dict:
    """The pieces of one iteration as separate pmapped functions of (state, ...)."""
    from srsa_jax.agents.trainer import DEVICE_AXIS

    def keys(state):  # the iteration's own rollout and learning keys
        return trainer.iteration_keys(state.rng)[:2]

    def rollout(state):
        return trainer._rollout(state, keys(state)[0])[1]

    def ppo_data(state, rollout):
        return jax.vmap(trainer._ppo_data)(state, rollout)

    def ppo(state, normalizer, data):
        def one(params, opt_state, norm, batch, key):
            return trainer._ppo_update(params, opt_state, norm, batch, trainer.learn_keys(key)[0])

        return jax.vmap(one)(state.params, state.ppo_opt_state, normalizer, data, keys(state)[1])[
            :2
        ]

    def sil(state, normalizer, rollout):
        def one(member, norm, member_rollout, key):
            return trainer._sil_update(
                member.replace(normalizer=norm),
                member.params,
                member_rollout,
                trainer.learn_keys(key)[1],
            )[:4]

        return jax.vmap(one)(state, normalizer, rollout, keys(state)[1])

    table = {"rollout": rollout, "ppo_data": ppo_data, "ppo": ppo, "sil": sil}
    return {name: jax.pmap(fn, axis_name=DEVICE_AXIS) for name, fn in table.items()}


def _timed(fn, *args, repeats: int) -> tuple[float, float, object]:
    """(first call s, median of `repeats` later calls s, the output)."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return first, statistics.median(times), out


def profile(trainer, state, repeats: int = 3, eval_episodes: int = 0, print_fn=print):
    """Seconds of each phase, of the whole iteration and (eval_episodes > 0) of evaluating every
    member -> ({phase: {"first_s", "s"}}, the state after the timed iterations)."""
    from srsa_jax.agents.population import make_population_evaluator, population_policies

    fns = phase_functions(trainer)
    times = {}

    def note(name, first, steady):
        times[name] = {"first_s": round(first, 3), "s": round(steady, 4)}
        print_fn(f"[profile] {name}: {steady * 1e3:.1f} ms (first call {first:.1f} s)")

    first, steady, rollout = _timed(fns["rollout"], state, repeats=repeats)
    note("rollout", first, steady)
    first, steady, (normalizer, data) = _timed(fns["ppo_data"], state, rollout, repeats=repeats)
    note("ppo_data", first, steady)
    first, steady, _ = _timed(fns["ppo"], state, normalizer, data, repeats=repeats)
    note("ppo", first, steady)
    del data
    if trainer.sil_enabled:
        try:
            first, steady, _ = _timed(fns["sil"], state, normalizer, rollout, repeats=repeats)
            note("sil", first, steady)
        except jax.errors.JaxRuntimeError as err:  # alone it holds a second replay and ring
            if "RESOURCE_EXHAUSTED" not in str(err):
                raise
            print_fn("[profile] sil: out of memory beside the state; derived from the iteration")
    del rollout, normalizer
    t0 = time.perf_counter()
    state, metrics = trainer.iteration(state)
    jax.block_until_ready(metrics)
    first = time.perf_counter() - t0
    steps = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        state, metrics = trainer.iteration(state)
        jax.block_until_ready(metrics)
        steps.append(time.perf_counter() - t0)
    note("iteration", first, statistics.median(steps))
    if trainer.sil_enabled and "sil" not in times:
        rest = times["iteration"]["s"] - sum(times[p]["s"] for p in PHASES if p in times)
        times["sil"] = {"first_s": float("nan"), "s": round(max(rest, 0.0), 4), "derived": True}
    if eval_episodes:
        evaluate = make_population_evaluator(
            trainer.raw_env, eval_episodes, trainer.episode_length, trainer.config.success_key
        )
        policies = population_policies(state)
        tasks = state.settings.task_index[0]
        first, steady, _ = _timed(evaluate, policies, tasks, 0, repeats=1)
        note(f"evaluation_{eval_episodes}_episodes", first, steady)
    return times, state


def _env_and_inits(args):
    from srsa_jax.agents.trainer import MemberInit

    if args.tasks == "point-mass":
        from srsa_jax.agents import point_mass

        cfg = point_mass.default_config()
        cfg.num_tasks = 4
        return point_mass.PointMass(cfg), [
            MemberInit(seed=i, task_index=i % 4) for i in range(args.members)
        ]
    from envs import make_env
    from srsa_jax.tasks.registry import task_set

    names = task_set(args.tasks)[: args.members]
    t0 = time.perf_counter()
    env = make_env(names)
    print(f"[profile] env of {len(names)} tasks built in {time.perf_counter() - t0:.0f} s")
    return env, [MemberInit(seed=i, task_index=i % len(names)) for i in range(args.members)]


def markdown(record: dict) -> str:
    phases = record["phases"]
    total = phases["iteration"]["s"]
    parts = sum(phases[p]["s"] for p in PHASES if p in phases)
    lines = [
        f"# One training iteration, phase by phase ({record['label']})",
        "",
        f"{record['card']}, commit {record['commit']}, {record['date']}: `{record['command']}`",
        "",
        f"{record['members']} members x {record['envs_per_member']} envs, horizon "
        f"{record['horizon']}, compute dtype {record['dtype']}: {record['samples']:,} env steps "
        f"an iteration, {record['samples'] / total:,.0f} env steps/s as one compiled iteration.",
        "",
        "| phase | ms | share of the phases | first call (compile) s |",
        "|---|---|---|---|",
    ]
    for name, t in phases.items():
        share = f"{t['s'] / parts:.0%}" if name in PHASES else ""
        first = "-" if t.get("derived") else f"{t['first_s']:.1f}"
        label = f"{name} (iteration minus the others)" if t.get("derived") else name
        lines.append(f"| {label} | {t['s'] * 1e3:,.1f} | {share} | {first} |")
    lines += ["", f"Phases timed alone add up to {parts * 1e3:,.1f} ms; the fused iteration "
              f"takes {total * 1e3:,.1f} ms."]  # fmt: skip
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m srsa_jax.tools.iteration_profile")
    p.add_argument("--tasks", default="procedural", help="point-mass, a task set or ids")
    p.add_argument("--members", type=int, default=117)
    p.add_argument("--envs-per-member", type=int, default=256)
    p.add_argument("--preset", default="paper", help="learner preset")
    p.add_argument("--dtype", default="float32", help="network.compute_dtype")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--eval-episodes", type=int, default=128, help="0: no evaluation timing")
    p.add_argument("--json", type=Path, help="write the record (and .md beside it)")
    p.add_argument("--trace", type=Path, help="also trace one whole iteration into this folder")
    add_override_option(p, "--set", "learner config")
    args = p.parse_args(argv)
    compile_cache.enable()
    from srsa_jax.agents.config import preset_config
    from srsa_jax.agents.trainer import Trainer
    from srsa_jax.io import atomic_write_json, atomic_write_text

    env, inits = _env_and_inits(args)
    config = preset_config(args.preset, [*args.set, f"network.compute_dtype={args.dtype!r}"])
    config.num_envs = args.envs_per_member
    config.ppo.minibatch_size = min(config.ppo.minibatch_size, config.num_envs * config.ppo.horizon)
    trainer = Trainer(env, config, members=len(inits))
    state = trainer.init_population(inits)
    phases, state = profile(trainer, state, args.repeats, args.eval_episodes)
    samples = trainer.layout.env_steps_per_iteration * trainer.members
    if args.trace:
        from srsa_jax.tools.profile import HLO_FILE

        args.trace.mkdir(parents=True, exist_ok=True)
        text = trainer.iteration.lower(state).compile().as_text()
        atomic_write_text(args.trace / HLO_FILE, text)
        with jax.profiler.trace(str(args.trace)):
            state, metrics = trainer.iteration(state)
            jax.block_until_ready(metrics)
        print(f"[profile] trace of one iteration in {args.trace}: python -m srsa_jax.tools.profile")
    record = {
        **provenance.stamp(),
        "command": "python -m srsa_jax.tools.iteration_profile "
        + " ".join(sys.argv[1:] if argv is None else argv),
        "label": args.tasks,
        "members": len(inits),
        "envs_per_member": int(config.num_envs),
        "horizon": int(config.ppo.horizon),
        "dtype": args.dtype,
        "samples": int(samples),
        "env_steps_per_s": round(samples / phases["iteration"]["s"], 1),
        "peak_memory_gb": provenance.peak_memory_gb(),
        "phases": phases,
    }
    if args.json:
        atomic_write_json(args.json, record)
        atomic_write_text(args.json.with_suffix(".md"), markdown(record))
        print(markdown(record))
    return 0


if __name__ == "__main__":
    from srsa_jax.errors import run_cli

    run_cli(main, "python -m srsa_jax.tools.iteration_profile")
