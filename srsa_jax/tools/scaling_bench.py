"""Scaling over the GPUs of one machine: training env steps/s and transfer-matrix pair-episodes/s
on 1, 2, 4, 8 devices, as a markdown table.

    python -m srsa_jax.tools.scaling_bench              # every count up to the GPUs present
    python -m srsa_jax.tools.scaling_bench --devices 1 2 4 8 --markdown s.md --json s.json
    python -m srsa_jax.tools.scaling_bench --virtual-cpu --devices 1 2 --tiny   # on the CPU

Each device count runs in its own Python (CUDA_VISIBLE_DEVICES=0..n-1, or n virtual CPU devices
with --virtual-cpu), so no process holds GPUs it does not bench. Weak scaling: the work per
device is fixed (envs, minibatch and SIL batch per device; matrix chunk and episodes per device),
so perfect scaling is n times the 1-device rate; efficiency = rate_n / (n * rate_1), and the
issue's target is at least 90 % for both. The learner and matrix workloads are those of
`srsa_jax.tools.train_bench` and `srsa_jax.tools.transfer_bench` (insertion env, real network
sizes, random policies); `--point-mass` puts both on the point-mass env instead (no MJX).
"""

import argparse
import dataclasses
import datetime
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

RESULT_PREFIX = "SCALING_RESULT "
TARGET_EFFICIENCY = 0.9


@dataclasses.dataclass(frozen=True)
class Sizes:
    """Per-device work; totals are these times the device count."""

    envs_per_device: int = 4096
    minibatch_per_device: int = 8192
    sil_batch_per_device: int = 8192
    sil_capacity_per_device: int = 100_000
    iterations: int = 5
    sil: bool = True
    lstm_size: int = 256
    hidden: tuple[int, ...] = (256, 128, 64)
    matrix_sources: int = 10
    matrix_targets: int = 10
    matrix_episodes_per_device: int = 256  # per pair; x device count
    matrix_chunk_per_device: int = 16384
    episode_length: int | None = None  # None: the env's

    @classmethod
    def tiny(cls) -> "Sizes":
        return cls(
            envs_per_device=8,
            minibatch_per_device=64,
            sil_batch_per_device=32,
            sil_capacity_per_device=256,
            iterations=2,
            lstm_size=8,
            hidden=(8,),
            matrix_sources=2,
            matrix_targets=2,
            matrix_episodes_per_device=8,
            matrix_chunk_per_device=8,
            episode_length=16,
        )


@dataclasses.dataclass(frozen=True)
class Row:
    devices: int
    env_steps_per_s: float | None
    pair_episodes_per_s: float | None
    device_kind: str = ""
    error: str | None = None


# ----- the table -----


def efficiency(rate: float | None, base: float | None, devices: int) -> float | None:
    if rate is None or base is None or base <= 0:
        return None
    return rate / (devices * base)


