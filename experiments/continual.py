"""Continual learning (seed Algorithm 2, A.5.3, Fig. 13): epochs needed to reach success 0.5 /
0.6 / 0.7 / 0.8 for every batch of new tasks, SRSA (library grows, retrieval + PPO/SIL) against
AutoMate (every task from scratch).

    python -m experiments.continual --preset smoke|full [--out results/] [--saved]
"""

from pathlib import Path

import numpy as np
from ml_collections import ConfigDict

from experiments import common, reports
from srsa_jax import continual, continual_run
from srsa_jax.errors import SrsaError
from srsa_jax.library import SkillLibrary

STRATEGIES = {"SRSA": "srsa", "AutoMate": "automate"}


def continual_config(world, strategy: str, seed: int, order: int = 0) -> ConfigDict:
    cfg = continual.default_config()
    cfg.order_seed = order
    preset = world.preset
    cfg.initial, cfg.batch = int(preset.continual_initial), int(preset.continual_batch)
    cfg.max_batches = int(preset.continual_batches)
    cfg.geometry_until = int(preset.geometry_until)
    cfg.strategy = strategy
    cfg.task_set = preset.tasks
    cfg.adapt = world.adapt_config(seed=seed)
    cfg.transfer.update(
        episodes=int(preset.transfer_episodes), chunk_size=int(preset.transfer_chunk)
    )
    cfg.predictor_seed = seed
    return cfg


def _run_name(strategy: str, seed: int, order: int) -> str:
    return f"{strategy}-s{seed}" + (f"-o{order}" if order else "")


def _donors(specs, work: Path, cfg: ConfigDict) -> dict:
    """The from-scratch records that the other orders' AutoMate runs of this seed have made."""
    donors = {}
    for _, other_cfg, other_work, _ in specs:
        if other_work != work and other_cfg.adapt.seed == cfg.adapt.seed:
            donors.update(continual.scratch_records(other_work, cfg))
    return donors


def _unseeded(work: Path, initial) -> list[str]:
    """The initial tasks a run's own library does not hold yet (seeded_library copies them)."""
    have = set(SkillLibrary(work / "library").task_ids())
    return [t for t in initial if t not in have]


def _finished(work: Path, plan) -> bool:
    """Whether the run in `work` has done every batch (its state may come from another machine,
    without the library it grew there)."""
    state = continual.read_state(work)
    return state is not None and int(state.get("batches_done", 0)) >= len(plan.batches)


def _needs_initial_skills(strategy: str, work: Path, plan) -> bool:
    """SRSA's runs retrieve from their initial library until they are done; the baseline's
    never read it."""
    return strategy == "srsa" and not _finished(work, plan)


def seeded_library(art, work: Path, initial) -> SkillLibrary:
    """The initial library: copies of the cached specialists of the initial tasks."""
    library = SkillLibrary(work / "library")
    for task_id in _unseeded(work, initial):
        entry = art.library.get(task_id)
        library.add(task_id, entry.checkpoint_path, dict(entry.meta))
    return library


def _specs(world) -> list:
    """(name, config, work folder, plan) of every run: orders x strategies x seeds."""
    specs = []
    for order in range(int(world.preset.continual_orders)):
        for name, strategy in STRATEGIES.items():
            for seed in range(world.preset.continual_seeds):
                cfg = continual_config(world, strategy, seed, order)
                work = world.cache / "continual" / _run_name(strategy, seed, order)
                specs.append((name, cfg, work, continual.plan_batches(world.task_ids, cfg)))
    return specs


def saved_result(world, cfg: ConfigDict, work: Path, plan) -> continual.ContinualResult:
    """The result a run's state.json holds (the batches it has done), without its library."""
    state = continual.read_state(work)
    if state is None:
        raise SrsaError(f"continual run {work} has no state.json: run the continual stage first")
    continual.check_state(state, work)
    if not continual.same_run(state.get("identity"), continual.identity_of(world.task_ids, cfg)):
        raise SrsaError(
            f"{work / continual.STATE_FILE} was written with other tasks or settings: pass the "
            "--preset and --set of the run that wrote it"
        )
    return continual.ContinualResult(
        str(work), plan, dict(state["tasks"]), int(state["batches_done"]), []
    )


def run(preset: str, out: Path, cache=None, print_fn=print, split=None, saved=False) -> Path:
    """Trains every run's batches (or, `saved`, reads the batches their states hold) and writes
    the report of the batches that every run has done."""
    if saved:
        world = common.make_world(preset, cache, split=split)
        specs = _specs(world)
        outcomes = [saved_result(world, cfg, work, plan) for _, cfg, work, plan in specs]
    else:
        world, specs, outcomes = _train(preset, cache, print_fn, split)
    results = {}
    for (name, *_), result in zip(specs, outcomes, strict=True):
        results.setdefault(name, []).append(result)
    return write_report(world, preset, out, results, saved)


