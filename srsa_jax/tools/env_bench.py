"""Throughput of the full insertion env: `make bench-env` (= `python -m srsa_jax.tools.env_bench`).

Random actions in [-1, 1] through the impedance controller, `--steps` policy steps in one jitted
scan of the vmapped env step, at each batch size of `--batches`; envs of all `--tasks` side by
side (each env resets to a random task of the set). Prints a markdown table and one JSON line:
policy steps/s, physics steps/s (policy steps times substeps), compile times, device memory
(jax `memory_stats()` where the backend has it, e.g. GPU).

  --profile DIR   a jax.profiler trace of one timed call at the last batch size (TensorBoard's
                  profile plugin or Perfetto read it) and the device time by Python function
                  (`python -m srsa_jax.tools.profile DIR` prints it again)
  --breakdown     times, separately and at the last batch size, the pieces of one physics substep
                  (each jitted and vmapped like the env): kinematics, collision detection, the
                  rest of the position stage, the controller (Jacobian, mass matrix, torque),
                  the constraint solve with acceleration and integration, and the whole substep
"""

import argparse
import json
import math
import platform
import sys
import time
from pathlib import Path

import jax
import numpy as np
from mujoco import mjx
from mujoco.mjx._src import support as _mjx_support

import srsa_jax  # noqa: F401  (sets the XLA CPU flag; before any jax computation)
from envs import controller as ctl
from envs import solver
from envs.collision import active_contacts, batched_collision
from envs.insertion import default_config, make_env
from envs.kinematics import kinematics as kinematics_of
from envs.substep import fwd_position, physics_substep
from srsa_jax.config import add_override_option, apply_overrides
from srsa_jax.errors import SrsaError
from srsa_jax.tools import profile

GPU_BATCHES = (1024, 4096, 16384)
# mjx.solve options the breakdown also times (same states; cheaper, less converged solves).
SOLVER_VARIANTS = {
    "solver_ls4": {"ls_iterations": 4},
    "solver_ls1": {"ls_iterations": 1},
    "solver_1_newton": {"iterations": 1},
    "solver_1_newton_ls1": {"iterations": 1, "ls_iterations": 1},
}
CPU_BATCHES = (32, 128)


def _block(tree):
    return jax.block_until_ready(tree)


