"""The transfer matrix as a results record: results/<preset>/transfer_matrix.{md,json,png} and
the matrix itself (transfer_matrix.npz, well under a megabyte), so that the stages after it
(features, fits, retrieval, library size) can start from a checkout without the library.

    python -m experiments.matrix_report --matrix WORK/transfer/transfer_matrix.npz --preset P
"""

from __future__ import annotations

import argparse
import re
import shutil
from pathlib import Path

import numpy as np

from experiments import reports

NAME = "transfer_matrix"
MATRIX_COPY = "transfer_matrix.npz"
_PROCEDURAL_ID = re.compile(r"-c(?P<clearance>[0-9.]+)-f(?P<friction>[0-9.]+)$")


def friction_of(task_id: str) -> float | None:
    """A procedural task's friction from its id (srsa_jax.tasks.procedural.task_id_for)."""
    found = _PROCEDURAL_ID.search(task_id)
    return float(found["friction"]) if found else None


def summary(matrix) -> dict:
    """Own-task success, off-diagonal transfer and, per target, its best other source."""
    success = np.asarray(matrix.success, np.float64)
    rows = {s: i for i, s in enumerate(matrix.source_ids)}
    own, best, best_source = {}, {}, {}
    for j, target in enumerate(matrix.target_ids):
        others = [i for s, i in rows.items() if s != target]
        if target in rows:
            own[target] = float(success[rows[target], j])
        if others:
            k = max(others, key=lambda i: success[i, j])
            best[target], best_source[target] = float(success[k, j]), matrix.source_ids[k]
    off = np.array(
        [success[rows[s], j] for j, t in enumerate(matrix.target_ids) for s in rows if s != t]
    )
    best_values = np.array(list(best.values()))
    return {
        "sources": len(matrix.source_ids),
        "targets": len(matrix.target_ids),
        "episodes_per_pair_min": int(np.min(matrix.counts)) if matrix.counts.size else 0,
        "own_success_mean": float(np.mean(list(own.values()))) if own else None,
        "off_diagonal_mean": float(off.mean()) if off.size else None,
        "off_diagonal_at_0.5": float(np.mean(off >= 0.5)) if off.size else None,
        "best_other_source_mean": float(best_values.mean()) if best else None,
        "targets_with_other_source_at_0.8": int(np.sum(best_values >= 0.8)),
        "own_success": own,
        "best_other_source": {t: [best_source[t], best[t]] for t in best},
    }


def friction_blocks(matrix) -> dict[str, dict[str, float]]:
    """{source friction: {target friction: mean off-diagonal transfer}} for procedural ids."""
    success = np.asarray(matrix.success, np.float64)
    groups: dict[float, list[float]] = {}
    for i, source in enumerate(matrix.source_ids):
        for j, target in enumerate(matrix.target_ids):
            fs, ft = friction_of(source), friction_of(target)
            if source != target and fs is not None and ft is not None:
                groups.setdefault((fs, ft), []).append(success[i, j])
    table: dict[str, dict[str, float]] = {}
    for (fs, ft), values in sorted(groups.items()):
        table.setdefault(f"{fs:g}", {})[f"{ft:g}"] = float(np.mean(values))
    return table


def write(matrix_path: Path, out: Path, preset: str) -> Path:
    """Writes the record beside a copy of the matrix file; returns the Markdown path."""
    from srsa_jax import plots
    from srsa_jax.features.data import load_transfer_matrix

    matrix = load_transfer_matrix(matrix_path)
    info, blocks = summary(matrix), friction_blocks(matrix)
    out.mkdir(parents=True, exist_ok=True)
    order = sorted(matrix.target_ids, key=lambda t: (friction_of(t) or 0.0, t))
    rows = [matrix.source_ids.index(t) for t in order if t in matrix.source_ids]
    cols = [matrix.target_ids.index(t) for t in order]
    reports.plot(
        plots.heatmap,
        np.asarray(matrix.success)[np.ix_(rows, cols)],
        [matrix.source_ids[i] for i in rows],
        [matrix.target_ids[j] for j in cols],
        out / f"{NAME}.png",
        title=f"zero-shot transfer success ({info['episodes_per_pair_min']}+ episodes a pair)",
        xlabel="target task (by friction)",
        ylabel="source skill (by friction)",
        colorbar_label="success rate",
    )
    shutil.copyfile(matrix_path, out / MATRIX_COPY)
    lines = [
        f"{info['sources']} skills x {info['targets']} tasks, at least "
        f"{info['episodes_per_pair_min']} episodes a pair ([heatmap]({NAME}.png), matrix "
        f"`{MATRIX_COPY}`).",
        "",
        reports.markdown_table(
            ["measure", "value"],
            [
                ["own-task success, mean (the diagonal)", _fmt(info["own_success_mean"])],
                ["off-diagonal transfer, mean", _fmt(info["off_diagonal_mean"])],
                ["off-diagonal pairs at >= 0.5", _fmt(info["off_diagonal_at_0.5"])],
                ["best other source per task, mean", _fmt(info["best_other_source_mean"])],
                [
                    "tasks whose best other source is >= 0.8",
                    info["targets_with_other_source_at_0.8"],
                ],
            ],
        ),
    ]
    if blocks:
        targets = sorted({t for row in blocks.values() for t in row}, key=float)
        lines += [
            "",
            "Mean off-diagonal transfer by friction (rows: the source's task, columns: the "
            "target's):",
            "",
            reports.markdown_table(
                ["source \\ target", *targets],
                [[s, *(_fmt(blocks[s].get(t)) for t in targets)] for s in blocks],
            ),
        ]
    title = "Zero-shot transfer matrix"
    command = f"python -m experiments.study --preset {preset} --stage matrix"
    data = {**info, "friction_blocks": blocks}
    return reports.write_report(out, NAME, title, preset, ["\n".join(lines)], data, command)


def _fmt(value) -> str:
    return "-" if value is None else f"{value:.3f}"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.matrix_report", description=__doc__
    )
    parser.add_argument("--matrix", type=Path, required=True, help="a finished matrix npz")
    parser.add_argument("--preset", default="procedural")
    parser.add_argument("--out", type=Path, default=None, help="default results/<preset>")
    args = parser.parse_args(argv)
    path = write(args.matrix, args.out or Path("results") / args.preset, args.preset)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    from srsa_jax.errors import run_cli

    run_cli(main, "python -m experiments.matrix_report")
