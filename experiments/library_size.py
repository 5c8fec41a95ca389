"""Library size vs out-of-distribution transfer (seed A.8): zero-shot success of the skill SRSA
retrieves for hard targets from libraries of growing size (random subsets of the prior tasks; F
trained on each subset's own transfer matrix). Full preset: targets 00004, 00015, 00016, 00028,
00030 (AutoMate); other presets: the test tasks of split 1 stand in for them.

    python -m experiments.library_size --preset smoke|full [--out results/]
"""

from pathlib import Path

import numpy as np

from experiments import common, reports
from srsa_jax import adapt as adaptation

PAPER = {  # seed A.8, transfer success (%) of the retrieved skill
    10: {"00004": 15.9, "00015": 6.9, "00016": 0.2, "00028": 12.2, "00030": 39.1},
    50: {"00004": 12.7, "00015": 8.4, "00016": 0.3, "00028": 27.5, "00030": 49.4},
    90: {"00004": 24.2, "00015": 28.4, "00016": 19.3, "00028": 18.1, "00030": 82.6},
}


def run(preset: str, out: Path, cache=None, print_fn=print, split=None) -> Path:
    art = common.artefacts(preset, cache, print_fn, split=split)
    cfg = art.world.preset
    features = art.world.features()
    targets = [t for t in cfg.ood_tasks if t in art.world.task_ids] or list(art.split(0).test)
    prior = [t for t in art.world.task_ids if t not in targets]
    values = {}  # size -> target -> [per seed]
    for size in cfg.library_sizes:
        size = min(int(size), len(prior))
        subsets = [
            sorted(
                np.random.default_rng(1000 * size + seed)
                .choice(prior, size=size, replace=False)
                .tolist()
            )
            for seed in range(cfg.seeds)
        ]
        common.check_time(f"library_size (size {size}; Fs so far are saved)")
        # the seeds' Fs of one size train side by side
        fits = art.world.fit_many(art.matrix, [(s, i) for i, s in enumerate(subsets)])
        for subset, fit in zip(subsets, fits, strict=True):
            retriever = adaptation.space_retriever("srsa", features, fit)
            for target in targets:
                source = retriever(target, subset)[0][0]
                values.setdefault(size, {}).setdefault(target, []).append(
                    art.matrix.entry(source, target)
                )
    # size -> the mean over targets of each random library (seeds,)
    over_targets = {s: np.mean([v[t] for t in targets], axis=0) for s, v in values.items()}
    header = ["library size", "mean over targets", *targets, "paper (00004/15/16/28/30)"]
    rows = []
    for size, by_target in values.items():
        paper = PAPER.get(size)
        rows.append(
            [
                size,
                reports.mean_std(over_targets[size]),
                *[reports.mean_std(by_target[t]) for t in targets],
                " / ".join(f"{v:.1f}" for v in paper.values()) if paper else "-",
            ]
        )
    out.mkdir(parents=True, exist_ok=True)
    plot_values(values, targets, out / "library-size.png", preset)
    notes = (
        f"Measured zero-shot success (%) of the SRSA-retrieved skill on each target, mean "
        f"(standard deviation over {cfg.seeds} random libraries of that size); the mean over "
        "targets is taken per library first. Targets: "
        f"{', '.join(targets)}"
        + ("" if cfg.ood_tasks else " (procedural stand-ins for the seed's OOD tasks)")
        + ". ![plot](library-size.png)"
    )
    return reports.write_report(
        out,
        "library-size",
        "Library size vs out-of-distribution transfer",
        preset,
        [notes, reports.markdown_table(header, rows)],
        {
            "values": {str(s): v for s, v in values.items()},
            "mean_over_targets": {str(s): float(np.mean(v)) for s, v in over_targets.items()},
        },
        command=f"python -m experiments.library_size --preset {preset}",
    )


def plot_values(values: dict, targets: list, path: Path, preset: str) -> Path:
    """Success against library size: a line per target (band: one standard deviation over the
    random libraries) and their mean in black. `values[size][target]` lists one value a library."""
    from srsa_jax.plots import line_plot

    sizes = sorted(values, key=int)
    xs = [int(s) for s in sizes]
    mean = {t: np.array([np.mean(values[s][t]) for s in sizes]) for t in targets}
    std = {t: np.array([np.std(values[s][t]) for s in sizes]) for t in targets}
    curves = {t: (xs, mean[t].tolist()) for t in targets}
    bands = {t: ((mean[t] - std[t]).tolist(), (mean[t] + std[t]).tolist()) for t in targets}
    curves["mean over targets"] = (xs, np.mean([mean[t] for t in targets], axis=0).tolist())
    return reports.plot(
        line_plot,
        curves,
        path,
        bands=bands,
        highlight="mean over targets",
        title=f"transfer success of the retrieved skill vs library size ({preset})",
        xlabel="library size",
        ylabel="success rate",
        ylim=(-0.02, 1.02),
    )


def main(argv=None) -> int:
    return common.run_main(run, "library_size", __doc__, argv)


if __name__ == "__main__":
    from srsa_jax.errors import run_cli

    run_cli(main, "python -m experiments.library_size")