def _cell(value: float | None, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def scaling_table(rows: list[Row]) -> str:
    """Markdown: one line per device count with rates, speedup over 1 device and efficiency."""
    base = next((r for r in rows if r.devices == 1), None)
    base_steps = base.env_steps_per_s if base else None
    base_pairs = base.pair_episodes_per_s if base else None
    lines = [
        "| devices | env steps/s | speedup | efficiency | pair-episodes/s | speedup | efficiency |",
        "| ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in sorted(rows, key=lambda r: r.devices):
        cells = [str(r.devices)]
        for rate, b in ((r.env_steps_per_s, base_steps), (r.pair_episodes_per_s, base_pairs)):
            eff = efficiency(rate, b, r.devices)
            speedup = None if eff is None else eff * r.devices
            cells += [_cell(rate, ",.0f"), _cell(speedup, ".2f"), _cell(eff, ".0%")]
        line = "| " + " | ".join(cells) + " |"
        lines.append(line + (f" failed: {r.error}" if r.error else ""))
    return "\n".join(lines) + "\n"


def meets_target(rows: list[Row], target: float = TARGET_EFFICIENCY) -> dict[str, bool | None]:
    """Whether every measured count reaches `target` efficiency, per workload (None: unmeasured)."""
    base = next((r for r in rows if r.devices == 1), None)
    out = {}
    for key in ("env_steps_per_s", "pair_episodes_per_s"):
        effs = [
            efficiency(getattr(r, key), getattr(base, key) if base else None, r.devices)
            for r in rows
            if r.devices > 1
        ]
        out[key] = None if not effs or None in effs else all(e >= target for e in effs)
    return out


# ----- the workloads, in the child process -----


class _PointMassTasks:
    """The point mass as a multi-task env for the transfer matrix: task t draws its goal in a
    small box around its own centre (tasks differ, episodes differ)."""

    def __init__(self, num_tasks: int, episode_length: int | None):
        import jax.numpy as jnp

        from srsa_jax.agents import point_mass

        config = point_mass.default_config()
        if episode_length:
            config.episode_length = episode_length
        self.base = point_mass.PointMass(config)
        self.config = config
        self.episode_length = self.base.episode_length
        angles = jnp.arange(num_tasks) * (2 * jnp.pi / max(num_tasks, 1))
        self.centres = 0.6 * jnp.stack([jnp.cos(angles), jnp.sin(angles)], axis=-1)
        self.task_ids = [f"point-mass-{t}" for t in range(num_tasks)]

    def reset_task(self, rng, task_index):
        import jax

        key_reset, key_goal = jax.random.split(rng)
        state = self.base.reset(key_reset)
        offset = jax.random.uniform(key_goal, (2,), minval=-0.2, maxval=0.2)
        sim = state.pipeline_state.replace(goal=self.centres[task_index] + offset)
        metrics = {**state.metrics, "distance": self.base._distance(sim)}
        return state.replace(pipeline_state=sim, obs=self.base._obs(sim), metrics=metrics)

    def step(self, state, action):
        return self.base.step(state, action)

    @property
    def observation_size(self):
        return self.base.observation_size

    @property
    def action_size(self):
        return self.base.action_size


def _learner_rate(sizes: Sizes, devices: int, point_mass_env: bool) -> float:
    from srsa_jax.tools import train_bench as bench

    env, _ = bench.make_env(None, point_mass_env)
    overrides = [
        f"ppo.minibatch_size={sizes.minibatch_per_device * devices}",
        f"sil.batch_size={sizes.sil_batch_per_device * devices}",
        f"sil.capacity={sizes.sil_capacity_per_device * devices}",
        f"network.lstm_size={sizes.lstm_size}",
        f"network.actor_hidden_sizes={sizes.hidden!r}",
        f"network.critic_hidden_sizes={sizes.hidden!r}",
    ]
    if sizes.episode_length:
        overrides.append(f"episode_length={sizes.episode_length}")
    result = bench.bench_one(
        env, sizes.envs_per_device * devices, sizes.iterations, sizes.sil, overrides
    )
    assert result["devices"] == devices, result
    return float(result["env_steps_per_s"])


def _matrix_rate(sizes: Sizes, devices: int, point_mass_env: bool) -> float:
    from srsa_jax import transfer
    from srsa_jax.tools import transfer_bench

    if point_mass_env:
        env = _PointMassTasks(sizes.matrix_targets, sizes.episode_length)
        target_ids = env.task_ids
    else:
        from envs import make_env
        from envs.insertion import default_config as env_default_config
        from srsa_jax.tasks import task_set

        target_ids = task_set("procedural")[: sizes.matrix_targets]
        config = env_default_config()
        if sizes.episode_length:
            config.episode_length = sizes.episode_length
        env = make_env(target_ids, config)
    sources = transfer_bench.random_sources(
        sizes.matrix_sources,
        target_ids,
        env.observation_size["state"][0],
        env.action_size,
        sizes.lstm_size,
        sizes.hidden,
        0,
    )
    episodes = sizes.matrix_episodes_per_device * devices
    chunk = sizes.matrix_chunk_per_device * devices

    class WarmedUp(Exception):
        pass

    def stop(chunk_number, partial):
        raise WarmedUp

    config = transfer.TransferConfig(episodes, 0, chunk, write_outputs=False)

    def run(**hooks):
        return transfer.evaluate_transfer(sources, target_ids, env, config, **hooks)

    try:  # compile on the first chunk, then time a whole run
        run(on_chunk=stop)
    except WarmedUp:
        pass
    return float(run().episodes_per_s)


def child_main(devices: int, sizes: Sizes, point_mass_env: bool, workloads: list[str]) -> dict:
    import jax

    import srsa_jax  # noqa: F401

    found = jax.local_device_count()
    if found != devices:
        raise RuntimeError(f"asked for {devices} devices, jax sees {found}: {jax.devices()}")
    record = {"devices": devices, "device_kind": jax.devices()[0].device_kind}
    if "learner" in workloads:
        record["env_steps_per_s"] = _learner_rate(sizes, devices, point_mass_env)
    if "matrix" in workloads:
        record["pair_episodes_per_s"] = _matrix_rate(sizes, devices, point_mass_env)
    return record


# ----- the parent: one child per device count -----


def visible_gpu_count() -> int:
    """GPUs this machine shows, without starting jax here (it would hold every GPU)."""
    visible = os.environ.get("CUDA_VISIBLE_DEVICES")
    if visible is not None:
        return len([d for d in visible.split(",") if d.strip()])
    if shutil.which("nvidia-smi") is None:
        return 0
    done = subprocess.run(["nvidia-smi", "-L"], capture_output=True, text=True, timeout=60)
    return sum(line.startswith("GPU ") for line in done.stdout.splitlines())


def child_environment(devices: int, virtual_cpu: bool) -> dict:
    env = dict(os.environ)
    if virtual_cpu:
        flag = f"--xla_force_host_platform_device_count={devices}"
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + flag).strip()
        env["JAX_PLATFORMS"] = "cpu"
    else:
        visible = os.environ.get("CUDA_VISIBLE_DEVICES")
        ids = [d.strip() for d in visible.split(",")] if visible else [str(i) for i in range(8)]
        env["CUDA_VISIBLE_DEVICES"] = ",".join(ids[:devices])
    return env


def run_child(
    devices: int,
    sizes: Sizes,
    point_mass_env: bool,
    virtual_cpu: bool,
    workloads: list[str],
    timeout_s: float,
) -> Row:
    payload = json.dumps(
        {
            "devices": devices,
            "sizes": dataclasses.asdict(sizes),
            "point_mass": point_mass_env,
            "workloads": workloads,
        }
    )
    command = [sys.executable, "-m", "srsa_jax.tools.scaling_bench", "--child", payload]
    try:
        done = subprocess.run(
            command,
            env=child_environment(devices, virtual_cpu),
            capture_output=True,
            text=True,
            timeout=timeout_s,
        )
    except subprocess.TimeoutExpired:
        return Row(devices, None, None, error=f"timed out after {timeout_s:.0f} s")
    lines = [x for x in done.stdout.splitlines() if x.startswith(RESULT_PREFIX)]
    if done.returncode != 0 or not lines:
        last = [x for x in done.stderr.strip().splitlines() if x.strip()] or ["no output"]
        return Row(devices, None, None, error=f"exit {done.returncode}: {last[-1][:200]}")
    record = json.loads(lines[-1][len(RESULT_PREFIX) :])
    return Row(
        devices,
        record.get("env_steps_per_s"),
        record.get("pair_episodes_per_s"),
        record.get("device_kind", ""),
    )


def _commit() -> str:
    from srsa_jax.library import code_version

    return code_version()


def report(rows: list[Row], sizes: Sizes, point_mass_env: bool, virtual_cpu: bool) -> str:
    kinds = sorted({r.device_kind for r in rows if r.device_kind})
    env = "point mass" if point_mass_env else "insertion (procedural tasks)"
    when = datetime.date.today().isoformat()
    head = (
        f"Scaling on {', '.join(kinds) or '?'}{' (virtual CPU devices)' if virtual_cpu else ''}, "
        f"{env}, {when}, commit {_commit() or '?'}. Per device: {sizes.envs_per_device} envs, "
        f"minibatch {sizes.minibatch_per_device}, SIL {'on' if sizes.sil else 'off'}, "
        f"LSTM {sizes.lstm_size} + MLP {list(sizes.hidden)}; matrix {sizes.matrix_sources} x "
        f"{sizes.matrix_targets} pairs, {sizes.matrix_episodes_per_device} episodes a pair and "
        f"a chunk of {sizes.matrix_chunk_per_device} slots. Efficiency = rate / (GPUs x 1-GPU "
        f"rate); target >= {TARGET_EFFICIENCY:.0%}."
    )
    verdict = meets_target(rows)
    tail = ", ".join(
        f"{name}: {'-' if ok is None else ('meets' if ok else 'misses')} the target"
        for name, ok in (("training", verdict["env_steps_per_s"]),
                         ("matrix", verdict["pair_episodes_per_s"]))
    )  # fmt: skip
    return f"{head}\n\n{scaling_table(rows)}\n{tail}.\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m srsa_jax.tools.scaling_bench",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--devices", type=int, nargs="+", default=None, help="default 1 2 4 8")
    parser.add_argument("--virtual-cpu", action="store_true", help="n virtual CPU devices")
    parser.add_argument("--tiny", action="store_true", help="tiny sizes (a CPU check)")
    parser.add_argument("--point-mass", action="store_true", help="both workloads on point mass")
    parser.add_argument(
        "--only", choices=("learner", "matrix"), default=None, help="one workload only"
    )
    parser.add_argument("--envs-per-device", type=int, default=None)
    parser.add_argument("--iterations", type=int, default=None)
    parser.add_argument("--no-sil", action="store_true")
    parser.add_argument("--matrix-episodes-per-device", type=int, default=None)
    parser.add_argument("--matrix-chunk-per-device", type=int, default=None)
    parser.add_argument("--timeout", type=float, default=3600.0, help="seconds per device count")
    parser.add_argument("--markdown", type=Path, default=None, help="write the report here")
    parser.add_argument("--json", type=Path, default=None, help="write the rows here")
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.child is not None:
        spec = json.loads(args.child)
        sizes = Sizes(**{**spec["sizes"], "hidden": tuple(spec["sizes"]["hidden"])})
        record = child_main(spec["devices"], sizes, spec["point_mass"], spec["workloads"])
        print(RESULT_PREFIX + json.dumps(record), flush=True)
        return 0

    sizes = Sizes.tiny() if args.tiny else Sizes()
    changes = {
        "envs_per_device": args.envs_per_device,
        "iterations": args.iterations,
        "matrix_episodes_per_device": args.matrix_episodes_per_device,
        "matrix_chunk_per_device": args.matrix_chunk_per_device,
    }
    sizes = dataclasses.replace(sizes, **{k: v for k, v in changes.items() if v is not None})
    if args.no_sil:
        sizes = dataclasses.replace(sizes, sil=False)
    counts = args.devices
    if counts is None:
        if args.virtual_cpu:
            counts = [1, 2, 4, 8]
        else:
            available = visible_gpu_count()
            counts = [n for n in (1, 2, 4, 8) if n <= available]
            if not counts:
                print(
                    "no GPU found (nvidia-smi); use --virtual-cpu for a CPU check", file=sys.stderr
                )
                return 2
    workloads = [args.only] if args.only else ["learner", "matrix"]
    rows = []
    for n in counts:
        start = time.time()
        row = run_child(n, sizes, args.point_mass, args.virtual_cpu, workloads, args.timeout)
        rows.append(row)
        print(f"{n} device(s): {json.dumps(dataclasses.asdict(row))} ({time.time() - start:.0f} s)")
    text = report(rows, sizes, args.point_mass, args.virtual_cpu)
    print(text)
    if args.markdown is not None:
        from srsa_jax.io import atomic_write_text

        atomic_write_text(args.markdown, text)
    if args.json is not None:
        from srsa_jax.io import atomic_write_json

        atomic_write_json(
            args.json,
            {"sizes": dataclasses.asdict(sizes), "rows": [dataclasses.asdict(r) for r in rows]},
        )
    return 1 if any(r.error for r in rows) else 0


if __name__ == "__main__":
    from srsa_jax.errors import run_cli

    run_cli(main, "python -m srsa_jax.tools.scaling_bench")
