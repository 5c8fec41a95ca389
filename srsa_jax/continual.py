"""Continual learning with skill-library expansion (seed Algorithm 2, A.5.3, Fig. 13).

Start from a library of `initial` skills (specialists trained from scratch, as the AutoMate
library is), then take the remaining tasks in batches of `batch`. For every task of a batch:
retrieve a skill from the library, fine-tune it, and add the result; the tasks of a batch train
side by side as one population (srsa_jax.adapt_grid: one compile, one program). Retrieval
uses geometry features alone while the library holds fewer than `geometry_until` (40) skills;
from then on F is trained, at the start of each batch, on the library's own transfer matrix
(every library skill zero-shot on every library task). Strategy "automate" is the baseline:
every task is learned from scratch with PPO (no retrieval, no SIL); since none of its batches
depends on the library, all of them train as one population (records keep their batch), its
initial tasks need no skill, and a run of another task order takes the records of the tasks one
has already trained (`scratch_records`) instead of training them again.

Retrieval candidates are the library as it stands at the start of the batch, so the tasks of a
batch are independent of one another (they could run in parallel) and of their order.

Work directory:

    <work>/state.json        config, task order, batches, per-task records, batches done
                             (rewritten atomically after every task)
    <work>/runs/b<k>/        batch k's population (srsa_jax.adapt_grid; b00: initial tasks;
                             b01-10: the automate strategy's batches, trained together)
    <work>/matrix/b<k>-*/    transfer-matrix pieces among library skills, measured incrementally
    <work>/library/          the growing skill library (unless another one is given)

Resumable: a rerun with the same config and tasks skips finished batches and finished tasks
(their records are kept, nothing is retrained), and an interrupted batch continues from its
population checkpoint (a batch paused at `time_limit_s` is recorded only once it finishes).
This module plans and records; srsa_jax.continual_run trains (one run, or several runs'
batches as one population in a shared folder), srsa_jax.library_matrix measures the matrix.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from ml_collections import ConfigDict

from srsa_jax import adapt as adaptation
from srsa_jax.errors import SrsaError

STATE_FILE = "state.json"
STRATEGIES = ("srsa", "automate")


def default_config() -> ConfigDict:
    cfg = ConfigDict()
    cfg.initial = 10
    cfg.batch = 10
    cfg.max_batches = 0  # 0: every batch the task list makes
    cfg.order_seed = 0  # shuffle of the task list; -1 keeps the given order
    cfg.strategy = "srsa"  # srsa | automate
    cfg.geometry_until = 40  # geometry retrieval while the library holds fewer skills
    cfg.thresholds = (0.5, 0.6, 0.7, 0.8)
    cfg.curve_metric = "train_success"  # or eval_success
    cfg.task_set = ""  # recorded in skill.json
    cfg.adapt = adaptation.default_config()  # seed, preset, epochs, reward, ... of every run
    cfg.transfer = ConfigDict(dict(episodes=100, seed=0, chunk_size=4096))
    cfg.predictor_seed = 0
    return cfg


@dataclasses.dataclass(frozen=True)
class Plan:
    order: list[str]
    initial: list[str]
    batches: list[list[str]]


def plan_batches(task_ids: Sequence[str], config: ConfigDict) -> Plan:
    """The task order (shuffled by order_seed), the initial library and the batches after it."""
    ids = list(dict.fromkeys(task_ids))
    if config.initial < 1 or config.batch < 1:
        raise SrsaError(f"--initial {config.initial} and --batch {config.batch} must be >= 1")
    if len(ids) <= config.initial:
        raise SrsaError(
            f"{len(ids)} tasks leave none to add after an initial library of {config.initial}: "
            "pass a larger task set or a smaller --initial"
        )
    if config.order_seed >= 0:
        order = [ids[i] for i in np.random.default_rng(config.order_seed).permutation(len(ids))]
    else:
        order = ids
    initial, rest = order[: config.initial], order[config.initial :]
    batches = [rest[i : i + config.batch] for i in range(0, len(rest), config.batch)]
    if config.max_batches > 0:
        batches = batches[: config.max_batches]
    return Plan(order, initial, batches)


def adapt_config_for(config: ConfigDict, method: str) -> ConfigDict:
    """The adaptation config of one task: the strategy's variant with `method` retrieval."""
    cfg = ConfigDict(config.adapt.to_dict())
    if config.strategy == "automate" or method == adaptation.NO_RETRIEVAL:
        cfg.retrieval, cfg.from_scratch = adaptation.NO_RETRIEVAL, True
        cfg.sil = config.strategy != "automate" and bool(config.adapt.sil)
    else:
        cfg.retrieval, cfg.from_scratch = method, False
    return cfg


def initial_config(config: ConfigDict) -> ConfigDict:
    """Initial skills are AutoMate specialists: PPO from scratch, no SIL."""
    cfg = ConfigDict(config.adapt.to_dict())
    cfg.retrieval, cfg.from_scratch, cfg.sil = adaptation.NO_RETRIEVAL, True, False
    return cfg


def method_for(config: ConfigDict, library_size: int) -> str:
    if config.strategy == "automate":
        return adaptation.NO_RETRIEVAL
    return "geometry" if library_size < config.geometry_until else "srsa"


# ----------------------------------------------------------------------------- records


@dataclasses.dataclass
class ContinualResult:
    work_dir: str
    plan: Plan
    tasks: dict  # task id -> record (batch, method, source, epochs_to, ...)
    batches_done: int
    trained_now: list  # task ids trained (or resumed) by this call

    def batch_records(self, batch: int) -> list[dict]:
        return [r for r in self.tasks.values() if r["batch"] == batch]


