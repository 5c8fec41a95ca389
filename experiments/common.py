"""What every experiment shares: presets, the task world, cached artefacts, tables and plots.

Presets:
  full   the paper's scale on a GPU: the AutoMate tasks (../shared/automate), the learner's gpu
         preset, 5 seeds, 1000 epochs of fine-tuning, 3 random 90/10 splits x 3 seeds.
  smoke  the same code path on CPU, small: the procedural smoke tasks (4), specialists trained
         with the learner's cpu-smoke preset, a 4 x 4 transfer matrix of a few episodes, tiny
         feature encoders. Its numbers are NOT the paper's numbers: they only show the pipeline
         runs end to end (and CPU compiles of the MJX env dominate its wall time).
  procedural  the 117 procedural tasks on a GPU, in stages (experiments.study): specialists as
         one population at the paper's epoch, 100 episodes a transfer pair, 3 splits of 105/12
         x 3 seeds, the adaptation grid and each continual batch as one population.
  test   the experiments' own logic in seconds: a point-mass world (tasks = action rotations,
         so zero-shot transfer falls with the angle between tasks), features computed from the
         task parameters, the real learner, library, transfer matrix, F and retrieval.

Artefacts (specialist library, transfer matrix, disassembly paths, feature encoders) are built
once per preset under the cache directory (`--cache`, default $SRSA_CACHE/experiments/<preset>)
and shared by every experiment; each step is resumable.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from ml_collections import ConfigDict

import srsa_jax  # noqa: F401  (XLA flags before jax starts)
from srsa_jax import adapt as adaptation
from srsa_jax import compile_cache
from srsa_jax.errors import SrsaError
from srsa_jax.io import atomic_write_json, atomic_write_text
from srsa_jax.paths import writable_dir

PRESETS = ("test", "smoke", "full", "procedural")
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


# ----------------------------------------------------------------------------- time budget


class Unfinished(SrsaError):
    """A stage stopped at its time budget; what it did is saved and a rerun resumes it."""


_DEADLINE = [0.0]  # time.time() by which a budgeted stage stops; 0: no budget


def set_budget(seconds: float | None) -> None:
    import time

    _DEADLINE[0] = time.time() + float(seconds) if seconds else 0.0


def seconds_left() -> float | None:
    """Seconds of the budget left (None without one)."""
    import time

    return None if not _DEADLINE[0] else _DEADLINE[0] - time.time()


def check_time(what: str) -> None:
    left = seconds_left()
    if left is not None and left <= 0:
        raise Unfinished(f"{what}: the time budget ran out; rerun the same command to resume")


# ----------------------------------------------------------------------------- presets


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
    cfg.specialist_epochs = {"test": 30, "smoke": 8, "full": 1500, "procedural": 250}[preset]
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
    cfg.learner_overrides = {
        "test": (
            "num_envs=64",
            "ppo.horizon=16",
            "ppo.minibatch_size=256",
            "ppo.num_epochs=4",
            "ppo.learning_rate=1e-3",
            "sil.learning_rate=1e-3",
            "sil.batch_size=256",
            "sil.capacity=4096",
            "network.lstm_size=32",
            "network.actor_hidden_sizes=(64, 64)",
            "network.critic_hidden_sizes=(64, 64)",
            "checkpoint.interval=0",
        ),
        "smoke": ("checkpoint.interval=0",),
        "full": (),
        "procedural": (),
    }[preset]
    return cfg


# ----------------------------------------------------------------------------- the point-mass world


def point_mass_angles() -> dict[str, float]:
    """Test tasks: the point mass whose action is rotated by this many degrees."""
    return {"pm-rot000": 0.0, "pm-rot020": 20.0, "pm-rot070": 70.0, "pm-rot160": 160.0}


def _rotated_point_mass_class():
    import jax
    import jax.numpy as jnp
    from brax.envs.base import Env, State

    from srsa_jax.agents import point_mass

    class RotatedPointMass(Env):
        """Point-mass reaching where task k rotates the commanded velocity by angles[k]; several
        tasks side by side in one program (reset_task), like the insertion env."""

        def __init__(self, angles_deg: Sequence[float], reward_mode: str = "dense"):
            cfg = point_mass.default_config()
            cfg.reward_mode = reward_mode
            self.config = cfg
            self.base = point_mass.PointMass(cfg)
            self.episode_length = self.base.episode_length
            self.angles = jnp.deg2rad(jnp.asarray(angles_deg, jnp.float32))

        def reset(self, rng):
            rng, task_rng = jax.random.split(rng)
            task = jax.random.randint(task_rng, (), 0, self.angles.shape[0])
            return self.reset_task(rng, task)

        def reset_task(self, rng, task_index):
            state = self.base.reset(rng)
            return state.replace(info={**state.info, "task_index": jnp.asarray(task_index)})

        def step(self, state: State, action):
            angle = self.angles[state.info["task_index"]]
            c, s = jnp.cos(angle), jnp.sin(angle)
            a = jnp.clip(action, -1.0, 1.0)
            rotated = jnp.stack([c * a[0] - s * a[1], s * a[0] + c * a[1]])
            nxt = self.base.step(state, rotated)
            return nxt.replace(info={**nxt.info, "task_index": state.info["task_index"]})

        @property
        def observation_size(self):
            return self.base.observation_size

        @property
        def action_size(self):
            return 2

        @property
        def backend(self):
            return "jax"

    return RotatedPointMass


def point_mass_env(task_ids: Sequence[str], reward_mode: str = "dense"):
    angles = point_mass_angles()
    unknown = [t for t in task_ids if t not in angles]
    if unknown:
        raise SrsaError(f"unknown point-mass tasks {unknown}; known: {', '.join(angles)}")
    return _rotated_point_mass_class()([angles[t] for t in task_ids], reward_mode)


class PointMassFeatures:
    """FeatureSpace of the point-mass world: features are fixed functions of the task's rotation
    (a random projection of (cos, sin) of the angle), F is the real predictor trained on the
    measured transfer matrix with noisy feature samples."""

    def __init__(self, task_ids: Sequence[str], seed: int = 0):
        from srsa_jax.features.record import TaskFeatures

        angles = point_mass_angles()
        rng = np.random.default_rng(seed)
        projection = rng.normal(size=(2, 160)).astype(np.float32)
        self.task_ids = list(task_ids)
        self.vectors = {}
        self._records = {}
        for t in self.task_ids:
            a = math.radians(angles[t])
            v = np.array([math.cos(a), math.sin(a)], np.float32) @ projection
            self.vectors[t] = v
            self._records[t] = TaskFeatures(
                task_id=t,
                geometry=v[:96],
                dynamics=v[96:128],
                action=v[128:],
                behavior=np.stack([v[:16] + 0.01 * k for k in range(4)]),
                signatures=np.stack([v[:8] + 0.01 * k for k in range(3)]),
            )

    def records(self, task_ids):
        return {t: self._records[t] for t in task_ids}

    def fit_predictor(self, matrix, train_ids, seed, source_success=None):
        import jax
        import jax.numpy as jnp

        from srsa_jax.features import predictor as predictor_module
        from srsa_jax.retrieval import TrainedPredictor

        ids = self.task_ids
        base = jnp.asarray(np.stack([self.vectors[t] for t in ids]))
        train = [t for t in train_ids if t in ids]
        pairs = predictor_module.make_pairs(matrix, ids, train, sources=train)
        cfg = predictor_module.default_config()
        cfg.update(epochs=200, batch_size=64, seed=int(seed), steps_per_log=100)

        def feature_fn(encoder_params, key):
            return base * encoder_params["scale"] + 0.05 * jax.random.normal(key, base.shape)

        rates = None
        if source_success is not None:
            rates = np.asarray([source_success.get(t, 0.0) for t in ids], np.float32)
        result = predictor_module.train_predictor(
            pairs, feature_fn, {"scale": jnp.ones(())}, cfg, source_success=rates
        )
        params = predictor_module.seed_params(result.params, 0)
        keys = jax.random.split(jax.random.PRNGKey(seed + 1), 4)
        samples = np.stack([np.asarray(feature_fn(params["encoders"], k)) for k in keys], 1)

        def with_samples(task_ids):
            return {t: self._records[t].with_srsa_samples(samples[ids.index(t)]) for t in task_ids}

        return adaptation.PredictorFit(
            TrainedPredictor(params["predictor"], cfg.hidden, rates is not None), with_samples
        )


# ----------------------------------------------------------------------------- the world


@dataclasses.dataclass
class World:
    """The tasks of a preset and how to build their envs and features."""

    preset: ConfigDict
    task_ids: list[str]
    env_factory: Callable[[Sequence[str], str], Any]  # (task ids, reward mode) -> env
    features_factory: Callable[[], adaptation.FeatureSpace]
    cache: Path
    _features: Any = None
    _envs: dict = dataclasses.field(default_factory=dict)
    _trainers: dict = dataclasses.field(default_factory=dict)
    _fits: dict = dataclasses.field(default_factory=dict)

    def fit(
        self, matrix, train_ids: Sequence[str], seed: int, source_success: bool = False
    ) -> adaptation.PredictorFit:
        """F on the measured pairs among `train_ids` of `matrix` (with the sources' own-task
        success, the matrix diagonal, when `source_success`), memoised in memory and under
        <cache>/fits (experiments and study stages share it; retraining it would only cost time)."""
        from experiments import stored

        rates = stored.own_success(matrix) if source_success else None
        path = stored.fit_path(self.cache, matrix, train_ids, seed, source_success)
        if path not in self._fits:
            fit = stored.load_fit(path, self.features())
            if fit is None:
                fit = self.features().fit_predictor(matrix, list(train_ids), seed, rates)
                stored.save_fit(path, fit, self.task_ids)
                fit = stored.load_fit(path, self.features())
            self._fits[path] = fit
        return self._fits[path]

    def features(self) -> adaptation.FeatureSpace:
        if self._features is None:
            from experiments import stored

            self._features = stored.RecordCache(self.features_factory, self.cache / "records")
        return self._features

    def env(self, task_ids: Sequence[str], reward_mode: str = "dense"):
        key = (tuple(task_ids), reward_mode)
        if key not in self._envs:
            self._envs[key] = self.env_factory(list(task_ids), reward_mode)
        return self._envs[key]

    def adapt_config(self, **changes) -> ConfigDict:
        cfg = adaptation.default_config()
        cfg.preset = self.preset.learner_preset
        cfg.epochs = self.preset.epochs
        cfg.eval_interval = self.preset.eval_interval
        cfg.eval_episodes = self.preset.eval_episodes
        cfg.learner_overrides = tuple(self.preset.learner_overrides)
        cfg.update(changes)
        return cfg

    def trainer(self, task_id: str, config: ConfigDict):
        """A learner Trainer per (task, reward, learner config without seed): seeds and variants
        that differ only in initialisation share one compile."""
        from srsa_jax.agents import train as learner

        lcfg = adaptation.learner_config(config)
        shape = lcfg.to_dict()
        shape.pop("seed")
        key = (task_id, config.reward_mode, json.dumps(shape, sort_keys=True, default=str))
        if key not in self._trainers:
            self._trainers[key] = learner.Trainer(self.env([task_id], config.reward_mode), lcfg)
        return self._trainers[key]

    def run_adapt(self, task_id, library, config, out_dir, **kwargs):
        return adaptation.adapt(
            task_id,
            library,
            config,
            out_dir,
            env=self.env([task_id], config.reward_mode),
            trainer=self.trainer(task_id, config),
            **kwargs,
        )


def default_cache(preset: str) -> Path:
    from srsa_jax.paths import cache_dir

    return cache_dir() / "experiments" / preset


def make_world(
    preset: str, cache: Path | None = None, automate_dir=None, split: str | None = None
) -> World:
    cfg = preset_config(preset)
    cache = Path(cache) if cache is not None else default_cache(preset)
    cache.mkdir(parents=True, exist_ok=True)
    if cfg.world == "point_mass":
        ids = list(point_mass_angles())
        cfg.test_tasks = fixed_test_tasks(split, ids, preset)
        return World(cfg, ids, point_mass_env, lambda: PointMassFeatures(ids), cache)
    compile_cache.enable()  # reruns skip the minutes-long compiles of the MJX env
    from srsa_jax.tasks import task_set

    ids = task_set(cfg.tasks, automate_dir)
    cfg.test_tasks = fixed_test_tasks(split, ids, preset)

    def env_factory(task_ids, reward_mode):
        from envs import make_env

        return make_env(list(task_ids), adaptation.env_config(_reward_config(reward_mode)))

    def features_factory():
        dataset = disassembly_dataset(ids, cache, cfg)
        return adaptation.PipelineFeatures(
            ids,
            dataset,
            features_config(preset),
            predictor_config(preset),
            cache_dir=cache / "features",
            automate_dir=automate_dir,
        )

    return World(cfg, ids, env_factory, features_factory, cache)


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


def _reward_config(reward_mode: str) -> ConfigDict:
    cfg = adaptation.default_config()
    cfg.reward_mode = reward_mode
    return cfg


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


def disassembly_dataset(task_ids: Sequence[str], cache: Path, cfg: ConfigDict) -> Path:
    """Scripted disassembly paths of every task (envs.disassembly), collected once."""
    from envs.disassembly import collect_disassembly

    out = cache / "disassembly"
    collect_disassembly(list(task_ids), out, num_trajectories=int(cfg.disassembly_trajectories))
    return out


# ----------------------------------------------------------------------------- cached artefacts


def specialist_library(world: World, print_fn=print):
    """A skill library with one specialist per task of the world (AutoMate: PPO from scratch,
    no SIL), trained once into the cache; resumable per task."""
    from srsa_jax.library import SkillLibrary

    library = SkillLibrary(world.cache / "library")
    present = set(library.task_ids())
    if world.preset.preset == "procedural":
        # Built by the study's library stage; a later machine may hold only the skills its
        # stage reads (the retrieved ones, the continual initial ones).
        return library
    for task_id in world.task_ids:
        if task_id in present:
            continue
        cfg = world.adapt_config(
            retrieval="none", from_scratch=True, sil=False, epochs=world.preset.specialist_epochs
        )
        result = world.run_adapt(
            task_id, library, cfg, world.cache / "specialists" / task_id, print_fn=print_fn
        )
        library.add(
            task_id,
            result.best_checkpoint or Path(result.out_dir) / adaptation.RUN_DIR,
            {
                "task_set": world.preset.tasks,
                "success": {"rate": result.final_eval_success},
                "training_steps": result.env_steps,
                "config": {"adapt": result.config},
            },
        )
    return library


def transfer_matrix(world: World, library, print_fn=print):
    """Every specialist zero-shot on every task (srsa_jax.transfer), cached and resumable."""
    from srsa_jax import transfer
    from srsa_jax.features.data import load_transfer_matrix

    out = world.cache / "transfer"
    transfer.transfer_matrix(
        library,
        world.task_ids,
        int(world.preset.transfer_episodes),
        0,
        int(world.preset.transfer_chunk),
        out,
        source_ids=world.task_ids,
        env_factory=lambda ids: world.env(ids, "dense"),
    )
    return load_transfer_matrix(out / transfer.MATRIX_FILE)


@dataclasses.dataclass
class Artefacts:
    world: World
    library: Any
    matrix: Any  # srsa_jax.features.data.TransferMatrix

    def split(self, index: int):
        """Split `index`: random (seed = index), but split 0 is --split's test tasks if given."""
        from srsa_jax.features.data import TaskSplit, split_tasks

        fixed = tuple(self.world.preset.test_tasks)
        if index == 0 and fixed:
            train = tuple(t for t in sorted(self.world.task_ids) if t not in fixed)
            return TaskSplit(train=train, test=fixed)
        return split_tasks(self.world.task_ids, self.world.preset.test_fraction, seed=index)


