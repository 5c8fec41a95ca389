"""The benchmarks behind docs/benchmarks.md in one run under a time budget: `make bench-suite`.

    python -m srsa_jax.tools.bench_suite --budget 540 --out runs/bench-suite [--plan gpu|cpu]

Each step of the plan runs in its own process (an out-of-memory or a crash ends that step only),
with the time left as its limit; a step whose estimate no longer fits is skipped and said so, so
a run under a short time limit still gets its first figures. The parent never touches jax, so
the children have the accelerator to themselves. Writes <out>/<step>.log (the step's output),
<out>/suite.json (card, commit, and per step its command, status, seconds and the JSON records it
printed; rewritten after every step) and prints a table of the headline figures. On a copy of
the tree whose .git, if any, is not its own, set SRSA_COMMIT to the commit it holds: every
record then names it (srsa_jax.library.code_version).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shlex
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from srsa_jax.errors import SrsaError
from srsa_jax.io import atomic_write_json
from srsa_jax.paths import writable_dir

# Seconds kept back from a step's limit for the parent's bookkeeping.
MARGIN_S = 5.0


@dataclasses.dataclass(frozen=True)
class BenchStep:
    name: str
    need_s: float  # the least time it takes (build, compile, timed run) on the plan's machine
    argv: tuple[str, ...]  # python's arguments ("-m", module, ...); {out}: the output folder
    xla_flags: str = ""  # added to the step's XLA_FLAGS


def _step(name: str, need_s: float, command: str, xla_flags: str = "") -> BenchStep:
    return BenchStep(name, need_s, ("-m", *shlex.split(command)), xla_flags)


# XLA runs a GPU program's kernels inside command buffers (CUDA graphs), and a trace then has no
# Python stack for them (most of the traced time): the profile step turns
# them off, in its own process, so the timed figures stay those of the default program.
NO_COMMAND_BUFFERS = "--xla_gpu_enable_command_buffer="


ENV = "srsa_jax.tools.env_bench --tasks procedural --steps 32"
MATRIX = "srsa_jax.tools.transfer_bench --chunk 16384"
# In the order a short run should get them: the env figure with its breakdown, the transfer
# matrix at its full shape (episodes ending at success, then full-length ones as the baseline),
# the env's solver variants and profile, the 10-target matrices, the other batch size, then the
# learner.
PLANS: dict[str, tuple[BenchStep, ...]] = {
    # The needs are the steps' measured times on an H100 or H200, rounded up; the whole plan
    # is about 40 minutes, so it can be run in parts with --only.
    "gpu": (
        # The batch sweep of issue #2's table, with the breakdown at its last size.
        _step("env-sweep", 520, f"{ENV} --batches 1024,4096,8192,16384 --breakdown"),
        _step("env-8192", 200, f"{ENV} --batches 8192 --breakdown"),
        # The Newton loop is compacted by default (envs/solver.py: every env up to 3 iterations,
        # then the unfinished ones in sub-batches of an eighth of the batch): the same-card
        # baseline without it, and after 2 iterations.
        _step("env-8192-plain", 120, f"{ENV} --batches 8192 --set physics.compact_after=0"),
        _step("env-8192-compact2", 140, f"{ENV} --batches 8192 --set physics.compact_after=2"),
        # 600 episodes a source in one chunk on its 81 slots: about the 8 episodes a slot of a
        # 100 x 100 x 1000 run (which has 77 chunks of 1,299 on 163 slots).
        _step(
            "matrix-100x100-scripted",
            210,
            "srsa_jax.tools.transfer_bench --chunk 8192 --sources 100 --targets 100 --episodes 6 "
            "--policy scripted",
        ),
        _step(
            "matrix-100x100-scripted-full",
            280,
            f"{MATRIX} --sources 100 --targets 100 --episodes 3 --policy scripted --full-episodes",
        ),
        # The solver is the largest piece of a GPU substep. The GPU's default line search is
        # the exact one now (envs/solver.py); mjx.solve's zoom is the same-card baseline, and CG
        # (which takes the zoom) the other knob.
        _step("env-8192-zoom", 120, f"{ENV} --batches 8192 --set physics.line_search=zoom"),
        _step("env-8192-cg", 120, f"{ENV} --batches 8192 --set physics.solver=cg"),
        _step(
            "profile-8192",
            120,
            "srsa_jax.tools.env_bench --tasks procedural --steps 8 --batches 8192 "
            "--profile {out}/profile-8192",
            xla_flags=NO_COMMAND_BUFFERS,
        ),
        _step("matrix-10x10-random", 90, f"{MATRIX} --sources 10 --targets 10 --episodes 100"),
        _step(
            "matrix-10x10-scripted",
            90,
            f"{MATRIX} --sources 10 --targets 10 --episodes 100 --policy scripted",
        ),
        _step("env-16384", 120, f"{ENV} --batches 16384"),
        _step("train-4096", 200, "srsa_jax.tools.train_bench --envs 4096"),
    ),
    # Minutes on a 2-core CPU: the same programs at sizes that say whether they run.
    "cpu": (
        _step("env-64", 120, "srsa_jax.tools.env_bench --batches 64 --steps 8"),
        _step(
            "matrix-2x2-scripted",
            150,
            "srsa_jax.tools.transfer_bench --sources 2 --targets 2 --episodes 16 --chunk 64 "
            "--policy scripted --task-set smoke",
        ),
        _step("train-point-mass", 60, "srsa_jax.tools.train_bench --point-mass --iterations 2"),
    ),
}


@dataclasses.dataclass
class StepResult:
    name: str
    command: list[str]
    status: str  # ok | failed | timed out | skipped
    seconds: float
    detail: str = ""
    records: list = dataclasses.field(default_factory=list)


def json_records(text: str) -> list[dict]:
    """The JSON objects a bench printed, one a line, in order."""
    found = []
    for line in text.splitlines():
        line = line.strip()
        if line.startswith("{"):
            try:
                record = json.loads(line)
            except ValueError:
                continue
            if isinstance(record, dict):
                found.append(record)
    return found


def headline(record: dict) -> str:
    """One bench record's main figure, as docs/benchmarks.md quotes it."""
    if "rows" in record:
        return ", ".join(
            f"{row['physics_steps_per_s']:,.0f} physics steps/s at {row['batch']}"
            for row in record["rows"]
            if "physics_steps_per_s" in row and "batch" in row
        )
    if "pair_episodes_per_s" in record:
        return (
            f"{record['pair_episodes_per_s']:,.1f} pair-episodes/s "
            f"(success {record.get('mean_success', float('nan')):.2f})"
        )
    if "env_steps_per_s" in record:
        return f"{record['env_steps_per_s']:,.0f} env steps/s at {record.get('num_envs', '?')} envs"
    return ""


