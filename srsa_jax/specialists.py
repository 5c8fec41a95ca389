"""Specialists for a task set trained as populations and added to the skill library.

The tasks not yet in the library are split into populations of at most `members` tasks; every
population runs in one compiled program over one env that holds all of them, so later
populations reuse the first one's compile. Each population trains in
<library>/.work/population-<key>/ with `train_population`'s atomic checkpoints; a killed build
resumes there, and a member enters the library (atomic add) only once its population finished,
with its deterministic own-task success.
"""

import dataclasses
import hashlib
import shutil
import time
from collections.abc import Sequence
from pathlib import Path

from ml_collections import ConfigDict

from envs import default_config as env_default_config
from envs import make_env
from srsa_jax import provenance
from srsa_jax.agents.config import PAPER_EPOCH_SAMPLES, preset_config
from srsa_jax.agents.population import MemberSpec, plot_population, train_population
from srsa_jax.agents.trainer import MemberInit, Trainer
from srsa_jax.config import apply_overrides
from srsa_jax.io import atomic_write_json, atomic_write_text, read_json
from srsa_jax.library import SkillLibrary
from srsa_jax.progress import format_duration


@dataclasses.dataclass
class PopulationBuildReport:
    added: list[str]
    already_present: list[str]
    success: dict[str, float]  # task id -> deterministic own-task success of the new skill
    epochs: float  # paper epochs per specialist
    envs_per_member: int
    eval_episodes: int
    wall_time_s: float
    populations: list[dict]
    paused: bool = False  # a population stopped at pause_at; the same call again continues it


def population_key(task_ids: Sequence[str], seed: int) -> str:
    return hashlib.sha1((",".join(task_ids) + f"|{seed}").encode()).hexdigest()[:12]


def build_library_population(
    library: SkillLibrary,
    task_ids: Sequence[str],
    env,
    config: ConfigDict,
    *,
    members: int | None = None,
    seed: int = 0,
    task_set: str | None = None,
    env_config: dict | None = None,
    print_fn=print,
    pause_at: float | None = None,
    finish_at: float | None = None,
) -> PopulationBuildReport:
    """Trains and adds a specialist for every task of `task_ids` not yet in `library`.

    env: one env over exactly `task_ids` in that order (member of task i runs env task i).
    pause_at: a time.time() deadline at which the running population is saved and the build
    returns with paused=True; calling it again resumes that population. finish_at: a time.time()
    at which the running population stops training and its members enter the library as they are.
    """
    library.path.mkdir(parents=True, exist_ok=True)
    library.cleanup()
    present = set(library.task_ids())
    already = [t for t in task_ids if t in present]
    todo = [(i, t) for i, t in enumerate(task_ids) if t not in present]
    size = max(1, members or len(todo) or 1)
    chunks = [todo[k : k + size] for k in range(0, len(todo), size)]
    added, success, records = [], {}, []
    started = time.monotonic()
    trainer, paused_at_epochs = None, None
    for number, chunk in enumerate(chunks, 1):
        ids = [t for _, t in chunk]
        work = library.path / ".work" / f"population-{population_key(ids, seed)}"
        print_fn(f"[population {number}/{len(chunks)}] {len(ids)} tasks in {work}")
        if trainer is None or trainer.members != len(ids):
            trainer = Trainer(env, config, members=len(ids))
        specs = [
            MemberSpec(t, MemberInit(seed=seed + i, task_index=i), {"task_id": t}) for i, t in chunk
        ]
        summary = train_population(
            env,
            config,
            specs,
            work,
            resume=True,
            print_fn=lambda line: print_fn(f"  {line}"),
            trainer=trainer,
            pause_at=pause_at,
            finish_at=finish_at,
        )
        if summary.paused:
            paused_at_epochs = summary.epochs
            break
        t_add = time.monotonic()
        for result in summary.members:
            task_id = result["task_id"]
            evaluation = result["eval"] or {}
            own = {
                "rate": evaluation.get("success_rate"),
                "successes": evaluation.get("successes"),
                "episodes": evaluation.get("episodes"),
                "interval": [evaluation.get("ci_low"), evaluation.get("ci_high")],
                "interval_kind": "wilson95",
                "deterministic": True,
            }
            library.add(
                task_id,
                result["policy"],
                {
                    "task_set": task_set,
                    "success": own,
                    "training_steps": summary.env_steps // len(ids),
                    "epochs": summary.epochs,
                    "config": {"learner": config.to_dict(), "env": env_config},
                },
                overwrite=True,
            )
            added.append(task_id)
            success[task_id] = own["rate"]
        records.append(
            {
                "tasks": ids,
                "iterations": summary.iterations,
                "epochs": summary.epochs,
                "wall_time_s": summary.wall_time_s,
                "first_iteration_s": summary.first_iteration_s,
                "env_steps_per_s": summary.env_steps_per_s,
                "history": summary.history,
            }
        )
        shutil.rmtree(work, ignore_errors=True)
        elapsed = time.monotonic() - started
        rates = [success[t] for t in ids if success[t] is not None]
        mean = sum(rates) / len(rates) if rates else float("nan")
        left = elapsed / number * (len(chunks) - number)
        print_fn(
            f"[population {number}/{len(chunks)}] added {len(ids)} skills "
            f"({time.monotonic() - t_add:.0f} s), mean own-task success {mean:.3f}; "
            f"elapsed {format_duration(elapsed)}, left {format_duration(left)}"
        )
    if paused_at_epochs is not None:
        epochs = paused_at_epochs
    else:
        epochs = records[-1]["epochs"] if records else 0.0
    return PopulationBuildReport(
        added=added,
        already_present=already,
        success=success,
        epochs=epochs,
        envs_per_member=int(config.num_envs),
        eval_episodes=int(config.eval.episodes),
        wall_time_s=time.monotonic() - started,
        populations=records,
        paused=paused_at_epochs is not None,
    )


