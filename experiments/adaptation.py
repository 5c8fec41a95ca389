"""Skill adaptation, dense and sparse reward (seed Tables 2 and 3, Fig. 5): SRSA (retrieved skill
fine-tuned with PPO + SIL) against the AutoMate baseline (PPO from scratch) on the test tasks,
over seeds: success at fixed epochs and learning curves.

    python -m experiments.adaptation --preset smoke|full [--out results/]
"""

from pathlib import Path

import numpy as np

from experiments import common
from srsa_jax import adapt as adaptation

PAPER = {"dense": {"AutoMate": 69.4, "SRSA": 84.7}, "sparse": {"AutoMate": 30.1, "SRSA": 72.0}}
VARIANTS = ("AutoMate", "SRSA")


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


def success_table(runs_by_variant: dict, test_tasks, epochs, metric) -> str:
    header = ["variant", "epoch", *test_tasks, "average"]
    rows = []
    for variant, results in runs_by_variant.items():
        for epoch in epochs:
            cells = []
            per_seed_average = {}
            for task in test_tasks:
                values = [
                    adaptation.success_at(r.curve, epoch, metric)
                    for r in results
                    if r.target_id == task
                ]
                cells.append(common.mean_std(values))
                for r, v in zip([r for r in results if r.target_id == task], values, strict=True):
                    per_seed_average.setdefault(r.seed, []).append(v)
            averages = [float(np.mean(v)) for v in per_seed_average.values()]
            rows.append([variant, epoch, *cells, common.mean_std(averages)])
    return common.markdown_table(header, rows)


def panels(runs: dict) -> dict:
    out = {}
    for reward, by_variant in runs.items():
        metric = common.curve_metric([r for rs in by_variant.values() for r in rs])
        out[f"{reward} reward ({metric})"] = {
            v: common.curve_band(rs, metric) for v, rs in by_variant.items()
        }
    return out


def run(preset: str, out: Path, cache=None, print_fn=print) -> Path:
    art = common.artefacts(preset, cache, print_fn)
    runs = collect(art, VARIANTS, ("dense", "sparse"), print_fn)
    test_tasks = list(art.split(0).test)
    sections = [
        f"Success rate (%) at fixed epochs: mean (standard deviation over "
        f"{art.world.preset.seeds} seeds); test tasks of split 1; library = its "
        f"{len(art.split(0).train)} prior tasks. Paper (1000 epochs, 5 seeds, average over 10 "
        f"AutoMate test tasks): dense AutoMate 69.4 (12.7) vs SRSA 84.7 (3.4); sparse 30.1 "
        f"(9.0) vs 72.0 (4.8). ![curves](adaptation.png)"
    ]
    data = {}
    for reward in ("dense", "sparse"):
        metric = common.curve_metric([r for rs in runs[reward].values() for r in rs])
        sections.append(f"## {reward} reward (success = {metric})")
        sections.append(
            success_table(runs[reward], test_tasks, art.world.preset.report_epochs, metric)
        )
        data[reward] = {v: [r.to_json() for r in rs] for v, rs in runs[reward].items()}
    out.mkdir(parents=True, exist_ok=True)
    common.plot(common.curves_figure, panels(runs), out / "adaptation.png")
    return common.write_report(
        out, "adaptation", "Skill adaptation: SRSA vs AutoMate", preset, sections, {"runs": data}
    )


def main(argv=None) -> int:
    return common.run_main(run, "adaptation", __doc__, argv)


if __name__ == "__main__":
    from srsa_jax.errors import run_cli

    run_cli(main, "python -m experiments.adaptation")