def artefacts(
    preset: str, cache: Path | None = None, print_fn=print, split: str | None = None
) -> Artefacts:
    world = make_world(preset, cache, split=split)
    library = specialist_library(world, print_fn)
    if preset == "procedural":
        from experiments import stored

        matrix = stored.load_matrix(world.cache)
    else:
        matrix = transfer_matrix(world, library, print_fn)
    return Artefacts(world, library, matrix)


def retriever_for(art: Artefacts, method: str, train_ids: Sequence[str], seed: int):
    """A Retriever for `method` trained (F) on the transfer matrix among `train_ids`."""
    fit = art.world.fit(art.matrix, train_ids, seed) if method == "srsa" else None
    return adaptation.space_retriever(method, art.world.features(), fit)


# ----------------------------------------------------------------------------- reports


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
    out: Path, name: str, title: str, preset: str, sections: Sequence[str], data: dict
) -> Path:
    """results/<name>.md (banner for non-full presets) and results/<name>.json (raw numbers)."""
    out.mkdir(parents=True, exist_ok=True)
    from srsa_jax.provenance import stamp

    provenance = stamp()
    parts = [f"# {title}", ""]
    if preset == "procedural":
        parts += [PROCEDURAL_BANNER, ""]
    elif preset != "full":
        parts += [SMOKE_BANNER.format(preset=preset), ""]
    parts += [
        f"Preset: `{preset}`. Command: `python -m experiments.{name} --preset {preset}`. "
        f"Card {provenance['card']}, commit {provenance['commit']}, {provenance['date']}.",
        "",
    ]
    for section in sections:
        parts += [section, ""]
    path = out / f"{name}.md"
    atomic_write_text(path, "\n".join(parts))
    atomic_write_json(out / f"{name}.json", {"preset": preset, **provenance, **data})
    return path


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