def figures(step: dict) -> str:
    """The headlines of one suite.json step's records."""
    return "; ".join(filter(None, (headline(r) for r in step["records"])))


def status_text(step: dict) -> str:
    return step["status"] + (f" ({step['detail']})" if step["detail"] else "")


def card_name() -> str:
    """The GPU's name from nvidia-smi, without starting jax; 'cpu' when there is none."""
    if shutil.which("nvidia-smi"):
        try:
            names = subprocess.run(
                ["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"],
                capture_output=True,
                text=True,
                timeout=30,
            ).stdout.split("\n")
        except (OSError, subprocess.SubprocessError):
            names = []
        names = [n.strip() for n in names if n.strip()]
        if names:
            return f"{len(names)} x {names[0]}" if len(names) > 1 else names[0]
    return "cpu"


def _run_step(step: BenchStep, out: Path, limit_s: float, python: str) -> StepResult:
    argv = [a.replace("{out}", str(out)) for a in step.argv]
    command = [python, *argv]
    log = out / f"{step.name}.log"
    start = time.monotonic()
    try:
        env = dict(os.environ)
        if step.xla_flags:
            env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} {step.xla_flags}".strip()
        proc = subprocess.run(
            command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, timeout=limit_s, env=env
        )
        output, status = proc.stdout, "ok" if proc.returncode == 0 else "failed"
        detail = "" if proc.returncode == 0 else f"exit status {proc.returncode}"
    except subprocess.TimeoutExpired as err:
        output = err.stdout or b""
        status, detail = "timed out", f"stopped at its limit of {limit_s:.0f} s"
    seconds = time.monotonic() - start
    stdout = output.decode(errors="replace")
    log.write_text(stdout)
    return StepResult(step.name, command, status, round(seconds, 1), detail, json_records(stdout))


