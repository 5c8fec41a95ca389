"""Continual learning with skill-library expansion (seed Algorithm 2, A.5.3, Fig. 13).

Start from a library of `initial` skills (specialists trained from scratch, as the AutoMate
library is), then take the remaining tasks in batches of `batch`. For every task of a batch:
retrieve a skill from the library, fine-tune it, and add the result; the tasks of a batch train
side by side as one population (srsa_jax.adapt_grid: one compile, one program). Retrieval
uses geometry features alone while the library holds fewer than `geometry_until` (40) skills;
from then on F is trained, at the start of each batch, on the library's own transfer matrix
(every library skill zero-shot on every library task). Strategy "automate" is the baseline:
every task is learned from scratch with PPO (no retrieval, no SIL); since none of its batches
depends on the library, all of them train as one population (records keep their batch).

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
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from ml_collections import ConfigDict

from srsa_jax import adapt as adaptation
from srsa_jax.errors import SrsaError
from srsa_jax.io import atomic_write_json, corrupt_file_error, read_json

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


# ----------------------------------------------------------------------------- the library matrix


def _measured(pieces: list[dict], ids: Sequence[str]):
    """(success_sum, counts) [len(ids)]^2 from transfer-result pieces (source, target keyed)."""
    index = {t: i for i, t in enumerate(ids)}
    success_sum = np.zeros((len(ids), len(ids)))
    counts = np.zeros((len(ids), len(ids)))
    for piece in pieces:
        for s, source in enumerate(piece["source_ids"]):
            for t, target in enumerate(piece["target_ids"]):
                if source in index and target in index:
                    success_sum[index[source], index[target]] = piece["success_sum"][s][t]
                    counts[index[source], index[target]] = piece["counts"][s][t]
    return success_sum, counts


def library_matrix(
    library,
    ids: Sequence[str],
    work: Path,
    config: ConfigDict,
    env_factory: Callable[[Sequence[str]], Any],
    print_fn=print,
):
    """The transfer matrix among the library skills `ids`, measuring only missing pairs.

    Pieces already measured (earlier batches) are read back from <work>/matrix; the new pairs
    (new sources on every task, old sources on the new tasks) are measured with
    srsa_jax.transfer (resumable per piece).
    """
    from srsa_jax import transfer
    from srsa_jax.features.data import TransferMatrix

    folder = work / "matrix"
    folder.mkdir(parents=True, exist_ok=True)
    pieces = []
    for path in sorted(folder.glob("*/" + transfer.MATRIX_FILE)):
        saved = transfer.load_partial(path)
        if saved is not None and bool(saved["complete"]):
            pieces.append(
                {
                    "source_ids": [str(s) for s in saved["source_ids"]],
                    "target_ids": [str(t) for t in saved["target_ids"]],
                    "success_sum": saved["success_sum"],
                    "counts": saved["counts"],
                }
            )
    _, counts = _measured(pieces, ids)
    known = [t for i, t in enumerate(ids) if counts[i, i] > 0]
    new = [t for t in ids if t not in known]
    runs = []
    if new:
        runs.append((f"n{len(ids):04d}-rows", new, list(ids)))
        if known:
            runs.append((f"n{len(ids):04d}-cols", known, new))
    tcfg = config.transfer
    for name, sources, targets in runs:
        print_fn(f"transfer matrix: {len(sources)} skills x {len(targets)} tasks ({name})")
        result = transfer.transfer_matrix(
            library,
            targets,
            int(tcfg.episodes),
            int(tcfg.seed),
            int(tcfg.chunk_size),
            folder / name,
            source_ids=sources,
            env_factory=env_factory,
        )
        if result.problems:
            raise SrsaError(f"library skills could not be evaluated: {result.problems[:3]}")
        pieces.append(
            {
                "source_ids": result.source_ids,
                "target_ids": result.target_ids,
                "success_sum": result.success_sum,
                "counts": result.counts,
            }
        )
    success_sum, counts = _measured(pieces, ids)
    with np.errstate(invalid="ignore", divide="ignore"):
        success = np.where(counts > 0, success_sum / np.maximum(counts, 1), 0.0)
    return TransferMatrix(
        success.astype(np.float32), counts.astype(np.float32), tuple(ids), tuple(ids)
    )


# ----------------------------------------------------------------------------- the loop


@dataclasses.dataclass
class ContinualResult:
    work_dir: str
    plan: Plan
    tasks: dict  # task id -> record (batch, method, source, epochs_to, ...)
    batches_done: int
    trained_now: list  # task ids trained (or resumed) by this call

    def batch_records(self, batch: int) -> list[dict]:
        return [r for r in self.tasks.values() if r["batch"] == batch]


def _identity(task_ids: Sequence[str], config: ConfigDict) -> dict:
    return json.loads(
        json.dumps({"tasks": list(task_ids), "config": config.to_dict()}, default=list)
    )


def _task_record(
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


def _add_skill(library, result: adaptation.AdaptResult, config: ConfigDict) -> None:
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


def _run_name(batch: int, batch_of: dict) -> str:
    """The population folder of a batch, or of batches trained together (b01-10)."""
    numbers = sorted(set(batch_of.values())) or [batch]
    if numbers[0] == numbers[-1]:
        return f"b{numbers[0]:02d}"
    return f"b{numbers[0]:02d}-{numbers[-1]:02d}"


def _library_size(plan: Plan, batch: int) -> int:
    """Skills in the library when batch `batch` (1-based) starts: the initial ones and the
    earlier batches' (the sources a sequential run would retrieve from)."""
    return len(plan.initial) + sum(len(b) for b in plan.batches[: batch - 1])


