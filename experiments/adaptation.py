"""Skill adaptation, dense and sparse reward (seed Tables 2 and 3, Fig. 5): SRSA (retrieved skill
fine-tuned with PPO + SIL) against the AutoMate baseline (PPO from scratch) on the test tasks,
over seeds: success at fixed epochs and learning curves.

    python -m experiments.adaptation --preset smoke|full [--out results/]
"""

import time
from pathlib import Path

import numpy as np

from experiments import common, reports
from srsa_jax import adapt as adaptation

GRID_METHODS = ("srsa", "srsa-nosil", "srsa-noretr", "automate")
VARIANTS = ("AutoMate", "SRSA")
PAPER_TEXT = {  # mean (standard deviation) of the seed's Tables 2 and 3
    "dense": "AutoMate 69.4 (12.7) vs SRSA 84.7 (3.4)",
    "sparse": "AutoMate 30.1 (9.0) vs SRSA 72.0 (4.8)",
}


def collect(art, variants, rewards, print_fn=print) -> dict:
    """runs[reward][variant] = [AdaptResult for every seed and test task]."""
    runs = {}
    for reward in rewards:
        for variant in variants:
            for seed in range(art.world.preset.seeds):
                runs.setdefault(reward, {}).setdefault(variant, []).extend(
                    common.run_variant(art, variant, reward, seed, print_fn=print_fn)
                )
    return runs


def grid_runs(
    art, rewards=("dense", "sparse"), seeds=None, print_fn=print, done=None, on_reward=None
) -> dict:
    """runs[reward][variant] from srsa_jax.adapt_grid: the test tasks of split 1 x seeds x
    GRID_METHODS as one population a reward, resumable under <cache>/grid/<reward>; F of split 1
    seed 0 retrieves for every seed, and the retrieved skills the library lacks are trained
    first (common.ensure_specialists). `done` ({reward: runs by variant}) are taken as they are;
    `on_reward(reward, by_variant)` is called as each grid finishes. Unfinished at the time
    budget: common.Unfinished."""
    from srsa_jax.adapt_grid import adapt_grid, grid_cells

    world = art.world
    split = art.split(0)
    targets = list(split.test)
    seeds = list(range(world.preset.seeds)) if seeds is None else list(seeds)
    runs = {reward: by_variant for reward, by_variant in (done or {}).items() if reward in rewards}
    rewards = [reward for reward in rewards if reward not in runs]
    if not rewards:
        return runs
    fit = world.fit(art.matrix, split.train, 0)
    retriever = adaptation.space_retriever("srsa", world.features(), fit)
    retrieved = [
        adaptation.retrieve_source(art.library, t, "srsa", retriever, split.train).source_id
        for t in targets
    ]
    common.ensure_specialists(world, art.library, retrieved, print_fn)
    lcfg = adaptation.learner_config(world.adapt_config())
    for reward in rewards:
        left = common.seconds_left()
        results = adapt_grid(
            art.library,
            grid_cells(targets, seeds, GRID_METHODS, (reward,)),
            world.env(targets, "dense"),
            lcfg,
            world.cache / "grid" / reward,
            target_index={t: i for i, t in enumerate(targets)},
            retriever=retriever,
            source_ids=list(split.train),
            print_fn=print_fn,
            pause_at=None if left is None else time.time() + max(30.0, left - 120.0),
        )
        if results is None:
            raise common.Unfinished(f"adaptation grid ({reward}): saved; rerun to resume")
        for r in results:
            if r.source_id is not None:
                r.zero_shot_success = art.matrix.entry(r.source_id, r.target_id)
            runs.setdefault(reward, {}).setdefault(r.variant, []).append(r)
        if on_reward is not None:
            on_reward(reward, runs[reward])
    return runs


def grid_identity(art) -> dict:
    """What makes two adaptation grids the same: preset, split 1's test tasks, seeds, epochs."""
    cfg = art.world.preset
    return {
        "preset": cfg.preset,
        "test_tasks": list(art.split(0).test),
        "seeds": cfg.seeds,
        "epochs": cfg.epochs,
    }


def finished_report(out: Path, reward: str, identity: dict) -> dict:
    """{reward: runs by variant} from a report an earlier process wrote at `out` for a grid of
    the same `identity` (grid_identity; a grid that finished on another machine); else {}."""
    path = Path(out) / f"adaptation-{reward}.json"
    if not path.is_file():
        return {}
    from srsa_jax.io import read_json

    data = read_json(path, "adaptation report", "delete it to train the grid again")
    if data.get("grid") != identity:
        return {}
    by_variant = data["runs"][reward]
    return {
        reward: {
            v: [adaptation.AdaptResult.from_json(r) for r in rs] for v, rs in by_variant.items()
        }
    }


