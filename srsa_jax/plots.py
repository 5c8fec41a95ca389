"""Shared plotting helpers (matplotlib, Agg backend): heatmaps, bar charts, line plots.

Every function writes one PNG atomically and returns its path; none keeps global figure state.
"""

import io
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from srsa_jax.io import atomic_write_bytes


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: str | os.PathLike) -> Path:
    plt = _pyplot()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=fig.dpi, bbox_inches="tight")
    plt.close(fig)
    path = Path(path)
    atomic_write_bytes(path, buf.getvalue())
    return path


def order_by_reference(ids: Sequence[str], reference: Sequence[str]) -> list[int]:
    """Indices that sort `ids` by their position in `reference`; ids not in it follow, sorted."""
    position = {task_id: i for i, task_id in enumerate(reference)}
    return sorted(range(len(ids)), key=lambda i: (position.get(ids[i], len(position)), ids[i]))


def heatmap(
    values: np.ndarray,
    row_labels: Sequence[str],
    col_labels: Sequence[str],
    path: str | os.PathLike,
    *,
    title: str = "",
    xlabel: str = "",
    ylabel: str = "",
    colorbar_label: str = "",
    vmin: float | None = 0.0,
    vmax: float | None = 1.0,
    cmap: str = "viridis",
    annotate: bool | None = None,
    max_tick_labels: int = 60,
) -> Path:
    """Writes `values` (R, C) as a heatmap; NaN cells are grey.

    Cells are annotated with their value when `annotate` is True (default: when R*C <= 144). Tick
    labels are thinned to at most `max_tick_labels` per axis so 100 x 100 stays legible.
    """
    plt = _pyplot()
    values = np.asarray(values, dtype=float)
    if values.ndim != 2 or values.shape != (len(row_labels), len(col_labels)):
        raise ValueError(
            f"heatmap values of shape {values.shape} do not match "
            f"{len(row_labels)} row and {len(col_labels)} column labels"
        )
    rows, cols = values.shape
    size = max(4.0, min(24.0, 0.28 * max(rows, cols) + 3.0))
    fig, ax = plt.subplots(figsize=(size * max(1.0, cols / max(rows, 1)) ** 0.5 + 1.5, size))
    colormap = plt.get_cmap(cmap).with_extremes(bad="0.8")
    image = ax.imshow(
        np.ma.masked_invalid(values),
        cmap=colormap,
        vmin=vmin,
        vmax=vmax,
        aspect="auto",
        interpolation="nearest",
    )
    bar = fig.colorbar(image, ax=ax, fraction=0.046, pad=0.04)
    if colorbar_label:
        bar.set_label(colorbar_label)
    for axis_ticks, labels, set_ticks, set_labels in (
        (cols, col_labels, ax.set_xticks, ax.set_xticklabels),
        (rows, row_labels, ax.set_yticks, ax.set_yticklabels),
    ):
        stride = max(1, int(np.ceil(axis_ticks / max_tick_labels)))
        ticks = np.arange(0, axis_ticks, stride)
        set_ticks(ticks)
        set_labels([labels[i] for i in ticks], fontsize=max(4, 9 - axis_ticks // 25))
    plt.setp(ax.get_xticklabels(), rotation=90)
    if annotate is None:
        annotate = rows * cols <= 144
    if annotate:
        lo = np.nanmin(values) if vmin is None else vmin
        hi = np.nanmax(values) if vmax is None else vmax
        middle = 0.5 * (lo + hi)
        for r in range(rows):
            for c in range(cols):
                if np.isfinite(values[r, c]):
                    ax.text(
                        c,
                        r,
                        f"{values[r, c]:.2f}",
                        ha="center",
                        va="center",
                        fontsize=7,
                        color="black" if values[r, c] > middle else "white",
                    )
    ax.set_title(title)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    return _save(fig, path)


def bar_chart(
    groups: Mapping[str, Mapping[str, float]],
    path: str | os.PathLike,
    *,
    errors: Mapping[str, Mapping[str, float]] | None = None,
    title: str = "",
    ylabel: str = "",
    ylim: tuple[float, float] | None = None,
) -> Path:
    """Grouped bars: `groups[group][series] = value` (e.g. test task -> method -> success)."""
    plt = _pyplot()
    group_names = list(groups)
    series_names: list[str] = []
    for group in group_names:
        for name in groups[group]:
            if name not in series_names:
                series_names.append(name)
    width = 0.8 / max(1, len(series_names))
    x = np.arange(len(group_names))
    fig, ax = plt.subplots(figsize=(max(5.0, 0.6 * len(group_names) * len(series_names) + 2), 4))
    for i, name in enumerate(series_names):
        heights = [groups[g].get(name, np.nan) for g in group_names]
        err = None
        if errors is not None:
            err = [errors.get(g, {}).get(name, 0.0) for g in group_names]
        ax.bar(
            x + (i - (len(series_names) - 1) / 2) * width,
            heights,
            width,
            yerr=err,
            label=name,
            capsize=2,
        )
    ax.set_xticks(x)
    ax.set_xticklabels(group_names, rotation=45 if len(group_names) > 6 else 0, ha="right")
    if ylim is not None:
        ax.set_ylim(*ylim)
    ax.set_title(title)
    ax.set_ylabel(ylabel)
    if len(series_names) > 1:
        ax.legend(fontsize=8)
    return _save(fig, path)


def line_plot(
    curves: Mapping[str, tuple[Sequence[float], Sequence[float]]],
    path: str | os.PathLike,
    *,
    bands: Mapping[str, tuple[Sequence[float], Sequence[float]]] | None = None,
    title: str = "",
    xlabel: str = "",
    ylabel: str = "",
    ylim: tuple[float, float] | None = None,
    highlight: str | None = None,
) -> Path:
    """One line per `curves[name] = (x, y)`; optional shaded `bands[name] = (low, high)`; the
    curve named `highlight` drawn thick and black. Over 10 curves the colours come from tab20
    and the legend stands beside the axes."""
    plt = _pyplot()
    many = len(curves) > 10
    fig, ax = plt.subplots(figsize=(8.5 if many else 6, 4))
    colours = plt.get_cmap("tab20").colors if many else None
    for i, (name, (xs, ys)) in enumerate(curves.items()):
        style = {"color": colours[i % len(colours)]} if colours else {}
        if name == highlight:
            style = {"color": "black", "linewidth": 2.5}
        (line,) = ax.plot(xs, ys, label=name, **style)
        if bands is not None and name in bands:
            low, high = bands[name]
            ax.fill_between(xs, low, high, color=line.get_color(), alpha=0.15 if many else 0.2)
    if ylim is not None:
        ax.set_ylim(*ylim)
    ax.set_title(title)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if many:
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    elif len(curves) > 1:
        ax.legend(fontsize=8)
    return _save(fig, path)