def run_continual(
    task_ids: Sequence[str],
    work_dir: str | Path,
    config: ConfigDict,
    *,
    library=None,
    features: adaptation.FeatureSpace | None = None,
    env_factory: Callable[[Sequence[str]], Any] | None = None,
    transfer_env_factory: Callable[[Sequence[str]], Any] | None = None,
    stop_after_batches: int | None = None,
    time_limit_s: float | None = None,
    print_fn=print,
) -> ContinualResult:
    """Algorithm 2 over `task_ids`; see the module docstring.

    Args:
      library: a SkillLibrary (default <work>/library); skills it already holds for initial tasks
        are used as they are.
      features: task features for geometry / srsa retrieval (needed by strategy srsa).
      env_factory: task ids -> the env over them (a batch's population and the library's
        transfer matrix; default: the insertion env).
      transfer_env_factory: task ids -> multi-task env for the library's transfer matrix
        (default: env_factory).
      stop_after_batches: return after this many batches are done (the rest resumes later).
      time_limit_s: training seconds a population may take in this call; an unfinished batch
        is saved and this call returns (the next one resumes it).
    """
    from srsa_jax.library import SkillLibrary

    if config.strategy not in STRATEGIES:
        raise SrsaError(f"strategy {config.strategy!r}: use one of {', '.join(STRATEGIES)}")
    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    library = library if library is not None else SkillLibrary(work / "library")
    env_factory = env_factory or adaptation.insertion_env_factory(config.adapt)
    transfer_env_factory = transfer_env_factory or env_factory
    plan = plan_batches(task_ids, config)
    identity = _identity(task_ids, config)
    state_path = work / STATE_FILE
    if state_path.is_file():
        fix = "delete it to start the run over"
        state = read_json(state_path, "continual-learning state", fix)
        if not isinstance(state, dict) or not {"identity", "tasks", "batches_done"} <= set(state):
            raise corrupt_file_error(
                state_path, "continual-learning state", "no identity, tasks or batches_done", fix
            )
        if state["identity"] != identity:
            raise SrsaError(
                f"{state_path} belongs to a run with other tasks or settings: choose another "
                "--out or delete it to start over"
            )
    else:
        state = {
            "identity": identity,
            "plan": dataclasses.asdict(plan),
            "tasks": {},
            "batches_done": 0,
        }
        atomic_write_json(state_path, state)
    trained_now: list[str] = []

    def save():
        atomic_write_json(state_path, state)

    def run_batch(ids, cfg: ConfigDict, batch: int, retriever, sources, batch_of=None) -> bool:
        """Trains `ids` as one population; records and adds them once it finished. `batch_of`
        (task -> batch) records tasks of several batches trained together."""
        from srsa_jax.adapt_grid import Cell, adapt_grid, method_of

        batch_of = batch_of or {}
        ids = [t for t in ids if t not in state["tasks"]]
        if not ids:
            return True
        method = adaptation.retrieval_method(cfg)
        retrieves = method != adaptation.NO_RETRIEVAL
        grid_method = method_of(retrieves, cfg.sil)
        cells = [Cell(t, int(cfg.seed), grid_method, str(cfg.reward_mode)) for t in ids]
        lcfg = adaptation.learner_config(cfg)
        pause_at = time.time() + float(time_limit_s) if time_limit_s else None
        env = env_factory(ids)
        env_ids = list(getattr(env, "task_ids", None) or ids)  # an env over more tasks is fine
        results = adapt_grid(
            library,
            cells,
            env,
            lcfg,
            work / "runs" / _run_name(batch, batch_of),
            target_index={t: env_ids.index(t) for t in ids},
            retriever=retriever,
            retrieval_method=method if retrieves else "srsa",
            source_ids=sources,
            print_fn=print_fn,
            pause_at=pause_at,
        )
        if results is None:
            print_fn(f"batch {batch}: paused at the time limit; rerun to resume it")
            return False
        for result in results:
            _add_skill(library, result, config)
            number = batch_of.get(result.target_id, batch)
            size = _library_size(plan, number) if batch_of else len(sources or ())
            record = _task_record(result, number, config, size)
            state["tasks"][result.target_id] = record
            trained_now.append(result.target_id)
        save()
        return True

    present = set(library.task_ids())
    for task_id in plan.initial:
        if task_id in present and task_id not in state["tasks"]:
            state["tasks"][task_id] = {
                "task_id": task_id,
                "batch": 0,
                "method": "given",
                "epochs_to": {},
            }
            save()
    untrained = [t for t in plan.initial if t not in state["tasks"]]
    if untrained:
        print_fn(f"initial library: training {len(untrained)} tasks from scratch")
        if not run_batch(untrained, initial_config(config), 0, None, None):
            return ContinualResult(
                str(work), plan, dict(state["tasks"]), int(state["batches_done"]), trained_now
            )

    if config.strategy == "automate":
        # every task from scratch: no batch depends on the library, so all train as one population
        last = len(plan.batches)
        if stop_after_batches is not None:
            last = min(last, max(stop_after_batches, int(state["batches_done"])))
        pending = {
            task_id: number
            for number, batch in enumerate(plan.batches[:last], 1)
            if number > state["batches_done"]
            for task_id in batch
        }
        if pending:
            first = min(pending.values())
            print_fn(
                f"batches {first}-{last}: {len(pending)} tasks from scratch, as one population"
            )
            cfg = adapt_config_for(config, adaptation.NO_RETRIEVAL)
            if run_batch(list(pending), cfg, first, None, None, batch_of=pending):
                state["batches_done"] = last
                save()
        return ContinualResult(
            str(work), plan, dict(state["tasks"]), int(state["batches_done"]), trained_now
        )

    for number, batch in enumerate(plan.batches, 1):
        if number <= state["batches_done"]:
            continue
        if stop_after_batches is not None and state["batches_done"] >= stop_after_batches:
            break
        sources = [t for t in library.task_ids() if t not in batch]
        method = method_for(config, len(sources))
        print_fn(
            f"batch {number}/{len(plan.batches)}: {len(batch)} tasks, library of "
            f"{len(sources)} skills, retrieval {method}"
        )
        retriever = None
        if method != adaptation.NO_RETRIEVAL:
            if features is None:
                raise SrsaError(f"retrieval {method} needs task features (a FeatureSpace)")
            fit = None
            if method == "srsa":
                matrix = library_matrix(
                    library, sources, work, config, transfer_env_factory, print_fn
                )
                fit = features.fit_predictor(matrix, sources, int(config.predictor_seed))
            retriever = adaptation.space_retriever(method, features, fit)
        if not run_batch(batch, adapt_config_for(config, method), number, retriever, sources):
            break
        state["batches_done"] = number
        save()
    return ContinualResult(
        str(work), plan, dict(state["tasks"]), int(state["batches_done"]), trained_now
    )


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