def parse_args(name: str, description: str, argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog=f"python -m experiments.{name}", description=description)
    parser.add_argument("--preset", choices=PRESETS, default="smoke")
    parser.add_argument("--out", type=Path, default=Path("results"))
    parser.add_argument(
        "--cache",
        type=Path,
        default=None,
        help="shared artefacts (default $SRSA_CACHE/experiments/<preset>)",
    )
    parser.add_argument(
        "--split",
        default=None,
        help="fixed test tasks of split 1: comma-separated ids, or 'paper' (the seed's ten "
        "AutoMate test tasks, --preset full); default a random split",
    )
    return parser.parse_args(argv)


def run_main(fn, name: str, description: str, argv=None) -> int:
    args = parse_args(name, description, argv)
    writable_dir(args.out, "--out")
    if args.cache is not None:
        writable_dir(args.cache, "--cache")
    path = fn(args.preset, args.out, cache=args.cache, split=args.split)
    print(f"wrote {path}")
    return 0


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


def adapt_dir(world: World, reward: str, variant: str, seed: int, task_id: str) -> Path:
    """Where an experiment's adaptation run lives: shared by adaptation, ablations."""
    return world.cache / "adapt" / f"{reward}-{variant}-s{seed}" / task_id


VARIANTS = {
    # name: (retrieval, sil)
    "SRSA": ("srsa", True),
    "SRSA-geom": ("geometry", True),
    "SRSA-noSIL": ("srsa", False),
    "SRSA-noRetr": ("none", True),
    "AutoMate": ("none", False),
}


