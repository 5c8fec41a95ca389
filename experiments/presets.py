"""Sizes of every experiment for each preset, and the features and predictor F they train.

full   the paper's scale on a GPU: the AutoMate tasks (../shared/automate), the learner's gpu
       preset, 5 seeds, 1000 epochs of fine-tuning, 3 random 90/10 splits x 3 seeds.
smoke  the same code path on CPU, small: the procedural smoke tasks (4), specialists trained
       with the learner's cpu-smoke preset, a 4 x 4 transfer matrix of a few episodes, tiny
       feature encoders. Its numbers are NOT the paper's numbers: they only show the pipeline
       runs end to end (and CPU compiles of the MJX env dominate its wall time).
procedural  the 117 procedural tasks on a GPU, in stages (experiments.study): specialists as
       one population at the paper's epoch, 100 episodes a transfer pair, 3 splits of 105/12
       x 3 seeds, the adaptation grid and each continual batch as one population.
test   the experiments' own logic in seconds: a point-mass world (experiments.point_mass_world:
       tasks = action rotations, so zero-shot transfer falls with the angle between tasks),
       features computed from the task parameters, the real learner, library, transfer matrix,
       F and retrieval.
"""

from __future__ import annotations

from collections.abc import Sequence

from ml_collections import ConfigDict

from srsa_jax.errors import SrsaError

PRESETS = ("test", "smoke", "full", "procedural")
# Scalar values set over every preset by `experiments.study --set KEY=VALUE` (set_overrides).
_OVERRIDES: dict = {}
PAPER_TEST_TASKS = (  # seed Tables 2 and 3
    "01029", "01036", "01041", "01053", "01079", "01092", "01102", "01125", "01129", "01136",
)  # fmt: skip
PROCEDURAL_BANNER = (
    "> **procedural preset:** the 117 procedural plug/socket tasks of this project, not the "
    "paper's 100 AutoMate tasks; compare orderings and trends with the seed, not values."
)
SMOKE_BANNER = (
    "> **{preset} preset: these numbers are NOT paper numbers.** They come from a tiny CPU "
    "configuration that only shows the pipeline runs end to end (real training, transfer "
    "matrix, features, predictor and retrieval, all small). Run `--preset full` on a GPU for "
    "numbers comparable with the seed."
)


def preset_config(preset: str) -> ConfigDict:
    """Sizes of every experiment for a preset."""
    if preset not in PRESETS:
        raise SrsaError(f"unknown preset {preset!r}: use one of {', '.join(PRESETS)}")
    cfg = ConfigDict()
    cfg.preset = preset
    cfg.world = {
        "test": "point_mass",
        "smoke": "insertion",
        "full": "insertion",
        "procedural": "insertion",
    }[preset]
    cfg.tasks = {
        "test": "point_mass",
        "smoke": "smoke",
        "full": "automate",
        "procedural": "procedural",
    }[preset]
    cfg.seeds = {"test": 2, "smoke": 2, "full": 5, "procedural": 5}[preset]
    cfg.splits = {"test": 2, "smoke": 3, "full": 3, "procedural": 3}[preset]
    cfg.split_seeds = {"test": 2, "smoke": 3, "full": 3, "procedural": 3}[
        preset
    ]  # predictor seeds per split
    cfg.test_fraction = {"test": 0.34, "smoke": 0.25, "full": 0.1, "procedural": 12 / 117}[preset]
    # Learner preset and epochs for the library's specialists and for fine-tuning.
    cfg.learner_preset = {
        "test": "cpu-smoke",
        "smoke": "cpu-smoke",
        "full": "gpu",
        "procedural": "paper",
    }[preset]
    cfg.specialist_epochs = {"test": 30, "smoke": 8, "full": 1500, "procedural": 140}[preset]
    cfg.epochs = {"test": 12, "smoke": 8, "full": 1000, "procedural": 100}[preset]
    cfg.report_epochs = {
        "test": (4, 12),
        "smoke": (4, 8),
        "full": (500, 1000),
        "procedural": (50, 100),
    }[preset]
    cfg.eval_interval = {"test": 4, "smoke": 4, "full": 50, "procedural": 0}[preset]
    cfg.eval_episodes = {"test": 64, "smoke": 8, "full": 256, "procedural": 128}[preset]
    cfg.transfer_episodes = {"test": 64, "smoke": 8, "full": 1000, "procedural": 100}[preset]
    cfg.transfer_chunk = {"test": 4096, "smoke": 256, "full": 16384, "procedural": 16384}[preset]
    cfg.disassembly_trajectories = {"test": 0, "smoke": 8, "full": 100, "procedural": 100}[preset]
    cfg.continual_seeds = {"test": 1, "smoke": 1, "full": 5, "procedural": 1}[preset]
    cfg.continual_initial = {"test": 2, "smoke": 2, "full": 10, "procedural": 17}[preset]
    cfg.continual_batch = {"test": 1, "smoke": 1, "full": 10, "procedural": 10}[preset]
    # batches of new tasks a run adds after its initial library; 0: as many as the tasks make
    cfg.continual_batches = 0
    cfg.geometry_until = {"test": 3, "smoke": 3, "full": 40, "procedural": 40}[preset]
    cfg.library_sizes = {
        "test": (1, 2),
        "smoke": (1, 2, 3),
        "full": (10, 50, 90),
        "procedural": (10, 50, 90),
    }[preset]
    cfg.ood_tasks = {
        "test": (),
        "smoke": (),
        "full": ("00004", "00015", "00016", "00028", "00030"),
        "procedural": (),
    }[preset]
    # Fixed test tasks of split 1 (--split); () keeps the random split.
    cfg.test_tasks = ()
    cfg.continual_orders = {"test": 1, "smoke": 1, "full": 2, "procedural": 2}[preset]
    # Learner overrides on top of the preset (the point-mass world's small networks).
    from srsa_jax.agents import point_mass

    cfg.learner_overrides = {
        "test": (*point_mass.SMALL_LEARNER, "checkpoint.interval=0"),
        "smoke": ("checkpoint.interval=0",),
        "full": (),
        # A population checkpoint of 117 members is ~10.5 GB: save on a pause and at the end
        # (a budgeted stage pauses before its call ends), not every 50 iterations.
        "procedural": ("checkpoint.interval=0",),
    }[preset]
    cfg.update(_OVERRIDES)
    return cfg