def build_task_set(
    library: SkillLibrary,
    task_ids: Sequence[str],
    *,
    preset: str = "paper",
    overrides=(),
    env_overrides=(),
    epochs: float | None = None,
    eval_episodes: int | None = None,
    time_limit_s: float | None = None,
    members: int | None = None,
    seed: int = 0,
    task_set: str | None = None,
    print_fn=print,
    pause_at: float | None = None,
    finish_at: float | None = None,
    env=None,
) -> PopulationBuildReport:
    """build_library_population over the insertion env of `task_ids`, the learner config from a
    preset and `key=value` overrides; `epochs` in paper epochs (default: the preset's steps).
    `env`: that env already built (its own config then stands for env_overrides)."""
    config = preset_config(preset, overrides)
    if epochs is not None:
        config.total_env_steps = int(round(epochs * PAPER_EPOCH_SAMPLES))
    if eval_episodes is not None:
        config.eval.episodes = eval_episodes
    if time_limit_s:
        config.time_limit_s = time_limit_s
    if env is None:
        env_config = apply_overrides(env_default_config(), list(env_overrides))
        started = time.monotonic()
        print_fn(f"building the env of {len(task_ids)} tasks (about a second a task)")
        env = make_env(list(task_ids), env_config)
        print_fn(f"env built in {time.monotonic() - started:.0f} s")
    else:
        env_config = env.config
    return build_library_population(
        library,
        task_ids,
        env,
        config,
        members=members,
        seed=seed,
        task_set=task_set,
        env_config=env_config.to_dict(),
        print_fn=print_fn,
        pause_at=pause_at,
        finish_at=finish_at,
    )


def record_stage(
    library: SkillLibrary,
    report: PopulationBuildReport,
    *,
    started: float,
    record_path: str | Path | None,
    command: str,
    tasks: str,
    preset: str,
    print_fn=print,
) -> None:
    """Keeps each call of a library build (a stage: its wall time since `started`, the epochs it
    reached) in <library>/.work/stages.json; the call that finished writes the record
    (library_record) as JSON, Markdown and curves at `record_path` (None: no record)."""
    ledger = library.path / ".work" / "stages.json"
    stages = read_json(ledger)["stages"] if ledger.exists() else []
    stages.append({"wall_s": round(time.time() - started, 1), "epochs": report.epochs})
    if report.paused:
        atomic_write_json(ledger, {"stages": stages})
        return
    if record_path is not None and report.added:
        record = library_record(report, stages, command, tasks, preset)
        print_fn(str({k: v for k, v in record.items() if k not in ("success", "populations")}))
        write_library_record(Path(record_path).absolute(), record)
    ledger.unlink(missing_ok=True)


def library_record(
    report: PopulationBuildReport, stages: list[dict], command: str, tasks: str, preset: str
) -> dict:
    """Card, commit, date, the command, GPU minutes summed over its stages, epochs, and per task
    the new skill's deterministic success (with the fraction at >= 0.8 and the mean)."""
    rates = [r for r in report.success.values() if r is not None]
    return {
        **provenance.stamp(),
        "command": command,
        "tasks": tasks,
        "preset": preset,
        "envs_per_member": report.envs_per_member,
        "gpu_minutes": round(sum(stage["wall_s"] for stage in stages) / 60, 2),
        "epochs": report.epochs,
        "eval_episodes": report.eval_episodes,
        "stages": stages,
        "populations": report.populations,
        "fraction_at_0.8": sum(r >= 0.8 for r in rates) / max(1, len(rates)),
        "mean_success": sum(rates) / max(1, len(rates)),
        "success": report.success,
    }


def write_library_record(path: Path, record: dict) -> None:
    """The record at path (.json), its table beside it (.md) and each population's curves."""
    atomic_write_json(path, record)
    atomic_write_text(path.with_suffix(".md"), library_markdown(record))
    populations = record["populations"]
    for number, population in enumerate(populations):
        suffix = "" if len(populations) == 1 else f"-{number}"
        plot_population(
            population["history"],
            population["tasks"],
            path.with_name(f"{path.stem}-curves{suffix}.png"),
        )


def library_markdown(record: dict) -> str:
    """The record as a summary line and a table of every task's success, worst first."""
    rows = sorted(record["success"].items(), key=lambda kv: (kv[1] is None, kv[1] or 0.0))
    lines = [
        f"# Library of {len(rows)} specialists ({record['tasks']})",
        "",
        f"{record['card']}, commit {record['commit']}, {record['date']}: `{record['command']}`",
        "",
        f"{record['epochs']:.0f} paper epochs a specialist ({record['envs_per_member']} envs x 32"
        f" steps), {record['gpu_minutes']} GPU minutes; deterministic success over "
        f"{record['eval_episodes']} episodes: mean {record['mean_success']:.3f}, "
        f"{record['fraction_at_0.8']:.0%} of tasks at >= 0.8.",
        "",
        "| task | success |",
        "|---|---|",
    ]
    lines += [f"| {task} | {'-' if rate is None else f'{rate:.3f}'} |" for task, rate in rows]
    return "\n".join(lines) + "\n"