def run_variant(
    art: Artefacts, variant: str, reward: str, seed: int, split_index: int = 0, print_fn=print
) -> list[adaptation.AdaptResult]:
    """One seed of one variant on every test task of split `split_index` (library = the split's
    prior tasks; F trained on their transfer matrix with this seed)."""
    method, sil = VARIANTS[variant]
    split = art.split(split_index)
    retriever = None
    if method != "none":
        retriever = retriever_for(art, method, split.train, seed)
    results = []
    for task_id in split.test:
        cfg = art.world.adapt_config(
            retrieval=method, from_scratch=method == "none", sil=sil, seed=seed, reward_mode=reward
        )
        out = adapt_dir(art.world, reward, variant, seed, task_id)
        done = adaptation.load_result(out)
        if done is None or done.config != adaptation.run_identity(cfg, task_id):
            zero_shot = None
            if method != "none":
                chosen = adaptation.retrieve_source(
                    art.library, task_id, method, retriever, list(split.train)
                )
                zero_shot = art.matrix.entry(chosen.source_id, task_id)
        else:
            zero_shot = done.zero_shot_success
        results.append(
            art.world.run_adapt(
                task_id,
                art.library,
                cfg,
                out,
                retriever=retriever,
                source_ids=list(split.train),
                zero_shot_success=zero_shot,
                print_fn=print_fn,
            )
        )
    return results