# Settings that do not change what a run's batches compute: a cap on the batches only says how
# far the run goes (plan_batches' batches under one cap are a prefix of those under a higher one).
_NOT_IDENTITY = ("max_batches",)


def _identity_settings(settings: dict) -> dict:
    return {k: v for k, v in settings.items() if k not in _NOT_IDENTITY}


def identity_of(task_ids: Sequence[str], config: ConfigDict) -> dict:
    """What a run's state must match to be resumed: its tasks and settings, less the batch cap."""
    settings = _identity_settings(config.to_dict())
    return json.loads(json.dumps({"tasks": list(task_ids), "config": settings}, default=list))


def same_run(stored: dict, identity: dict) -> bool:
    """Whether a state's stored identity (any cap, as identity_of writes or once wrote it) is
    the run of `identity`."""
    if not isinstance(stored, dict):
        return False
    return {**stored, "config": _identity_settings(dict(stored.get("config", {})))} == identity


def task_record(
    result: adaptation.AdaptResult, batch: int, config: ConfigDict, library_size: int
) -> dict:
    return {
        "task_id": result.target_id,
        "batch": batch,
        "library_size": library_size,
        "variant": result.variant,
        "method": result.method,
        "source_id": result.source_id,
        "retrieval_score": result.retrieval.get("score"),
        "zero_shot_success": result.zero_shot_success,
        "epochs_to": adaptation.epochs_to_reach(
            result.curve, config.thresholds, config.curve_metric, result.zero_shot_success
        ),
        "epochs": result.epochs,
        "final_eval_success": result.final_eval_success,
        "best_success": result.best_success,
        "run_dir": result.out_dir,
    }


def add_skill(library, result: adaptation.AdaptResult, config: ConfigDict) -> None:
    checkpoint = result.best_checkpoint or str(Path(result.out_dir) / adaptation.RUN_DIR)
    rate = result.final_eval_success if result.final_eval_success is not None else 0.0
    library.add(
        result.target_id,
        checkpoint,
        {
            "task_set": config.task_set or None,
            "success": {"rate": rate, "source": "fine-tuning eval (deterministic)"},
            "training_steps": result.env_steps,
            "config": {"adapt": result.config, "variant": result.variant},
            "retrieved_from": result.source_id,
        },
        overwrite=True,
    )


def read_state(work_dir: str | Path) -> dict | None:
    """A run's <work>/state.json as written, or None where there is none."""
    from srsa_jax.io import read_json

    path = Path(work_dir) / STATE_FILE
    if not path.is_file():
        return None
    return read_json(path, "continual-learning state", "delete it to start the run over")


def check_state(state, work_dir: str | Path) -> dict:
    """`state` (read_state's) when it has an identity, tasks and batches_done; else the
    one-line error naming the file."""
    from srsa_jax.io import corrupt_file_error

    if not isinstance(state, dict) or not {"identity", "tasks", "batches_done"} <= set(state):
        raise corrupt_file_error(
            Path(work_dir) / STATE_FILE,
            "continual-learning state",
            "no identity, tasks or batches_done",
            "delete it to start the run over",
        )
    return state


def scratch_records(work_dir: str | Path, config: ConfigDict) -> dict:
    """{task id: record} of the tasks another AutoMate-strategy run (its work folder) trained
    from scratch with the settings of `config` but another task order: a from-scratch run of a
    task does not depend on the order, so a run of another order may take these records as
    they are (ContinualRun's `donors`) instead of training the same cells again. {} when the
    folder holds no such run."""
    state = read_state(work_dir) if config.strategy == "automate" else None
    if state is None:
        return {}
    theirs = _identity_settings(dict(state.get("identity", {}).get("config", {})))
    ours = identity_of([], config)["config"]
    if {**theirs, "order_seed": None} != {**ours, "order_seed": None}:
        return {}
    return {t: r for t, r in state.get("tasks", {}).items() if int(r.get("batch", 0)) >= 1}


def run_name(batch: int, batch_of: dict) -> str:
    """The population folder of a batch, or of batches trained together (b01-10)."""
    numbers = sorted(set(batch_of.values())) or [batch]
    if numbers[0] == numbers[-1]:
        return f"b{numbers[0]:02d}"
    return f"b{numbers[0]:02d}-{numbers[-1]:02d}"


def library_size_at(plan: Plan, batch: int) -> int:
    """Skills in the library when batch `batch` (1-based) starts: the initial ones and the
    earlier batches' (the sources a sequential run would retrieve from)."""
    return len(plan.initial) + sum(len(b) for b in plan.batches[: batch - 1])


def summarize(result: ContinualResult, thresholds: Sequence[float]) -> dict:
    """Per batch and level: mean and std of epochs to reach it (tasks that never did count as
    their run's epoch budget, and are counted in `censored`)."""
    out = {}
    for batch in range(1, len(result.plan.batches) + 1):
        records = result.batch_records(batch)
        if not records:
            continue
        row = {}
        for level in thresholds:
            key = f"{level:g}"
            values = [r["epochs_to"].get(key) for r in records]
            filled = [
                v if v is not None else r["epochs"] for v, r in zip(values, records, strict=True)
            ]
            row[key] = {
                "mean": float(np.mean(filled)),
                "std": float(np.std(filled)),
                "censored": sum(v is None for v in values),
                "tasks": len(records),
            }
        out[batch] = row
    return out
