"""Skill retrieval (seed Fig. 4, 11, 12, A.7, A.10): mean zero-shot transfer success of the skill
each method retrieves for the test tasks of random 90/10 splits, over predictor seeds: SRSA, SRSA
+ source success rate (F also reads each source skill's own-task success, A.7), every baseline of
srsa_jax.retrieval, a random library skill (its expected success) and the best choice (oracle).

    python -m experiments.retrieval --preset smoke|full [--out results/]
"""

import time
from pathlib import Path

import numpy as np

from experiments import common, reports, stored
from srsa_jax import retrieval

SRSA_SUCCESS = "srsa+success"
ROWS = ("srsa", SRSA_SUCCESS, *retrieval.METHODS[1:], retrieval.RANDOM, "oracle")
PAPER = {  # seed A.7 / A.10: test task sets 1-3
    "srsa": (62.7, 53.7, 44.9),
    SRSA_SUCCESS: (66.7, 53.7, 43.7),
    "l2": (51.6, 47.1, 35.3),
    "l1": (50.8, 49.0, 35.0),
    "cosine": (52.6, 46.5, 36.1),
}


def fit_all(art, print_fn=print) -> int:
    """Trains (or finds under the cache) both Fs of every split and seed, the splits' and seeds'
    Fs of each kind side by side; returns how many."""
    wanted = [
        (art.split(split_index).train, seed)
        for split_index in range(art.world.preset.splits)
        for seed in range(art.world.preset.split_seeds)
    ]
    for with_success in (False, True):
        common.check_time("fits (each F saved as it is trained)")
        what = f"F of {art.world.preset.splits} splits x {art.world.preset.split_seeds} seeds"
        what += ", with the source success" if with_success else ""
        print_fn(what)
        started = time.time()
        art.world.fit_many(art.matrix, wanted, source_success=with_success)
        print_fn(f"{what}: ready in {time.time() - started:.0f} s")
    return 2 * len(wanted)


def evaluate(art, split_index: int, seed: int) -> dict:
    """{row: RetrievalEvaluation} of every method on one split and predictor seed."""
    split = art.split(split_index)
    fit = art.world.fit(art.matrix, split.train, seed)
    records = fit.with_samples(art.world.task_ids)
    out = {}
    for method in (*retrieval.METHODS, retrieval.RANDOM):
        out[method] = retrieval.evaluate_retrieval(
            method, art.matrix, split, records, predictor=fit.predictor
        )
    with_success = art.world.fit(art.matrix, split.train, seed, source_success=True)
    out[SRSA_SUCCESS] = retrieval.evaluate_retrieval(
        "srsa",
        art.matrix,
        split,
        with_success.with_samples(art.world.task_ids),
        predictor=with_success.predictor,
        source_success=stored.own_success(art.matrix),
    )
    return out


def run(preset: str, out: Path, cache=None, print_fn=print, split=None) -> Path:
    art = common.artefacts(preset, cache, print_fn, split=split)
    cfg = art.world.preset
    scores = {m: {} for m in ROWS}  # method -> split -> [per seed]
    picks = {}
    for split_index in range(cfg.splits):
        for seed in range(cfg.split_seeds):
            evaluations = evaluate(art, split_index, seed)
            for method, evaluation in evaluations.items():
                scores[method].setdefault(split_index, []).append(evaluation.mean_success)
                picks[f"split{split_index}/seed{seed}/{method}"] = evaluation.per_target
            scores["oracle"].setdefault(split_index, []).append(evaluation.mean_oracle)
    splits = list(range(cfg.splits))
    header = [
        "method",
        *[f"test set {k + 1}" for k in splits],
        "mean (std) over sets",
        "paper (sets 1/2/3)",
    ]
    rows = []
    for method, by_split in scores.items():
        paper = PAPER.get(method)
        rows.append(
            [
                method,
                *[reports.mean_std(by_split[k]) for k in splits],
                reports.mean_std([np.mean(v) for v in by_split.values()]),
                " / ".join(f"{p:.1f}" for p in paper) if paper else "-",
            ]
        )
    table = reports.markdown_table(header, rows)
    png = out / "retrieval.png"
    out.mkdir(parents=True, exist_ok=True)
    from srsa_jax.plots import bar_chart

    reports.plot(
        bar_chart,
        {f"set {k + 1}": {m: float(np.mean(v[k])) for m, v in scores.items()} for k in splits},
        png,
        errors={
            f"set {k + 1}": {m: float(np.std(v[k])) for m, v in scores.items()} for k in splits
        },
        title=f"zero-shot transfer success of the retrieved skill ({preset})",
        ylabel="success rate",
        ylim=(0, 1),
    )
    notes = (
        f"Mean (standard deviation over {reports.count(cfg.split_seeds, 'predictor seed')}) "
        f"of the measured zero-shot success (%) of the retrieved skill, averaged over each "
        f"split's test tasks; {len(art.world.task_ids)} tasks in "
        f"{reports.count(cfg.splits, 'random split')} of {len(art.split(0).train)} "
        f"prior and {len(art.split(0).test)} test tasks. Feature encoders are trained once per "
        "preset, "
        "so methods other than srsa (whose F is retrained per seed) show no spread over seeds. "
        "srsa+success: F also reads each source skill's own-task success (the matrix "
        "diagonal). random: the expected success of a uniformly drawn prior skill. "
        f"Transfer matrix: {cfg.transfer_episodes} episodes a pair. ![plot](retrieval.png)"
    )
    measured = matrix_provenance(out)
    if measured:
        notes += (
            f" The matrix was measured on {measured['card']} at commit {measured['commit']}, "
            f"{measured['date']}."
        )
    return reports.write_report(
        out,
        "retrieval",
        "Skill retrieval: transfer success of retrieved skills",
        preset,
        [notes, table],
        {
            "scores": {m: {str(k): v for k, v in s.items()} for m, s in scores.items()},
            "picks": picks,
            "matrix": measured,
        },
    )


def matrix_provenance(out: Path) -> dict | None:
    """Card, commit and date of the transfer matrix recorded beside the report, if any (the
    matrix is measured on a GPU; retrieval from it may run anywhere)."""
    from srsa_jax.io import read_json

    path = Path(out) / "transfer_matrix.json"
    if not path.is_file():
        return None
    record = read_json(path, "transfer matrix record", "run the study's matrix stage again")
    return {key: record.get(key) for key in ("card", "commit", "date")}


def main(argv=None) -> int:
    return common.run_main(run, "retrieval", __doc__, argv)


if __name__ == "__main__":
    from srsa_jax.errors import run_cli

    run_cli(main, "python -m experiments.retrieval")
