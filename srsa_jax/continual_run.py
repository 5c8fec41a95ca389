"""Continual-learning runs (srsa_jax.continual) driven batch by batch: a `ContinualRun` yields
the cells it needs trained next, and `run_together` trains the pending batches of several runs
(task orders, seeds, strategies) as one population; `run_continual` is one run alone.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from ml_collections import ConfigDict

from srsa_jax import adapt as adaptation
from srsa_jax import continual
from srsa_jax.continual import ContinualResult
from srsa_jax.errors import SrsaError
from srsa_jax.io import atomic_write_json
from srsa_jax.library_matrix import library_matrix


@dataclasses.dataclass
class BatchRequest:
    """The cells one run needs trained next, and how their skills are retrieved."""

    cells: list  # adapt_grid.Cell
    config: ConfigDict  # the adaptation config the cells train with
    batch: int
    batch_of: dict  # task -> batch, when tasks of several batches train together
    retriever: Any = None
    retrieval_method: str = "srsa"
    sources: list | None = None


class ContinualRun:
    """One run of Algorithm 2 in its work folder; `steps()` yields the batches it needs trained
    and takes their results back (`run_continual` and `run_together` train them).

    Args:
      library: a SkillLibrary (default <work>/library); skills it already holds for initial tasks
        are used as they are.
      features: task features for geometry / srsa retrieval (needed by strategy srsa).
      env_factory: task ids -> the env over them (a batch's population and the library's
        transfer matrix; default: the insertion env).
      transfer_env_factory: task ids -> multi-task env for the library's transfer matrix
        (default: env_factory).
      name: the run's name among runs trained together (default: the work folder's).
      donors: {task id: record} that an AutoMate-strategy run takes instead of training the task
        (continual.scratch_records of a run of another task order).
    """

    def __init__(
        self,
        task_ids: Sequence[str],
        work_dir: str | Path,
        config: ConfigDict,
        *,
        library=None,
        features: adaptation.FeatureSpace | None = None,
        env_factory: Callable[[Sequence[str]], Any] | None = None,
        transfer_env_factory: Callable[[Sequence[str]], Any] | None = None,
        name: str | None = None,
        donors: dict | None = None,
        print_fn=print,
    ):
        from srsa_jax.library import SkillLibrary

        if config.strategy not in continual.STRATEGIES:
            raise SrsaError(
                f"strategy {config.strategy!r}: use one of {', '.join(continual.STRATEGIES)}"
            )
        self.config, self.features, self.print_fn = config, features, print_fn
        self.work = Path(work_dir)
        self.work.mkdir(parents=True, exist_ok=True)
        self.name = name or self.work.name
        self.library = library if library is not None else SkillLibrary(self.work / "library")
        self.env_factory = env_factory or adaptation.insertion_env_factory(config.adapt)
        self.transfer_env_factory = transfer_env_factory or self.env_factory
        self.plan = continual.plan_batches(task_ids, config)
        self.state_path = self.work / continual.STATE_FILE
        self.state = self._load_state(continual.identity_of(task_ids, config))
        self.trained_now: list[str] = []
        self.donors = dict(donors or {})

    def _load_state(self, identity: dict) -> dict:
        state = continual.read_state(self.work)
        if state is None:
            state = {
                "identity": identity,
                "plan": dataclasses.asdict(self.plan),
                "tasks": {},
                "batches_done": 0,
            }
            atomic_write_json(self.state_path, state)
            return state
        continual.check_state(state, self.work)
        if not continual.same_run(state["identity"], identity):
            raise SrsaError(
                f"{self.state_path} belongs to a run with other tasks or settings: choose another "
                "--out or delete it to start over"
            )
        return state

    def save(self) -> None:
        atomic_write_json(self.state_path, self.state)

    def result(self) -> ContinualResult:
        return ContinualResult(
            str(self.work),
            self.plan,
            dict(self.state["tasks"]),
            int(self.state["batches_done"]),
            list(self.trained_now),
        )

    def run_dir(self, request: BatchRequest) -> Path:
        return self.work / "runs" / continual.run_name(request.batch, request.batch_of)

    def _request(self, ids, cfg, batch, retriever=None, sources=None, batch_of=None):
        """The request for the untrained tasks of `ids`, or None when none is left."""
        from srsa_jax.adapt_grid import Cell, method_of

        ids = [t for t in ids if t not in self.state["tasks"]]
        if not ids:
            return None
        method = adaptation.retrieval_method(cfg)
        retrieves = method != adaptation.NO_RETRIEVAL
        grid_method = method_of(retrieves, cfg.sil)
        cells = [Cell(t, int(cfg.seed), grid_method, str(cfg.reward_mode)) for t in ids]
        return BatchRequest(
            cells, cfg, batch, batch_of or {}, retriever, method if retrieves else "srsa", sources
        )

    def _record(self, request: BatchRequest, results) -> None:
        for result in results:
            continual.add_skill(self.library, result, self.config)
            number = request.batch_of.get(result.target_id, request.batch)
            size = (
                continual.library_size_at(self.plan, number)
                if request.batch_of
                else len(request.sources or ())
            )
            record = continual.task_record(result, number, self.config, size)
            self.state["tasks"][result.target_id] = record
            self.trained_now.append(result.target_id)
        self.save()

    def _adopt(self, batch_of: dict) -> None:
        """Records the donors' from-scratch records of these tasks as this run's (task ->
        this run's batch number)."""
        for task_id, number in batch_of.items():
            if task_id in self.state["tasks"]:
                continue
            record = dict(self.donors[task_id])
            record.update(
                batch=number,
                library_size=continual.library_size_at(self.plan, number),
                adopted_from=record.get("adopted_from") or record.get("run_dir"),
            )
            self.state["tasks"][task_id] = record
        if batch_of:
            self.print_fn(f"{self.name}: {len(batch_of)} tasks taken from another order's run")
            self.save()

    def _train(self, request: BatchRequest):
        """Yields `request`; True once its results are recorded, False when it paused."""
        results = yield request
        if results is None:
            return False
        self._record(request, results)
        return True

    def steps(self, stop_after_batches: int | None = None):
        """Yields BatchRequests and receives each one's results (None: paused; the generator
        then ends and a later call resumes the batch)."""
        config, plan, state = self.config, self.plan, self.state
        present = set(self.library.task_ids())
        scratch = config.strategy == "automate"
        for task_id in plan.initial:
            # the baseline never reads its library: its initial tasks need no skill
            if (scratch or task_id in present) and task_id not in state["tasks"]:
                state["tasks"][task_id] = {
                    "task_id": task_id,
                    "batch": 0,
                    "method": "given",
                    "epochs_to": {},
                }
                self.save()
        request = self._request(plan.initial, continual.initial_config(config), 0)
        if request is not None:
            self.print_fn(f"{self.name}: initial library, {len(request.cells)} tasks from scratch")
            if not (yield from self._train(request)):
                return

        if config.strategy == "automate":
            # every task from scratch: no batch depends on the library, so all train together
            last = len(plan.batches)
            if stop_after_batches is not None:
                last = min(last, max(stop_after_batches, int(state["batches_done"])))
            pending = {
                task_id: number
                for number, batch in enumerate(plan.batches[:last], 1)
                if number > state["batches_done"]
                for task_id in batch
            }
            self._adopt({t: n for t, n in pending.items() if t in self.donors})
            cfg = continual.adapt_config_for(config, adaptation.NO_RETRIEVAL)
            first = min(pending.values(), default=last)
            request = self._request(list(pending), cfg, first, batch_of=pending)
            if request is not None:
                self.print_fn(f"{self.name}: batches {first}-{last}, {len(pending)} from scratch")
                if not (yield from self._train(request)):
                    return
            if last > state["batches_done"]:
                state["batches_done"] = last
                self.save()
            return

        grown = [t for t, r in state["tasks"].items() if int(r.get("batch", 0)) >= 1]
        lost = [t for t in grown if t not in present]
        if lost and state["batches_done"] < len(plan.batches):
            raise SrsaError(
                f"continual run {self.work}: its library lacks {len(lost)} skills it trained "
                f"({', '.join(lost[:3])}, ...; a state without the library it grew): bring "
                f"{self.library.path} along, or delete {self.state_path} to start the run over"
            )
        for number, batch in enumerate(plan.batches, 1):
            if number <= state["batches_done"]:
                continue
            if stop_after_batches is not None and state["batches_done"] >= stop_after_batches:
                return
            sources = [t for t in self.library.task_ids() if t not in batch]
            method = continual.method_for(config, len(sources))
            self.print_fn(
                f"{self.name}: batch {number}/{len(plan.batches)}, {len(batch)} tasks, library "
                f"of {len(sources)} skills, retrieval {method}"
            )
            retriever = None
            if method != adaptation.NO_RETRIEVAL:
                if self.features is None:
                    raise SrsaError(f"retrieval {method} needs task features (a FeatureSpace)")
                fit = None
                if method == "srsa":
                    matrix = library_matrix(
                        self.library,
                        sources,
                        self.work,
                        config,
                        self.transfer_env_factory,
                        self.print_fn,
                    )
                    fit = self.features.fit_predictor(matrix, sources, int(config.predictor_seed))
                retriever = adaptation.space_retriever(method, self.features, fit)
            cfg = continual.adapt_config_for(config, method)
            request = self._request(batch, cfg, number, retriever, sources)
            if request is not None and not (yield from self._train(request)):
                return
            state["batches_done"] = number
            self.save()


def run_continual(
    task_ids: Sequence[str],
    work_dir: str | Path,
    config: ConfigDict,
    *,
    stop_after_batches: int | None = None,
    time_limit_s: float | None = None,
    **options,
) -> ContinualResult:
    """Algorithm 2 over `task_ids` as one run alone (srsa_jax.continual's docstring); `options`
    are ContinualRun's.

    Args:
      stop_after_batches: return after this many batches are done (the rest resumes later).
      time_limit_s: training seconds a population may take in this call; an unfinished batch
        is saved and this call returns (the next one resumes it).
    """
    run = ContinualRun(task_ids, work_dir, config, **options)
    return run_together([run], stop_after_batches=stop_after_batches, time_limit_s=time_limit_s)[0]


def run_together(
    runs: Sequence[ContinualRun],
    *,
    together_dir: str | Path | None = None,
    stop_after_batches: int | None = None,
    time_limit_s: float | None = None,
) -> list[ContinualResult]:
    """Advances several independent runs (task orders, seeds, strategies of one learner setup)
    batch by batch; whatever batches they need next train as one population, in
    `together_dir` (needed for more than one run). A from-scratch cell that several runs ask
    for (same task, seed, method, reward) trains once and serves all of them."""
    if len(runs) > 1 and together_dir is None:
        raise SrsaError("run_together with several runs needs a together_dir")
    if len({run.name for run in runs}) != len(runs):
        raise SrsaError(f"runs trained together need distinct names: {[r.name for r in runs]}")
    pause_at = time.time() + float(time_limit_s) if time_limit_s else None
    steps = [run.steps(stop_after_batches) for run in runs]
    pending = {i: _advance(steps[i], None, first=True) for i in range(len(runs))}
    while any(request is not None for request in pending.values()):
        live = {i: request for i, request in pending.items() if request is not None}
        results = _train_requests(runs, live, together_dir, pause_at)
        if results is None:
            break
        for i, result in results.items():
            pending[i] = _advance(steps[i], result)
    for gen in steps:
        gen.close()
    return [run.result() for run in runs]


def _shared_settings(config: ConfigDict) -> dict:
    """A learner config without what members set for themselves (seed, SIL switch)."""
    settings = config.to_dict()
    settings.pop("seed", None)
    settings["sil"] = {k: v for k, v in settings["sil"].items() if k != "enabled"}
    return settings


def _advance(gen, results, first: bool = False):
    """The generator's next request, or None once it is done."""
    try:
        return next(gen) if first else gen.send(results)
    except StopIteration:
        return None


def _train_requests(runs, live: dict, together_dir, pause_at) -> dict | None:
    """Trains the live requests (run index -> BatchRequest) as one population; run index ->
    its results in the order of its cells, or None when the population paused."""
    import hashlib

    from srsa_jax.adapt_grid import grid_members, grid_results
    from srsa_jax.agents.population import train_population

    started = time.time()
    configs = [adaptation.learner_config(r.config) for r in live.values()]
    if len({json.dumps(_shared_settings(c), sort_keys=True, default=str) for c in configs}) > 1:
        raise SrsaError("continual runs trained together need the same learner settings")
    first = configs[0]
    # SIL is compiled in when any member uses it; each member's own switch is its method's
    first.sil.enabled = any(bool(c.sil.enabled) for c in configs)
    ids = list(dict.fromkeys(c.target_id for r in live.values() for c in r.cells))
    lead = runs[next(iter(live))]
    env = lead.env_factory(ids)
    env_ids = list(getattr(env, "task_ids", None) or ids)
    target_index = {t: env_ids.index(t) for t in ids}
    members, cells, slots, shared = [], [], {}, {}
    for i, request in live.items():
        run = runs[i]
        specs = grid_members(
            request.cells,
            run.library,
            target_index,
            request.retriever,
            request.retrieval_method,
            request.sources,
        )
        for cell, spec in zip(request.cells, specs, strict=True):
            scratch = spec.meta["retrieval"].get("source_id") is None
            if scratch and cell.name in shared:  # the same run from scratch: train it once
                slots.setdefault(i, []).append(shared[cell.name])
                continue
            if len(live) > 1 and not scratch:
                spec = dataclasses.replace(spec, name=f"{run.name}.{spec.name}")
            if scratch:
                shared[cell.name] = len(members)
            slots.setdefault(i, []).append(len(members))
            members.append(spec)
            cells.append(cell)
    if len(live) == 1:
        out_dir = lead.run_dir(next(iter(live.values())))
    else:
        names = "\n".join(spec.name for spec in members).encode()
        batches = [r.batch for r in live.values()]
        out_dir = Path(together_dir) / (
            f"b{min(batches):02d}-{max(batches):02d}-{hashlib.sha1(names).hexdigest()[:8]}"
        )
    summary = train_population(
        env, first, members, out_dir, resume=True, print_fn=lead.print_fn, pause_at=pause_at
    )
    if summary.paused:
        lead.print_fn("continual: paused at the time limit; rerun to resume the population")
        return None
    results = grid_results(cells, members, summary, first, out_dir, started)
    return {i: [results[k] for k in slots[i]] for i in live}