def success_table(runs_by_variant: dict, test_tasks, epochs, metric) -> str:
    """Rows of `metric` on the curves at each of `epochs`, and a row of the deterministic
    evaluation at the end where the runs have one."""
    header = ["variant", "epoch", *test_tasks, "average"]
    rows = []
    for variant, results in runs_by_variant.items():
        for epoch in epochs:
            cells = _task_cells(
                results, test_tasks, lambda r, e=epoch: adaptation.success_at(r.curve, e, metric)
            )
            rows.append([variant, epoch, *cells])
        finals = [r for r in results if r.final_eval_success is not None]
        if finals:
            label = f"{max(r.epochs for r in finals)} (deterministic eval)"
            cells = _task_cells(finals, test_tasks, lambda r: r.final_eval_success)
            rows.append([variant, label, *cells])
    return reports.markdown_table(header, rows)


def _task_cells(results, test_tasks, value) -> list[str]:
    """mean (std over seeds) of value(result) for each task, then of the per-seed averages."""
    cells, per_seed = [], {}
    for task in test_tasks:
        own = [r for r in results if r.target_id == task]
        values = [value(r) for r in own]
        cells.append(reports.mean_std(values))
        for r, v in zip(own, values, strict=True):
            per_seed.setdefault(r.seed, []).append(v)
    return [*cells, reports.mean_std([float(np.mean(v)) for v in per_seed.values()])]


def panels(runs: dict) -> dict:
    out = {}
    for reward, by_variant in runs.items():
        metric = reports.curve_metric([r for rs in by_variant.values() for r in rs])
        out[f"{reward} reward ({metric})"] = {
            v: reports.curve_band(rs, metric) for v, rs in by_variant.items()
        }
    return out


def run(preset: str, out: Path, cache=None, print_fn=print, split=None) -> Path:
    art = common.artefacts(preset, cache, print_fn, split=split)
    grid = preset == "procedural"

    def write(reward, by_variant):
        return write_reward_report(art, reward, by_variant, out, grid)

    if grid:
        done = {}
        for reward in ("dense", "sparse"):
            done.update(finished_report(out, reward, grid_identity(art)))
        runs = grid_runs(art, print_fn=print_fn, done=done, on_reward=write)
    else:
        runs = collect(art, VARIANTS, ("dense", "sparse"), print_fn)
        for reward in ("dense", "sparse"):
            write(reward, runs[reward])
    return Path(out) / "adaptation-dense.md"


def write_reward_report(art, reward: str, by_variant: dict, out: Path, grid: bool) -> Path:
    """results/adaptation-<reward>.{md,json,png}: the success table at the preset's report
    epochs, the curves, and (grid) what a later process needs to take the grid as finished."""
    cfg = art.world.preset
    preset = cfg.preset
    test_tasks = list(art.split(0).test)
    notes = (
        f"Success rate (%) at fixed epochs: mean (standard deviation over "
        f"{cfg.seeds} seeds); test tasks of split 1; library = its "
        f"{len(art.split(0).train)} prior tasks"
        + (
            f"; every variant of a reward trained as one population for "
            f"{cfg.epochs} paper epochs (256 envs x 32 steps a member), SRSA "
            "retrieving with F of split 1, seed 0"
            if grid
            else ""
        )
        + ". Paper (1000 epochs, 5 seeds, average over 10 AutoMate test tasks): "
    )
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    name = f"adaptation-{reward}"
    metric = reports.curve_metric([r for rs in by_variant.values() for r in rs])
    sections = [
        notes + f"{PAPER_TEXT[reward]}. ![curves]({name}.png)",
        f"## {reward} reward (success = {metric})",
        success_table(by_variant, test_tasks, cfg.report_epochs, metric),
    ]
    data = {v: [r.to_json() for r in rs] for v, rs in by_variant.items()}
    reports.plot(reports.curves_figure, panels({reward: by_variant}), out / f"{name}.png")
    return reports.write_report(
        out,
        name,
        f"Skill adaptation, {reward} reward: SRSA vs AutoMate",
        preset,
        sections,
        {
            "reward": reward,
            "runs": {reward: data},
            **({"grid": grid_identity(art)} if grid else {}),
        },
        command=f"python -m experiments.adaptation --preset {preset}",
    )


def main(argv=None) -> int:
    return common.run_main(run, "adaptation", __doc__, argv)


if __name__ == "__main__":
    from srsa_jax.errors import run_cli

    run_cli(main, "python -m experiments.adaptation")
