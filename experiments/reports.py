"""What an experiment writes: mean (std) cells, markdown tables, results/<name>.md and .json
stamped with card, commit and date (a banner on non-full presets), learning-curve bands and their
figures (skipped without matplotlib)."""

from __future__ import annotations

import math
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from experiments.presets import PROCEDURAL_BANNER, SMOKE_BANNER
from srsa_jax import adapt as adaptation
from srsa_jax.io import atomic_write_json, atomic_write_text


def mean_std(values: Sequence[float], scale: float = 100.0, digits: int = 1) -> str:
    """'62.7 (5.7)': mean and standard deviation (over seeds) in percent; '-' if empty."""
    values = [v for v in values if v is not None and math.isfinite(v)]
    if not values:
        return "-"
    return f"{np.mean(values) * scale:.{digits}f} ({np.std(values) * scale:.{digits}f})"


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    lines = [
        "| " + " | ".join(str(h) for h in header) + " |",
        "|" + "|".join("---" for _ in header) + "|",
    ]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def write_report(
    out: Path,
    name: str,
    title: str,
    preset: str,
    sections: Sequence[str],
    data: dict,
    command: str | None = None,
) -> Path:
    """results/<name>.md (banner for non-full presets) and results/<name>.json (raw numbers),
    both naming the command that made them: the `python -m experiments.<module> ...` this
    process runs, else `command` (default `python -m experiments.<name> --preset <preset>`)."""
    out.mkdir(parents=True, exist_ok=True)
    from srsa_jax.provenance import stamp

    command = invoked_command(command or f"python -m experiments.{name} --preset {preset}")
    provenance = stamp()
    parts = [f"# {title}", ""]
    if preset == "procedural":
        parts += [PROCEDURAL_BANNER, ""]
    elif preset != "full":
        parts += [SMOKE_BANNER.format(preset=preset), ""]
    parts += [
        f"Preset: `{preset}`. Command: `{command}`. "
        f"Card {provenance['card']}, commit {provenance['commit']}, {provenance['date']}.",
        "",
    ]
    for section in sections:
        parts += [section, ""]
    path = out / f"{name}.md"
    atomic_write_text(path, "\n".join(parts))
    record = {"preset": preset, "command": command, **provenance, **data}
    atomic_write_json(out / f"{name}.json", record)
    return path


def invoked_command(default: str) -> str:
    """`python -m experiments.<module> ARGS` when this process runs a module of experiments/
    (the study's stages record the study command), else `default`."""
    script = Path(sys.argv[0]) if sys.argv and sys.argv[0] else None
    if script is None or script.parent.name != "experiments" or script.suffix != ".py":
        return default
    args = [shlex.quote(_from_here(arg)) for arg in sys.argv[1:]]
    return " ".join([f"python -m experiments.{script.stem}", *args])


def _from_here(arg: str) -> str:
    """An absolute path under the working directory as a relative one (`--out=PATH` too): the
    command as anyone would type it in their checkout, not this machine's folders."""
    flag, sep, value = arg.partition("=") if arg.startswith("--") and "=" in arg else ("", "", arg)
    path = Path(value)
    if path.is_absolute() and path.is_relative_to(Path.cwd()):
        value = str(path.relative_to(Path.cwd()))
    return flag + sep + value


def curve_band(results: Sequence[adaptation.AdaptResult], metric: str = "train_success"):
    """(epochs, mean, low, high) over runs, on the epochs every run measured."""
    series = [dict(zip(*adaptation.success_series(r.curve, metric), strict=True)) for r in results]
    series = [s for s in series if s]
    if not series:
        return [], [], [], []
    epochs = sorted(set.intersection(*(set(s) for s in series)))
    values = np.array([[s[e] for e in epochs] for s in series])
    mean, std = values.mean(0), values.std(0)
    return epochs, mean.tolist(), (mean - std).tolist(), (mean + std).tolist()


def curve_metric(results: Sequence[adaptation.AdaptResult]) -> str:
    """eval_success when runs measured it more than once, else train_success."""
    counts = [sum("eval_success" in p for p in r.curve) for r in results]
    return "eval_success" if counts and min(counts) >= 2 else "train_success"


def quiet(*_args, **_kwargs) -> None:
    pass


def plot(fn, *args, **kwargs):
    """Calls a plotting function; without matplotlib (e.g. a bare GPU machine) says so instead."""
    try:
        return fn(*args, **kwargs)
    except ImportError as err:
        print(f"plot skipped ({err}); install matplotlib for the PNG")
        return None


def curves_figure(
    panels: dict, path: Path, xlabel: str = "epoch", ylabel: str = "success rate"
) -> Path:
    """One axes per panel; `panels[title][name] = (epochs, mean, low, high)` (mean +- std)."""
    from srsa_jax.plots import _pyplot, _save

    plt = _pyplot()
    fig, axes = plt.subplots(
        1, max(1, len(panels)), figsize=(5.5 * max(1, len(panels)), 4), squeeze=False
    )
    for ax, (title, curves) in zip(axes[0], panels.items(), strict=False):
        for name, (xs, mean, low, high) in curves.items():
            if not xs:
                continue
            (line,) = ax.plot(xs, mean, marker="o" if len(xs) < 20 else None, label=name)
            ax.fill_between(xs, low, high, color=line.get_color(), alpha=0.2)
        ax.set_title(title)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    return _save(fig, path)


def count(n: int, noun: str) -> str:
    """`1 seed`, `3 seeds`."""
    return f"{n} {noun}" + ("" if n == 1 else "s")