def set_overrides(assignments: Sequence[str]) -> dict:
    """Parses KEY=VALUE settings of a preset's scalar sizes (`transfer_episodes=50`) and applies
    them to every preset_config of this process; returns them as a dict."""
    base = preset_config("procedural")
    parsed = {}
    for text in assignments:
        key, sep, value = text.partition("=")
        key = key.strip()
        if not sep or key not in base:
            raise SrsaError(f"--set {text!r}: use KEY=VALUE with KEY one of {', '.join(base)}")
        kind = type(base[key])
        if kind not in (int, float, str, bool):
            raise SrsaError(f"--set {text!r}: {key} is not a number or a word; it cannot be set")
        try:
            parsed[key] = value.strip().lower() in ("1", "true") if kind is bool else kind(value)
        except ValueError:
            need = f"{key} needs a value of type {kind.__name__}"
            raise SrsaError(f"--set {text!r}: {need}") from None
    _OVERRIDES.clear()
    _OVERRIDES.update(parsed)
    return dict(parsed)


def overrides() -> dict:
    """The settings of set_overrides in force."""
    return dict(_OVERRIDES)


def fixed_test_tasks(split: str | None, ids: Sequence[str], preset: str) -> tuple[str, ...]:
    """The test tasks --split names: 'paper' (the seed's ten, full preset) or 'ID,ID,...'."""
    if not split:
        return ()
    if split == "paper":
        if preset != "full":
            raise SrsaError("--split paper names AutoMate tasks: use it with --preset full")
        chosen = PAPER_TEST_TASKS
    else:
        chosen = tuple(t.strip() for t in split.split(",") if t.strip())
    unknown = [t for t in chosen if t not in ids]
    if unknown or len(chosen) >= len(ids) or not chosen:
        raise SrsaError(
            f"--split {split!r}: {unknown[:5] or 'no prior task left'}; name test tasks of the "
            f"preset's {len(ids)} (comma-separated), or 'paper' with --preset full"
        )
    return tuple(sorted(chosen))


def features_config(preset: str) -> ConfigDict:
    from srsa_jax.features import pipeline

    cfg = pipeline.default_config()
    if preset == "full":
        return cfg
    if preset == "procedural":  # the geometry epochs cut so the stage fits one GPU call
        cfg.geometry.epochs = 2000
        return cfg
    cfg.geometry.update(
        num_points=128,
        pool_points=512,
        epochs=20,
        steps_per_log=10,
        point_features=(32, 64),
        head_features=(64,),
        decoder_features=(64, 128),
    )
    cfg.dynamics.update(
        epochs=5, encoder_features=(32, 32), forward_features=(32, 32), steps_per_log=10
    )
    cfg.action.update(
        epochs=5, encoder_features=(32, 32), decoder_features=(32, 32), steps_per_log=10
    )
    cfg.behavior.update(
        epochs=5,
        pairs_per_task=50,
        encoder_features=(32,),
        decoder_features=(32,),
        steps_per_log=10,
    )
    cfg.encode.update(cloud_samplings=2, segment_stride=4, srsa_samples=3)
    return cfg


def predictor_config(preset: str) -> ConfigDict:
    from srsa_jax.features import predictor

    cfg = predictor.default_config()
    if preset not in ("full", "procedural"):
        cfg.update(
            epochs=20, num_points=128, segments_per_sample=2, batch_size=16, steps_per_log=10
        )
    return cfg
