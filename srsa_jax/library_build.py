"""Building a skill library: train, evaluate and add one specialist per task.

A build is resumable: each task trains in the library's work folder with the learner's resume
and enters the library (srsa_jax.library, atomic) only once trained and evaluated.
"""

from __future__ import annotations

import dataclasses
import shutil
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from envs import make_env
from envs.insertion import default_config as env_default_config
from srsa_jax.agents import train as learner
from srsa_jax.agents.config import preset_config
from srsa_jax.config import apply_overrides
from srsa_jax.library import Problem, SkillLibrary
from srsa_jax.progress import format_duration
from srsa_jax.transfer import evaluate_single


@dataclasses.dataclass(frozen=True)
class TrainedSkill:
    """What a trainer hands back: where its policy checkpoint is and how it was made."""

    checkpoint_dir: Path
    training_steps: int
    config: Mapping[str, Any]


@dataclasses.dataclass(frozen=True)
class OwnTaskSuccess:
    successes: int
    episodes: int
    rate: float
    interval: tuple[float, float]
    seed: int

    def to_json(self) -> dict:
        return {
            "rate": self.rate,
            "successes": self.successes,
            "episodes": self.episodes,
            "interval": list(self.interval),
            "interval_kind": "wilson95",
            "seed": self.seed,
            "deterministic": True,
        }


# trainer(task_id, work_dir, resume) -> TrainedSkill; evaluator(params, task_id) -> OwnTaskSuccess
Trainer = Callable[[str, Path, bool], TrainedSkill]
Evaluator = Callable[[Any, str], OwnTaskSuccess]


def insertion_env_factory(env_overrides=()) -> Callable[[str], Any]:
    """task id -> the single-task insertion env (envs.make_env) with config overrides."""

    def make(task_id: str):
        return make_env([task_id], apply_overrides(env_default_config(), list(env_overrides)))

    return make


def _env_config_dict(env) -> dict | None:
    config = getattr(env, "config", None)
    return config.to_dict() if hasattr(config, "to_dict") else None


def learner_trainer(
    preset: str = "gpu",
    overrides=(),
    env_overrides=(),
    seed: int | None = None,
    env_factory: Callable[[str], Any] | None = None,
) -> Trainer:
    """Trains with srsa_jax.agents.train (learner preset + `--set` overrides) on the task's env
    (`env_factory(task_id)`, default the insertion env with `env_overrides`)."""
    env_factory = env_factory or insertion_env_factory(env_overrides)

    def train_task(task_id: str, work_dir: Path, resume: bool) -> TrainedSkill:
        config = preset_config(preset, overrides)
        if seed is not None:
            config.seed = int(seed)
        env = env_factory(task_id)
        env_config = _env_config_dict(env)
        summary = learner.train(
            env,
            config,
            work_dir,
            resume=resume,
            extra_meta={"task_id": task_id, "env_config": env_config},
            print_fn=lambda line: print(f"  {task_id}: {line}", flush=True),
        )
        return TrainedSkill(
            checkpoint_dir=Path(work_dir),
            training_steps=int(summary.env_steps),
            config={"learner": config.to_dict(), "env": env_config, "preset": preset},
        )

    return train_task


def transfer_evaluator(
    episodes: int,
    seed: int = 0,
    env_overrides=(),
    chunk_size: int = 4096,
    env_factory: Callable[[str], Any] | None = None,
) -> Evaluator:
    """Own-task success with the transfer matrix's seeding (equal to its diagonal entry)."""
    env_factory = env_factory or insertion_env_factory(env_overrides)

    def evaluate(params, task_id: str) -> OwnTaskSuccess:
        env = env_factory(task_id)
        result = evaluate_single(params, task_id, episodes, seed, env=env, chunk_size=chunk_size)
        return OwnTaskSuccess(result.successes, result.episodes, result.rate, result.interval, seed)

    return evaluate


@dataclasses.dataclass(frozen=True)
class BuildReport:
    added: list[str]
    already_present: list[str]
    skipped: list[Problem]


def build_library(
    library: SkillLibrary,
    task_ids,
    *,
    trainer: Trainer,
    evaluator: Evaluator,
    task_set: str | None = None,
    keep_work: bool = False,
    print_fn=print,
) -> BuildReport:
    """Trains, evaluates and adds a specialist for every task of `task_ids` not yet present.

    Resumable: each task trains in `<lib>/.work/<task_id>/` with the learner's resume, and enters
    the library only once complete (atomic add), so a killed build reruns from where it stopped.
    Entries that exist but are unusable are reported and left alone (remove them to rebuild).
    """
    library.path.mkdir(parents=True, exist_ok=True)
    library.cleanup()
    present = {entry.task_id for entry in library.list()}
    broken = {problem.task_id: problem.reason for problem in library.problems}
    added, already, skipped = [], [], []
    todo = [t for t in task_ids if t not in present and t not in broken]
    for task_id in task_ids:
        if task_id in present:
            already.append(task_id)
        elif task_id in broken:
            skipped.append(Problem(task_id, broken[task_id]))
            print_fn(
                f"skipping {task_id}: its entry is unusable ({broken[task_id]}); "
                f"`srsa library remove {task_id}` to rebuild it"
            )
    started = time.monotonic()
    for number, task_id in enumerate(todo, 1):
        work = library.work_dir(task_id)
        resuming = work.exists()
        print_fn(
            f"[{number}/{len(todo)}] {task_id}: {'resuming' if resuming else 'training'} in {work}"
        )
        work.mkdir(parents=True, exist_ok=True)
        trained = trainer(task_id, work, resuming)
        params = library.policy_io.load(Path(trained.checkpoint_dir))
        own = evaluator(params, task_id)
        elapsed = time.monotonic() - started
        left = elapsed / number * (len(todo) - number)
        print_fn(
            f"[{number}/{len(todo)}] {task_id}: own-task success {own.rate:.3f} "
            f"[{own.interval[0]:.3f}, {own.interval[1]:.3f}] over {own.episodes} episodes; "
            f"elapsed {format_duration(elapsed)}, left {format_duration(left)}"
        )
        library.add(
            task_id,
            trained.checkpoint_dir,
            {
                "task_set": task_set,
                "success": own.to_json(),
                "training_steps": trained.training_steps,
                "config": dict(trained.config),
            },
        )
        added.append(task_id)
        if not keep_work:
            shutil.rmtree(work, ignore_errors=True)
    return BuildReport(added, already, skipped)
