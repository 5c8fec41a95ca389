"""What a training run leaves beside its checkpoints: TensorBoard scalars and success curves."""

from collections.abc import Mapping, Sequence
from pathlib import Path


class _NullWriter:
    def add_scalar(self, *args, **kwargs):
        pass

    def close(self):
        pass


def tensorboard_writer(path: Path):
    """A tensorboardX SummaryWriter at `path`, or a writer that drops everything without it."""
    try:
        from tensorboardX import SummaryWriter
    except ImportError:  # optional at run time
        return _NullWriter()
    return SummaryWriter(str(path))


def plot_success_curves(
    series: Mapping[str, tuple[Sequence[float], Sequence[float]]], xlabel: str, path: Path
) -> None:
    """One line per label (xs, ys) of success rates in [0, 1], written to `path` (PNG)."""
    if not any(xs for xs, _ in series.values()):
        return
    try:
        import matplotlib
    except ImportError:  # a bare accelerator image; the JSON history holds the same numbers
        return

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for label, (xs, ys) in series.items():
        if xs:
            ax.plot(xs, ys, marker="o" if len(xs) < 30 else None, label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