def run_suite(
    steps: Sequence[BenchStep],
    out: Path,
    budget_s: float,
    python: str = sys.executable,
    print_fn: Callable[[str], None] = print,
    commit: str | None = None,
    card: str | None = None,
) -> dict:
    """Runs `steps` in order within `budget_s` seconds; returns what suite.json holds. `card`
    defaults to card_name()."""
    out.mkdir(parents=True, exist_ok=True)
    deadline = time.monotonic() + budget_s
    if commit is None:
        from srsa_jax.library import code_version

        commit = code_version()
    suite = {"card": card or card_name(), "commit": commit, "budget_s": budget_s, "steps": []}
    for step in steps:
        left = deadline - time.monotonic() - MARGIN_S
        if left < step.need_s:
            result = StepResult(
                step.name, [], "skipped", 0.0, f"needs {step.need_s:.0f} s, {max(left, 0):.0f} left"
            )
        else:
            print_fn(f"{step.name}: running (limit {left:.0f} s)")
            result = _run_step(step, out, left, python)
        record = dataclasses.asdict(result)
        suite["steps"].append(record)
        atomic_write_json(out / "suite.json", suite)
        figure = figures(record)
        print_fn(
            f"{step.name}: {status_text(record)} in {result.seconds:.0f} s"
            + (f": {figure}" if figure else "")
        )
    return suite


def summary_table(suite: dict) -> str:
    lines = [
        f"card {suite['card']}, commit {suite['commit']}",
        "| step | status | seconds | figure |",
        "|---|---|---|---|",
    ]
    for step in suite["steps"]:
        lines.append(
            f"| {step['name']} | {status_text(step)} | {step['seconds']:.0f} | {figures(step)} |"
        )
    left = unfinished(suite)
    if left:
        lines.append(f"\nleft for another call: --only {','.join(left)}")
    return "\n".join(lines)


def unfinished(suite: dict) -> list[str]:
    """The steps that ran out of time (skipped or stopped at their limit), in plan order."""
    return [s["name"] for s in suite["steps"] if s["status"] in ("skipped", "timed out")]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m srsa_jax.tools.bench_suite",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--plan",
        choices=sorted(PLANS),
        default=None,
        help="default: gpu when nvidia-smi finds a card, else cpu",
    )
    parser.add_argument("--budget", type=float, default=540.0, help="seconds for the whole suite")
    parser.add_argument("--out", type=Path, default=Path("runs/bench-suite"))
    parser.add_argument("--only", default=None, help="comma-separated step names of the plan")
    args = parser.parse_args(argv)
    card = card_name()
    plan_name = args.plan or ("cpu" if card == "cpu" else "gpu")
    steps = PLANS[plan_name]
    if args.only:
        wanted = [name.strip() for name in args.only.split(",") if name.strip()]
        known = {step.name: step for step in steps}
        unknown = [name for name in wanted if name not in known]
        if unknown:
            raise SrsaError(
                f"--only {','.join(unknown)}: not a step of the {plan_name} plan; its steps are "
                f"{', '.join(known)}"
            )
        steps = tuple(known[name] for name in wanted)
    suite = run_suite(steps, writable_dir(args.out, "--out"), args.budget, card=card)
    print()
    print(summary_table(suite))
    print(f"\nlogs and suite.json in {args.out}")
    return 0 if all(s["status"] in ("ok", "skipped") for s in suite["steps"]) else 1


if __name__ == "__main__":
    from srsa_jax.errors import run_cli

    run_cli(main, "python -m srsa_jax.tools.bench_suite")
