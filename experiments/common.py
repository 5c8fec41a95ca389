"""What every experiment shares: the task world of a preset (experiments.presets), its cached
artefacts (specialist library, transfer matrix, disassembly paths, feature encoders, fits of F),
the time budget of a stage, the adaptation variants and the command line.

Artefacts are built once per preset under the cache directory (`--cache`, default
$SRSA_CACHE/experiments/<preset>) and shared by every experiment; each step is resumable.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from ml_collections import ConfigDict

import srsa_jax  # noqa: F401  (XLA flags before jax starts)
from experiments.point_mass_world import PointMassFeatures, point_mass_angles, point_mass_env
from experiments.presets import (
    PRESETS,
    features_config,
    fixed_test_tasks,
    predictor_config,
    preset_config,
    set_overrides,
)
from srsa_jax import adapt as adaptation
from srsa_jax import compile_cache
from srsa_jax.errors import SrsaError
from srsa_jax.paths import writable_dir

# ----------------------------------------------------------------------------- time budget


class Unfinished(SrsaError):
    """A stage stopped at its time budget; what it did is saved and a rerun resumes it."""


# Seconds a population of specialists keeps, after it pauses, for its save and the stage's writes.
SPECIALISTS_MARGIN_S = 210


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


# ----------------------------------------------------------------------------- the world

_ENVS: dict = {}  # World.env's, by (preset, world, task ids, reward mode)


@dataclasses.dataclass
class World:
    """The tasks of a preset and how to build their envs and features."""

    preset: ConfigDict
    task_ids: list[str]
    env_factory: Callable[[Sequence[str], str], Any]  # (task ids, reward mode) -> env
    features_factory: Callable[[], adaptation.FeatureSpace]
    cache: Path
    _features: Any = None
    _trainers: dict = dataclasses.field(default_factory=dict)
    _fits: dict = dataclasses.field(default_factory=dict)

    def fit(
        self, matrix, train_ids: Sequence[str], seed: int, source_success: bool = False
    ) -> adaptation.PredictorFit:
        """F on the measured pairs among `train_ids` of `matrix` (with the sources' own-task
        success, the matrix diagonal, when `source_success`), memoised in memory and under
        <cache>/fits (experiments and study stages share it; retraining it would only cost time)."""
        return self.fit_many(matrix, [(train_ids, seed)], source_success)[0]

    def fit_many(
        self, matrix, wanted: Sequence[tuple[Sequence[str], int]], source_success: bool = False
    ) -> list[adaptation.PredictorFit]:
        """fit() of every (training tasks, seed) in `wanted`; the ones not saved yet train side
        by side (one program for each number of steps an epoch)."""
        from experiments import stored

        rates = stored.own_success(matrix) if source_success else None
        features = self.features()
        if not features.encoders_id():
            features.records(self.task_ids)  # trains the encoders F reads
        features_id = features.encoders_id() + stored.config_id(
            predictor_config(self.preset.preset)
        )
        paths = [
            stored.fit_path(self.cache, matrix, ids, seed, source_success, features_id)
            for ids, seed in wanted
        ]
        todo, queued = [], set()  # (path, ids, seed) to train
        for path, (ids, seed) in zip(paths, wanted, strict=True):
            if path in self._fits or path in queued:
                continue
            fit = stored.load_fit(path, features)
            if fit is not None:
                self._fits[path] = fit
            else:
                todo.append((path, list(ids), int(seed)))
                queued.add(path)
        if todo:
            fits = features.fit_predictors(
                matrix, [ids for _, ids, _ in todo], [seed for *_, seed in todo], rates
            )
            for (path, _, _), fit in zip(todo, fits, strict=True):
                stored.save_fit(path, fit, self.task_ids)
                self._fits[path] = stored.load_fit(path, features)
        return [self._fits[path] for path in paths]

    def features(self) -> adaptation.FeatureSpace:
        if self._features is None:
            from experiments import stored

            encoders = None if self.preset.world == "point_mass" else self.cache / "features"
            self._features = stored.RecordCache(
                self.features_factory,
                self.cache / "records",
                encoders,
                features_config(self.preset.preset),
            )
        return self._features

    def env(self, task_ids: Sequence[str], reward_mode: str = "dense"):
        """The env over `task_ids`, built once a process: envs are pure functions, so the
        stages of one study process share them (117 insertion tasks build in about a minute)."""
        key = (self.preset.preset, self.preset.world, tuple(task_ids), reward_mode)
        if key not in _ENVS:
            _ENVS[key] = self.env_factory(list(task_ids), reward_mode)
        return _ENVS[key]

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


def _reward_config(reward_mode: str) -> ConfigDict:
    cfg = adaptation.default_config()
    cfg.reward_mode = reward_mode
    return cfg


def disassembly_dataset(task_ids: Sequence[str], cache: Path, cfg: ConfigDict) -> Path:
    """Scripted disassembly paths of every task (envs.disassembly), collected once."""
    from envs.disassembly import collect_disassembly
    from srsa_jax.progress import Heartbeat

    out = cache / "disassembly"
    pending = [t for t in task_ids if not (out / f"{t}.npz").is_file()]
    if not pending:
        return out
    what = f"disassembly paths of {len(pending)} tasks"
    with Heartbeat(what) as beat:
        beat.say(f"{what} into {out}: the env builds, then compiles on the first task")
        collect_disassembly(
            list(task_ids),
            out,
            num_trajectories=int(cfg.disassembly_trajectories),
            progress=lambda p: None if p.skipped else beat.say(p.line()),
        )
    return out


# ----------------------------------------------------------------------------- cached artefacts


def specialist_library(world: World, print_fn=print):
    """A skill library with one specialist per task of the world (from scratch: PPO + SIL as one
    population on the insertion env, PPO alone on the point-mass world), trained once into the
    cache; resumable."""
    from srsa_jax.library import SkillLibrary

    library = SkillLibrary(world.cache / "library")
    if world.preset.preset == "procedural":
        # Built by the study's library stage; a later machine holds only the skills its stage
        # starts from (ensure_specialists).
        return library
    ensure_specialists(world, library, world.task_ids, print_fn)
    return library


def train_specialists(world: World, library, task_ids: Sequence[str], print_fn=print, env=None):
    """srsa_jax.specialists.build_task_set over the insertion tasks `task_ids` (those `library`
    lacks train) at the preset's learner preset, overrides and specialist epochs, as one
    population that pauses, saved, SPECIALISTS_MARGIN_S before the stage's budget ends; its
    report. `env`: the env over exactly `task_ids`, already built."""
    import time

    from srsa_jax.specialists import build_task_set

    left = seconds_left()
    return build_task_set(
        library,
        list(task_ids),
        preset=world.preset.learner_preset,
        overrides=tuple(world.preset.learner_overrides),
        epochs=float(world.preset.specialist_epochs),
        task_set=world.preset.tasks,
        print_fn=print_fn,
        pause_at=None if left is None else time.time() + max(60.0, left - SPECIALISTS_MARGIN_S),
        env=env,
    )


def ensure_specialists(world: World, library, task_ids: Sequence[str], print_fn=print) -> None:
    """Trains the specialists of `task_ids` that `library` lacks, at the preset's specialist
    epochs: on the insertion world as one population (a machine without the study's library
    trains again the skills a later stage starts from; resumable, Unfinished at the budget),
    on the point-mass world one run a task."""
    present = set(library.task_ids())
    missing = [t for t in dict.fromkeys(task_ids) if t not in present]
    if not missing:
        return
    if world.preset.world == "insertion":
        print_fn(
            f"training {len(missing)} specialists that this stage starts from, as one "
            f"population ({world.preset.specialist_epochs} paper epochs): {', '.join(missing)}"
        )
        if train_specialists(world, library, missing, print_fn).paused:
            raise Unfinished(f"specialists {', '.join(missing)}: saved; rerun to resume")
        return
    for task_id in missing:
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


def transfer_matrix(world: World, library, print_fn=print):
    """Every specialist zero-shot on every task (srsa_jax.transfer), cached and resumable."""
    from srsa_jax import transfer
    from srsa_jax.features.data import load_transfer_matrix

    out = world.cache / "transfer"
    matrix_rows(world, library, world.task_ids, out)
    return load_transfer_matrix(out / transfer.MATRIX_FILE)


def matrix_rows(world: World, library, source_ids, folder: Path, on_chunk=None) -> None:
    """Rows `source_ids` of the matrix on every task into folder, resumable per chunk, saying
    what builds and compiles first and then its progress a chunk; `on_chunk(number, partial)`
    after each saved chunk (raising there stops the run, which the next call resumes)."""
    from srsa_jax import transfer

    transfer.transfer_matrix(
        library,
        world.task_ids,
        int(world.preset.transfer_episodes),
        0,
        int(world.preset.transfer_chunk),
        folder,
        source_ids=list(source_ids),
        env_factory=lambda ids: world.env(ids, "dense"),
        on_chunk=on_chunk,
        announce=f"matrix: {len(source_ids)} skills on {len(world.task_ids)} tasks",
    )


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


# ----------------------------------------------------------------------------- command line


def parse_args(name: str, description: str, argv=None, flags=None) -> argparse.Namespace:
    """The experiments' shared options; `flags` ({name: help}) adds on/off options."""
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
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a preset size, as experiments.study --set (transfer_episodes=64); repeatable",
    )
    for flag, text in (flags or {}).items():
        parser.add_argument(f"--{flag.replace('_', '-')}", action="store_true", help=text)
    return parser.parse_args(argv)


def run_main(fn, name: str, description: str, argv=None, flags=None) -> int:
    args = parse_args(name, description, argv, flags)
    writable_dir(args.out, "--out")
    if args.cache is not None:
        writable_dir(args.cache, "--cache")
    if args.set:
        set_overrides(args.set)
    extra = {flag: getattr(args, flag) for flag in flags or {}}
    path = fn(args.preset, args.out, cache=args.cache, split=args.split, **extra)
    print(f"wrote {path}")
    return 0


# ----------------------------------------------------------------------------- adaptation variants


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