def _timed(fn, *args, repeats: int = 3) -> float:
    """Best wall time (s) of `repeats` calls of an already compiled fn."""
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        _block(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def _compile(fn, *args):
    """(compiled fn, seconds to lower and compile)."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    return compiled, time.perf_counter() - t0


def memory_stats() -> dict | None:
    """Device memory of the first device in MiB, or None where the backend reports none."""
    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:  # backends without the API raise instead of returning None
        return None
    if not stats:
        return None
    mib = 1024.0**2
    keys = ("bytes_in_use", "peak_bytes_in_use", "bytes_limit")
    return {k.replace("bytes", "mib"): round(stats[k] / mib, 1) for k in keys if k in stats}


def make_runner(env, steps: int):
    """fn(state, rng) -> state: `steps` vmapped env steps with uniform random actions."""
    step = jax.vmap(env.step)

    def run(state, rng):
        def body(state, key):
            batch = state.reward.shape[0]
            action = jax.random.uniform(key, (batch, env.action_size), minval=-1.0, maxval=1.0)
            return step(state, action), None

        state, _ = jax.lax.scan(body, state, jax.random.split(rng, steps))
        return state

    return run


def bench_batch(
    env, batch: int, steps: int, seed: int, profile_dir: str | None = None
) -> tuple[dict, object]:
    """(row of numbers, the env states after the last timed call)."""
    reset = jax.vmap(env.reset)
    keys = jax.random.split(jax.random.PRNGKey(seed), batch)
    reset_c, reset_compile = _compile(reset, keys)
    state = _block(reset_c(keys))
    reset_s = _timed(reset_c, keys, repeats=1)
    run_c, run_compile = _compile(make_runner(env, steps), state, jax.random.PRNGKey(seed + 1))
    _block(run_c(state, jax.random.PRNGKey(seed + 2)))  # warm
    seconds = _timed(run_c, state, jax.random.PRNGKey(seed + 3), repeats=2)
    if profile_dir:
        try:
            with jax.profiler.trace(profile_dir):
                _block(run_c(state, jax.random.PRNGKey(seed + 4)))
            (Path(profile_dir) / profile.HLO_FILE).write_text(run_c.as_text())
            print(f"Where the time goes at batch {batch} (srsa_jax.tools.profile):")
            print(profile.summarise(Path(profile_dir)), flush=True)
        except Exception as err:  # the profiler is optional: keep the numbers
            print(f"profile not written ({type(err).__name__}: {err})", file=sys.stderr)
    final = _block(run_c(state, jax.random.PRNGKey(seed + 5)))
    finite = bool(np.all(np.isfinite(np.asarray(final.obs["privileged_state"]))))
    policy_sps = batch * steps / seconds
    row = {
        "batch": batch,
        "steps": steps,
        "seconds": round(seconds, 4),
        "policy_steps_per_s": round(policy_sps, 1),
        "physics_steps_per_s": round(policy_sps * env.n_substeps, 1),
        "reset_compile_s": round(reset_compile, 2),
        "step_compile_s": round(run_compile, 2),
        "reset_s": round(reset_s, 4),
        "finite": finite,
        "memory": memory_stats(),
    }
    return row, final


# ----------------------------------------------------------------------------- breakdown


def breakdown(env, state) -> dict:
    """Seconds per vmapped call of each piece of one physics substep on a batch of env states
    (those the benchmark's random actions reached).

    Each piece is its own jitted function of the same batch of states, so the sum of the pieces
    need not equal the whole substep (XLA fuses across pieces inside one jit).
    """
    batch = int(state.reward.shape[0])
    data = _block(state.pipeline_state)
    task_index = state.info["task_index"]
    robot, gains = env.index.robot, env.gains

    def per_env(fn):
        def batched(task_index, d):
            return jax.vmap(lambda i, di: fn(env.bank.model(i), di, i))(task_index, d)

        return batched

    def control(m, d, i, target_pos, target_quat):
        return ctl.control(
            m, d, robot, gains, target_pos, target_quat, env.task_data.grasp_half_width[i]
        )

    def kinematics(m, d, i):
        return mjx.com_pos(m, kinematics_of(m, d))

    # The env's own position stage and collision (its batched mesh-mesh collision).
    def collision(m, d, i):
        return batched_collision(m, d)

    def position_stage(m, d, i):
        return fwd_position(m, d)

    def controller(m, d, i):
        pos, quat = ctl.fingertip_pose(d, robot)
        return control(m, d, i, pos + 0.001, quat)

    def accelerate(m, d, i):
        return mjx.fwd_acceleration(m, mjx.fwd_actuation(m, d))

    def env_solver(m, d, i):
        return env.constraint_solve(m, d)

    def solver_with(**options):
        def solver_variant(m, d, i):
            return mjx.solve(m.replace(opt=m.opt.replace(**options)), d)

        return solver_variant

    def newton_direction(m, d, i):
        # What each Newton iteration of the solver builds and factors: H = M + J' D J over
        # every constraint row (all rows treated as active: the same cost), then H \ g.
        j, dd = d._impl.efc_J, d._impl.efc_D
        h = _mjx_support.full_m(m, d) + (j.T * dd) @ j
        factor = jax.scipy.linalg.cho_factor(0.5 * (h + h.T))
        return jax.scipy.linalg.cho_solve(factor, d.qfrc_smooth)

    def solve(m, d, i):
        d = env.constraint_solve(m, accelerate(m, d, i))
        if m.opt.integrator == mjx.IntegratorType.EULER:
            return mjx.euler(m, d)
        return mjx.implicit(m, d)

    def substep(m, d, i):
        pos, quat = ctl.fingertip_pose(d, robot)
        return physics_substep(
            m, d, lambda mm, dd: control(mm, dd, i, pos + 0.001, quat), env.constraint_solve
        )

    out = {"batch": batch, "contacts_active": None, "seconds": {}, "compile_s": {}}

    def measure(name, fn, arg):
        compiled, compile_s = _compile(per_env(fn), task_index, arg)
        result = _block(compiled(task_index, arg))
        out["seconds"][name] = _timed(compiled, task_index, arg, repeats=5)
        out["compile_s"][name] = round(compile_s, 2)
        return result

    # In pipeline order: each piece's input is the output of the stages before it.
    measure("kinematics", kinematics, data)
    positioned = measure("position_stage", position_stage, data)
    velocity = jax.jit(per_env(lambda m, d, i: mjx.fwd_velocity(m, d)))
    staged = _block(velocity(task_index, positioned))
    measure("collision", collision, staged)
    ctrl = measure("controller", controller, staged)
    measure("solve_integrate", solve, staged.replace(ctrl=ctrl))
    accelerated = jax.jit(per_env(accelerate))(task_index, staged.replace(ctrl=ctrl))
    accelerated = _block(accelerated)
    measure("solver", env_solver, accelerated)  # the env's physics.line_search
    # Where the solver's time goes: mjx.solve (the zoom line search) with its line search and
    # Newton iterations cut down, the Hessian build + Cholesky one Newton iteration does, and
    # the line search the env does not use ("solver" above times the one it does).
    for name, options in SOLVER_VARIANTS.items():
        measure(name, solver_with(**options), accelerated)
    measure("newton_direction", newton_direction, accelerated)
    for name, other in (("solver_zoom", mjx.solve), ("solver_exact", solver.exact_newton_solve)):
        if other is not env.constraint_solve:
            measure(name, lambda m, d, i, fn=other: fn(m, d), accelerated)
    measure("substep", substep, data)
    # Within their margin (on AutoMate tasks the socket margin is minus the path interference,
    # so dist < 0 would count contacts that do not push).
    active = np.asarray(jax.vmap(active_contacts)(staged))
    out["contacts_active"] = round(float(np.mean(active)), 2)
    whole = out["seconds"]["substep"]
    out["fraction_of_substep"] = {
        k: round(v / whole, 3) for k, v in out["seconds"].items() if k != "substep"
    }
    out["seconds"] = {k: round(v, 6) for k, v in out["seconds"].items()}
    return out


# ----------------------------------------------------------------------------- main


def _table(rows: list[dict]) -> str:
    head = (
        "| batch | policy steps/s | physics steps/s | reset compile s | step compile s | "
        "memory peak MiB |\n|---:|---:|---:|---:|---:|---:|"
    )
    lines = [head]
    for r in rows:
        peak = (r["memory"] or {}).get("peak_mib_in_use", "-")
        lines.append(
            f"| {r['batch']} | {r['policy_steps_per_s']:,.0f} | {r['physics_steps_per_s']:,.0f} "
            f"| {r['reset_compile_s']:.1f} | {r['step_compile_s']:.1f} | {peak} |"
        )
    return "\n".join(lines)


def _breakdown_table(b: dict) -> str:
    lines = [
        f"Breakdown at batch {b['batch']} (per vmapped call; contacts active per env: "
        f"{b['contacts_active']})",
        "| piece | ms a call | share of one substep |",
        "|---|---:|---:|",
    ]
    for name, seconds in b["seconds"].items():
        share = b["fraction_of_substep"].get(name, 1.0)
        lines.append(f"| {name} | {seconds * 1e3:.3f} | {share:.0%} |")
    return "\n".join(lines)


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m srsa_jax.tools.env_bench", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--batches", default=None, help="comma-separated batch sizes")
    parser.add_argument("--steps", type=int, default=128, help="policy steps a timed call")
    parser.add_argument("--tasks", default=None, help="task set or ids (default: see below)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--profile", default=None, metavar="DIR", help="write a jax trace here")
    parser.add_argument("--breakdown", action="store_true", help="time the substep's pieces")
    parser.add_argument(
        "--breakdown-only", action="store_true",
        help="only the breakdown, on freshly reset states of the first batch size (no rollout "
        "compile)",
    )  # fmt: skip
    parser.add_argument(
        "--build-only", action="store_true", help="time loading the tasks and building the env"
    )
    parser.add_argument("--automate-dir", default=None)
    add_override_option(parser, "--set", "env config")
    return parser.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    from srsa_jax.tasks import EASY_TASK_ID, get_task, task_set

    backend = jax.default_backend()
    on_cpu = backend == "cpu"
    if args.batches:
        try:
            batches = [int(b) for b in args.batches.split(",") if b.strip()]
        except ValueError as err:
            raise SrsaError(f"--batches {args.batches!r}: give integers like 1024,4096") from err
    else:
        batches = list(CPU_BATCHES if on_cpu else GPU_BATCHES)
    tasks_arg = args.tasks or (EASY_TASK_ID if on_cpu else "procedural")
    task_ids = task_set(tasks_arg, args.automate_dir)
    config = apply_overrides(default_config(), args.set)
    t0 = time.perf_counter()
    tasks = [get_task(t, args.automate_dir) for t in task_ids]
    t1 = time.perf_counter()
    env = make_env(tasks, config)
    t2 = time.perf_counter()
    device = jax.devices()[0]
    if args.build_only:
        print(f"{len(task_ids)} tasks loaded in {t1 - t0:.1f} s, env built in {t2 - t1:.1f} s")
        record = {"tasks": len(task_ids), "tasks_s": round(t1 - t0, 2), "env_s": round(t2 - t1, 2)}
        print(json.dumps({"bench": "env-build", "backend": backend, **record}))
        return 0
    build_s = t2 - t0  # env_build_s of the throughput records: the tasks' loading included
    print(
        f"backend {backend} ({device.device_kind}), {len(task_ids)} tasks, "
        f"{env.n_substeps} substeps a policy step, env built in {build_s:.1f} s",
        flush=True,
    )
    if args.breakdown_only:
        reset = jax.jit(jax.vmap(env.reset))
        state = _block(reset(jax.random.split(jax.random.PRNGKey(args.seed), batches[0])))
        b = breakdown(env, state)
        print(_breakdown_table(b))
        print(json.dumps({"bench": "env-breakdown", "backend": backend, "breakdown": b}))
        return 0
    rows = []
    for k, batch in enumerate(batches):
        profile_dir = args.profile if (args.profile and k == len(batches) - 1) else None
        row, final = bench_batch(env, batch, args.steps, args.seed, profile_dir)
        rows.append(row)
        print(
            f"batch {batch}: {row['physics_steps_per_s']:,.0f} physics steps/s "
            f"(compile {row['step_compile_s']:.1f} s)",
            flush=True,
        )
    print()
    print(_table(rows))
    result = {
        "bench": "env",
        "backend": backend,
        "device": device.device_kind,
        "python": platform.python_version(),
        "jax": jax.__version__,
        "tasks": len(task_ids),
        "task_set": tasks_arg,
        "substeps": env.n_substeps,
        "sim_dt": float(config.sim_dt),
        "env_build_s": round(build_s, 2),
        "rows": rows,
    }
    if args.breakdown:
        b = breakdown(env, final)  # at the last batch size
        print()
        print(_breakdown_table(b))
        result["breakdown"] = b
    if args.profile:
        print(f"\nprofile trace of one call at batch {batches[-1]} in {args.profile}")
    print()
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    from srsa_jax.errors import run_cli

    run_cli(main, "python -m srsa_jax.tools.env_bench")