def _train(preset: str, cache, print_fn, split):
    art = common.artefacts(preset, cache, print_fn, split=split)
    world = art.world
    # The insertion env over every task serves each population: one program, whose compile the
    # persistent cache keeps for the next one.
    if world.preset.world == "insertion":
        env_factory = lambda ids: world.env(world.task_ids, "dense")  # noqa: E731
    else:
        env_factory = lambda ids: world.env(ids, "dense")  # noqa: E731
    specs = _specs(world)
    # the initial skills an unfinished SRSA run starts from, trained first where the library
    # lacks them
    seeded = [_needs_initial_skills(cfg.strategy, work, plan) for _, cfg, work, plan in specs]
    starts = [
        t
        for (_, _, work, plan), seed_it in zip(specs, seeded, strict=True)
        if seed_it
        for t in _unseeded(work, plan.initial)
    ]
    common.ensure_specialists(world, art.library, starts, print_fn)
    runs = [
        continual_run.ContinualRun(
            world.task_ids,
            work,
            cfg,
            library=(
                seeded_library(art, work, plan.initial)
                if seed_it
                else SkillLibrary(work / "library")
            ),
            features=world.features(),
            env_factory=env_factory,
            # the library's transfer pairs play on the same env (built and compiled once)
            transfer_env_factory=env_factory,
            donors=_donors(specs, work, cfg),
            print_fn=print_fn,
        )
        for (_, cfg, work, plan), seed_it in zip(specs, seeded, strict=True)
    ]
    # every run's next batches train as one population (the orders, seeds and strategies are
    # independent runs of one learner setup)
    left = common.seconds_left()
    outcomes = continual_run.run_together(
        runs,
        together_dir=world.cache / "continual" / "together",
        time_limit_s=None if left is None else max(30.0, left - 240.0),
    )
    for (name, *_), result in zip(specs, outcomes, strict=True):
        if result.batches_done < len(result.plan.batches):
            raise common.Unfinished(f"continual {name}: saved; rerun")
    return world, specs, outcomes


def write_report(world, preset: str, out: Path, results: dict, saved: bool = False) -> Path:
    """continual.{md,json,png} over the batches that every run of `results` ({strategy name:
    [ContinualResult]}) has done."""
    levels = continual.default_config().thresholds
    everyone = [r for rs in results.values() for r in rs]
    # a state may hold more batches than this cap plans (continual_batches)
    batches = min(min(r.batches_done, len(r.plan.batches)) for r in everyone)
    planned = max(len(r.plan.batches) for r in everyone)
    if batches < 1:
        raise SrsaError("no continual run has finished its first batch yet: nothing to report")
    header = ["batch", *[f"{n} to {lv:g}" for lv in levels for n in STRATEGIES]]
    rows = []

    def epochs(name, batch, level):
        values = []
        for result in results[name]:
            for record in result.tasks.values():
                if batch is None:
                    wanted = 1 <= record["batch"] <= batches
                else:
                    wanted = record["batch"] == batch
                if not wanted:
                    continue
                got = record["epochs_to"].get(f"{level:g}")
                values.append(got if got is not None else record["epochs"])
        return values

    def cell(values):
        return f"{np.mean(values):.1f} ({np.std(values):.1f})" if values else "-"

    for batch in [*range(1, batches + 1), None]:
        rows.append(
            [
                "all" if batch is None else batch,
                *[cell(epochs(n, batch, lv)) for lv in levels for n in STRATEGIES],
            ]
        )
    table = reports.markdown_table(header, rows)
    from srsa_jax.plots import bar_chart

    out.mkdir(parents=True, exist_ok=True)
    reports.plot(
        bar_chart,
        {
            f"batch {b}": {n: float(np.mean(epochs(n, b, 0.8))) for n in STRATEGIES}
            for b in range(1, batches + 1)
        },
        out / "continual.png",
        errors={
            f"batch {b}": {n: float(np.std(epochs(n, b, 0.8))) for n in STRATEGIES}
            for b in range(1, batches + 1)
        },
        title=f"epochs to reach success 0.8 per batch ({preset})",
        ylabel="epochs",
    )
    partial = (
        f" The runs planned {planned} batches; the table covers the {batches} that every run "
        "has done."
        if batches < planned
        else ""
    )
    source = " Read from the runs' state.json files." if saved else ""
    notes = (
        f"Epochs to reach each success level: mean (standard deviation over tasks and "
        f"{world.preset.continual_seeds} seeds); a task that never reached a level counts as "
        f"its epoch budget ({world.preset.epochs}). Initial library of "
        f"{world.preset.continual_initial}, {batches} batches of "
        f"{world.preset.continual_batch} (the runs' next batches train as one population), "
        f"{world.preset.continual_orders} task "
        "order(s); epochs are "
        "paper epochs (256 envs x 32 steps a member); "
        "geometry retrieval while the library holds "
        f"fewer than {world.preset.geometry_until} skills, then F on the library's own transfer "
        f"matrix.{partial}{source} Paper (Fig. 13, 90 tasks, 5 runs): SRSA needs markedly "
        "fewer epochs than AutoMate at every level. ![plot](continual.png)"
    )
    data = {
        n: [{"tasks": r.tasks, "batches_done": r.batches_done} for r in rs]
        for n, rs in results.items()
    }
    return reports.write_report(
        out,
        "continual",
        "Continual learning: epochs to success levels",
        preset,
        [notes, table],
        {"results": data, "batches_reported": batches, "batches_planned": planned},
    )


def main(argv=None) -> int:
    saved = "report the batches the runs' state.json files hold, without training"
    return common.run_main(run, "continual", __doc__, argv, flags={"saved": saved})


if __name__ == "__main__":
    from srsa_jax.errors import run_cli

    run_cli(main, "python -m experiments.continual")
