"""Ablations (seed Fig. 16/17, A.6, A.11): SRSA, SRSA-geom (geometry retrieval), SRSA-noSIL
(PPO only), SRSA-noRetr (random initialisation), with the AutoMate baseline for reference, on
the test tasks with dense reward: learning curves and success at fixed epochs.

    python -m experiments.ablations --preset smoke|full [--out results/]
"""

from pathlib import Path

from experiments import adaptation, common, reports

VARIANTS = ("SRSA", "SRSA-geom", "SRSA-noSIL", "SRSA-noRetr", "AutoMate")


def run(preset: str, out: Path, cache=None, print_fn=print, split=None) -> Path:
    art = common.artefacts(preset, cache, print_fn, split=split)
    runs = adaptation.collect(art, VARIANTS, ("dense",), print_fn)
    by_variant = runs["dense"]
    metric = reports.curve_metric([r for rs in by_variant.values() for r in rs])
    test_tasks = list(art.split(0).test)
    table = adaptation.success_table(by_variant, test_tasks, art.world.preset.report_epochs, metric)
    out.mkdir(parents=True, exist_ok=True)
    reports.plot(
        reports.curves_figure,
        {
            f"dense reward ({metric})": {
                v: reports.curve_band(rs, metric) for v, rs in by_variant.items()
            }
        },
        out / "ablations.png",
    )
    notes = (
        f"Success rate (%) ({metric}) at fixed epochs, mean (standard deviation over "
        f"{art.world.preset.seeds} seeds). Paper A.6 (SRSA-geom vs SRSA, 3 seeds): set 1 "
        "epoch 500 73.6 vs 82.8, epoch 1000 81.0 vs 84.3; set 2 67.7 vs 76.2, 71.4 vs 77.6. "
        "![curves](ablations.png)"
    )
    return reports.write_report(
        out,
        "ablations",
        "Ablations: retrieval and self-imitation",
        preset,
        [notes, table],
        {"runs": {v: [r.to_json() for r in rs] for v, rs in by_variant.items()}},
    )


def main(argv=None) -> int:
    return common.run_main(run, "ablations", __doc__, argv)


if __name__ == "__main__":
    from srsa_jax.errors import run_cli

    run_cli(main, "python -m experiments.ablations")
