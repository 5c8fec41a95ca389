"""Skill adaptation (seed Algorithm 1, A.4.4, A.5.2, A.11): retrieve a library skill for a target
task, then fine-tune it there with PPO + SIL through the learner's init path.

Variants (seed Fig. 16): `retrieval` srsa | geometry | forward | ... (any srsa_jax.retrieval
method) | none (random initialisation, SRSA-noRetr); `sil` off is SRSA-noSIL; `from_scratch` with
`sil` off is the AutoMate baseline (PPO from a random policy).

An adaptation run writes, under its output directory:

    <out>/adapt.json   the summary: target, method, retrieved source and ranking, zero-shot
                       success of the retrieved policy, the learning curve (success per epoch),
                       final and best success (written atomically, last)
    <out>/run/         the learner's run folder (checkpoints, metrics.jsonl, summary.json)

One "epoch" is one learner iteration (a rollout of `ppo.horizon` steps in every env, then the PPO
epochs and the SIL update), as an rl_games epoch is in AutoMate and the seed.

Retrieval needs task features. `FeatureSpace` is what adaptation and continual learning ask of
them: records for any task ids, and an F trained on a transfer matrix among given tasks.
`PipelineFeatures` is the real one (srsa_jax.features on meshes and disassembly paths).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from ml_collections import ConfigDict

from srsa_jax.errors import SrsaError
from srsa_jax.io import atomic_write_json, corrupt_file_error, read_json

NO_RETRIEVAL = "none"
SUMMARY_FILE = "adapt.json"
RUN_DIR = "run"


def default_config() -> ConfigDict:
    cfg = ConfigDict()
    cfg.retrieval = "srsa"  # a srsa_jax.retrieval method, or "none" (random init)
    cfg.sil = True
    cfg.from_scratch = False  # random init whatever `retrieval` says (AutoMate with sil=False)
    cfg.preset = "gpu"  # learner preset (srsa_jax.agents.config.presets)
    cfg.seed = 0
    cfg.reward_mode = "dense"  # dense | sparse | automate (env reward; envs.insertion.REWARDS)
    # Epochs (learner iterations) of fine-tuning; 0 keeps the preset's total_env_steps.
    cfg.epochs = 0
    cfg.eval_interval = -1  # learner eval.interval in epochs; -1 keeps the preset's
    cfg.eval_episodes = 0  # learner eval.episodes; 0 keeps the preset's
    # Deterministic episodes of the retrieved policy on the target before fine-tuning (epoch 0 of
    # the curve); 0 = skip (experiments pass the transfer matrix's entry instead).
    cfg.zero_shot_episodes = 0
    cfg.learner_overrides = ()  # "key=value" strings for the learner config
    cfg.env_overrides = ()  # "key=value" strings for the env config
    return cfg


def variant_name(config: ConfigDict) -> str:
    """The seed's name of a configuration (Fig. 16 / A.11)."""
    method = NO_RETRIEVAL if config.from_scratch else config.retrieval
    if method == NO_RETRIEVAL:
        return "SRSA-noRetr" if config.sil else "AutoMate"
    name = "SRSA" if method == "srsa" else f"SRSA-{method[:4] if method == 'geometry' else method}"
    return name if config.sil else f"{name}-noSIL"


def retrieval_method(config: ConfigDict) -> str:
    return NO_RETRIEVAL if config.from_scratch else str(config.retrieval)


# ----------------------------------------------------------------------------- configs


def learner_config(config: ConfigDict) -> ConfigDict:
    """The learner config of an adaptation run: preset, overrides, seed, SIL, epochs, eval."""
    from srsa_jax.agents.config import preset_config

    cfg = preset_config(config.preset, config.learner_overrides)
    cfg.seed = int(config.seed)
    cfg.sil.enabled = bool(config.sil)
    if config.epochs:
        cfg.total_env_steps = int(config.epochs) * cfg.num_envs * cfg.ppo.horizon
    if config.eval_interval >= 0:
        cfg.eval.interval = int(config.eval_interval)
    if config.eval_episodes:
        cfg.eval.episodes = int(config.eval_episodes)
    cfg.log_interval = 1  # one history record per epoch: the learning curve
    return cfg


def env_config(config: ConfigDict) -> ConfigDict:
    """The insertion env config of an adaptation run (reward mode, with AutoMate's curriculum
    for automate, and overrides)."""
    from envs.insertion import reward_config

    return reward_config(str(config.reward_mode), config.env_overrides)


def insertion_env_factory(config: ConfigDict) -> Callable[[Sequence[str]], Any]:
    """task ids -> the insertion env over them with this run's env config."""

    def make(task_ids: Sequence[str]):
        from envs import make_env

        return make_env(list(task_ids), env_config(config))

    return make


# ----------------------------------------------------------------------------- retrieval


class Retriever(Protocol):
    def __call__(self, target_id: str, source_ids: Sequence[str]) -> list[tuple[str, float]]:
        """The sources ranked for the target, best first, as (source id, score)."""


class FeatureSpace(Protocol):
    """Task features for retrieval (seed A.4.1-A.4.3)."""

    def records(self, task_ids: Sequence[str]) -> dict:
        """{task id: TaskFeatures} (frozen pre-trained encoders; no srsa_samples)."""

    def fit_predictor(
        self, matrix, train_ids: Sequence[str], seed: int, source_success: dict | None = None
    ) -> PredictorFit:
        """F trained on the measured pairs among `train_ids` (sources and targets); with
        `source_success` ({id: own-task success}) F also reads each source's rate."""


@dataclasses.dataclass(frozen=True)
class PredictorFit:
    """A trained F and a way to give any task the srsa_samples F reads."""

    predictor: Any  # srsa_jax.retrieval.TrainedPredictor
    with_samples: Callable[[Sequence[str]], dict]  # task ids -> {id: TaskFeatures + samples}


def feature_retriever(
    method: str,
    records: Callable[[Sequence[str]], Mapping[str, Any]],
    predictor: Any = None,
) -> Retriever:
    """A Retriever over srsa_jax.retrieval.retrieve; `records(ids)` supplies TaskFeatures."""
    from srsa_jax import retrieval

    if method not in retrieval.METHODS:
        raise SrsaError(
            f"unknown retrieval method {method!r}; choose one of "
            f"{', '.join((*retrieval.METHODS, NO_RETRIEVAL))}"
        )

    def rank(target_id: str, source_ids: Sequence[str]) -> list[tuple[str, float]]:
        table = records([*source_ids, target_id])
        sources = [table[s] for s in source_ids]
        return retrieval.retrieve(method, sources, table[target_id], predictor=predictor)

    return rank


def space_retriever(method: str, space: FeatureSpace, fit: PredictorFit | None = None) -> Retriever:
    """Retriever for `method` on a FeatureSpace (srsa needs `fit`)."""
    if method == "srsa":
        if fit is None:
            raise SrsaError("retrieval srsa needs a trained transfer predictor F")
        return feature_retriever(method, fit.with_samples, fit.predictor)
    return feature_retriever(method, space.records)


def store_retriever(
    method: str,
    features_dir: str | Path,
    predictor_dir: str | Path | None = None,
    dataset_dir: str | Path | None = None,
    automate_dir=None,
) -> Retriever:
    """A Retriever on trained encoders (and F) saved by `srsa features train` /
    `srsa predictor train`; missing task features are encoded from `dataset_dir` and cached."""
    from srsa_jax.features import store

    predictor = None
    if method == "srsa":
        if predictor_dir is None:
            raise SrsaError("--retrieval srsa needs --predictor DIR (from srsa predictor train)")
        predictor = store.load_predictor(predictor_dir)[0]

    def records(task_ids):
        return store.features_for_tasks(
            features_dir,
            list(dict.fromkeys(task_ids)),
            dataset_dir=dataset_dir,
            predictor_dir=predictor_dir if method == "srsa" else None,
            automate_dir=automate_dir,
        )

    return feature_retriever(method, records, predictor)


@dataclasses.dataclass(frozen=True)
class Retrieval:
    method: str
    source_id: str | None
    score: float | None
    ranking: list  # [(source id, score)] best first

    def to_json(self) -> dict:
        return {
            "method": self.method,
            "source_id": self.source_id,
            "score": self.score,
            "ranking": [[s, float(v)] for s, v in self.ranking],
        }


def retrieve_source(
    library,
    target_id: str,
    method: str,
    retriever: Retriever | None,
    source_ids: Sequence[str] | None = None,
) -> Retrieval:
    """Ranks the library's skills (other than the target's own) for the target."""
    if method == NO_RETRIEVAL:
        return Retrieval(NO_RETRIEVAL, None, None, [])
    if retriever is None:
        raise SrsaError(f"retrieval {method!r} needs task features: pass --features DIR")
    candidates = list(source_ids) if source_ids is not None else library.task_ids()
    candidates = [s for s in candidates if s != target_id]
    if not candidates:
        raise SrsaError(
            f"the skill library {library.path} holds no skill other than {target_id!r}: "
            "add skills with srsa library build, or use --retrieval none"
        )
    ranking = retriever(target_id, candidates)
    source, score = ranking[0]
    return Retrieval(method, source, float(score), list(ranking))


# ----------------------------------------------------------------------------- curves


def learning_curve(history: Sequence[Mapping[str, Any]]) -> list[dict]:
    """One point per epoch of the learner's history: train success (stochastic policy, episodes
    that ended in that epoch) and eval success (deterministic) where measured."""
    curve = []
    for record in history:
        point = {"epoch": int(record["iteration"]), "env_steps": int(record["env_steps"])}
        if "train_success_rate" in record:
            point["train_success"] = float(record["train_success_rate"])
        if "eval_success_rate" in record:
            point["eval_success"] = float(record["eval_success_rate"])
        if "train_return" in record:
            point["train_return"] = float(record["train_return"])
        curve.append(point)
    return curve


def success_series(curve: Sequence[Mapping[str, Any]], metric: str = "train_success"):
    """(epochs, success) of the points where `metric` was measured."""
    points = [(p["epoch"], p[metric]) for p in curve if metric in p]
    return [e for e, _ in points], [s for _, s in points]


def epochs_to_reach(
    curve: Sequence[Mapping[str, Any]],
    thresholds: Sequence[float],
    metric: str = "train_success",
    zero_shot: float | None = None,
) -> dict[str, int | None]:
    """First epoch at which `metric` reaches each threshold (0 if the zero-shot success already
    does); None where it never does within the run."""
    epochs, values = success_series(curve, metric)
    if zero_shot is not None and math.isfinite(zero_shot):
        epochs, values = [0, *epochs], [zero_shot, *values]
    out: dict[str, int | None] = {}
    for level in thresholds:
        reached = [e for e, v in zip(epochs, values, strict=True) if v >= level - 1e-9]
        out[f"{level:g}"] = reached[0] if reached else None
    return out


def success_at(curve, epoch: int, metric: str = "train_success", window: int = 1) -> float:
    """Mean `metric` over the last `window` measured points at or before `epoch` (NaN if none)."""
    values = [p[metric] for p in curve if metric in p and p["epoch"] <= epoch]
    return float(np.mean(values[-window:])) if values else float("nan")


# ----------------------------------------------------------------------------- adaptation


@dataclasses.dataclass
class AdaptResult:
    target_id: str
    variant: str
    method: str
    sil: bool
    seed: int
    reward_mode: str
    retrieval: dict  # Retrieval.to_json()
    zero_shot_success: float | None  # the retrieved policy on the target, before fine-tuning
    curve: list  # learning_curve()
    epochs: int
    env_steps: int
    final_eval_success: float | None
    best_success: float | None
    best_checkpoint: str | None
    out_dir: str
    wall_time_s: float
    config: dict

    @property
    def source_id(self) -> str | None:
        return self.retrieval.get("source_id")

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> AdaptResult:
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in names})


def load_result(out_dir: str | Path) -> AdaptResult | None:
    path = Path(out_dir) / SUMMARY_FILE
    if not path.is_file():
        return None
    data = read_json(path, "adaptation summary", "delete it and run the adaptation again")
    if not isinstance(data, dict):
        raise corrupt_file_error(path, "adaptation summary", "not a JSON object")
    return AdaptResult.from_json(data)


def run_identity(config: ConfigDict, target_id: str) -> dict:
    return {"target_id": target_id, **json.loads(json.dumps(config.to_dict(), default=list))}


def adapt(
    target_id: str,
    library,
    config: ConfigDict,
    out_dir: str | Path,
    *,
    retriever: Retriever | None = None,
    source_ids: Sequence[str] | None = None,
    env=None,
    env_factory: Callable[[Sequence[str]], Any] | None = None,
    zero_shot_success: float | None = None,
    trainer=None,
    print_fn=print,
) -> AdaptResult:
    """Retrieves a skill for `target_id` from `library` and fine-tunes it there (Algorithm 1).

    Args:
      library: a SkillLibrary (its entries are the candidate sources, or `source_ids` of them).
      config: default_config() with the variant, seed, epochs, ...
      retriever: ranks sources for the target (not needed for retrieval none / from_scratch).
      env / env_factory: the target's training env (default: the insertion env of the target with
        env_config(config)).
      zero_shot_success: the retrieved policy's known success on the target (e.g. the transfer
        matrix entry); otherwise measured when config.zero_shot_episodes > 0.
      trainer: a learner Trainer built for this env and learner config (reuses its compile).
    Resumable: a finished run (adapt.json with the same identity) is returned as is; an
    interrupted one continues from its latest learner checkpoint.
    """
    from srsa_jax.agents import checkpoint as ckpt
    from srsa_jax.agents import evaluate
    from srsa_jax.agents import train as learner

    out = Path(out_dir)
    identity = run_identity(config, target_id)
    done = load_result(out)
    if done is not None and done.config == identity:
        print_fn(f"{target_id}: adaptation already done in {out} ({done.variant})")
        return done
    started = time.time()
    method = retrieval_method(config)
    chosen = retrieve_source(library, target_id, method, retriever, source_ids)
    init_path = None
    if chosen.source_id is not None:
        init_path = library.get(chosen.source_id).checkpoint_path
        print_fn(
            f"{target_id}: retrieved {chosen.source_id} with {method} "
            f"(score {chosen.score:.3f}); fine-tuning it"
        )
    else:
        print_fn(f"{target_id}: random initialisation ({variant_name(config)})")
    if env is None:
        env = (env_factory or insertion_env_factory(config))([target_id])
    lcfg = learner_config(config)
    if zero_shot_success is None and init_path is not None and config.zero_shot_episodes > 0:
        result = evaluate.evaluate_policy(
            env,
            ckpt.load_policy_params(init_path),
            int(config.zero_shot_episodes),
            seed=int(config.seed) + 104_729,
        )
        zero_shot_success = result.success_rate
    if zero_shot_success is not None:
        print_fn(f"{target_id}: zero-shot success of the initial policy {zero_shot_success:.3f}")
    summary = learner.train(
        env,
        lcfg,
        out / RUN_DIR,
        init_path=init_path,
        resume=True,
        extra_meta={"task_id": target_id, "adapt": identity, "retrieval": chosen.to_json()},
        print_fn=print_fn,
        trainer=trainer,
    )
    result = AdaptResult(
        target_id=target_id,
        variant=variant_name(config),
        method=method,
        sil=bool(config.sil),
        seed=int(config.seed),
        reward_mode=str(config.reward_mode),
        retrieval=chosen.to_json(),
        zero_shot_success=None if zero_shot_success is None else float(zero_shot_success),
        curve=learning_curve(summary.history),
        epochs=int(summary.iterations),
        env_steps=int(summary.env_steps),
        final_eval_success=summary.eval_success_rate,
        best_success=summary.best_success_rate,
        best_checkpoint=summary.best_checkpoint,
        out_dir=str(out),
        wall_time_s=time.time() - started,
        config=identity,
    )
    atomic_write_json(out / SUMMARY_FILE, result.to_json())
    return result


# ----------------------------------------------------------------------------- real features


class PipelineFeatures:
    """FeatureSpace of srsa_jax.features: encoders trained once on `task_ids` (meshes and
    disassembly paths in `dataset_dir`), F trained on demand (seed A.4.1-A.4.2)."""

    def __init__(
        self,
        task_ids: Sequence[str],
        dataset_dir: str | Path,
        features_config: ConfigDict | None = None,
        predictor_config: ConfigDict | None = None,
        cache_dir: str | Path | None = None,
        automate_dir=None,
    ):
        from srsa_jax.features import pipeline
        from srsa_jax.features import predictor as predictor_module

        self.task_ids = list(task_ids)
        self.dataset_dir = Path(dataset_dir)
        self.features_config = features_config or pipeline.default_config()
        self.predictor_config = predictor_config or predictor_module.default_config()
        self.cache_dir = Path(cache_dir) if cache_dir is not None else None
        self.automate_dir = automate_dir
        self._encoders = None
        self._task_data = None
        self._records: dict | None = None

    def _ensure(self):
        if self._encoders is not None:
            return
        from srsa_jax.progress import ChunkProgress, Heartbeat

        with Heartbeat(f"feature encoders of {len(self.task_ids)} tasks: loading") as beat:
            self._load_or_train(beat, ChunkProgress("feature encoders: ", beat.say))

    def _load_or_train(self, beat, progress):
        from srsa_jax.features import pipeline, store

        saved = self.cache_dir is not None and (self.cache_dir / store.DESCRIPTION_FILE).is_file()
        if saved:
            encoders, description = store.load_encoders(self.cache_dir)
            same_tasks = list(description["data"].get("task_ids", [])) == self.task_ids
            saved = same_tasks and store.trained_with(description, self.features_config)
        if saved:
            task_data, _, _ = pipeline.load_task_data(
                self.task_ids,
                self.dataset_dir,
                encoders.config,
                encoders.state_norm,
                encoders.action_norm,
                self.automate_dir,
            )
        else:
            task_data, state_norm, action_norm = pipeline.load_task_data(
                self.task_ids,
                self.dataset_dir,
                self.features_config,
                automate_dir=self.automate_dir,
            )
            beat.set("feature encoders: training")
            encoders, losses = pipeline.train_feature_encoders(
                task_data, state_norm, action_norm, self.features_config, progress
            )
            if self.cache_dir is not None:
                store.save_encoders(
                    self.cache_dir,
                    encoders,
                    losses,
                    pipeline.describe_task_data(task_data, self.dataset_dir),
                )
        self._encoders, self._task_data = encoders, task_data
        beat.set("feature encoders: encoding every task")
        records = pipeline.encode_tasks(encoders, task_data)
        self._records = {r.task_id: r for r in records}

    def _check(self, task_ids):
        unknown = [t for t in task_ids if t not in self._records]
        if unknown:
            raise SrsaError(f"tasks {unknown[:5]} are not in this feature space's task set")

    def records(self, task_ids: Sequence[str]) -> dict:
        self._ensure()
        self._check(task_ids)
        return {t: self._records[t] for t in task_ids}

    def fit_predictor(
        self, matrix, train_ids: Sequence[str], seed: int, source_success: dict | None = None
    ) -> PredictorFit:
        return self.fit_predictors(matrix, [train_ids], [seed], source_success)[0]

    def fit_predictors(
        self,
        matrix,
        train_sets: Sequence[Sequence[str]],
        seeds: Sequence[int],
        source_success: dict | None = None,
    ) -> list[PredictorFit]:
        """One F per (training tasks, seed), trained side by side
        (pipeline.train_transfer_predictors); as fit_predictor for each."""
        from srsa_jax.features import pipeline
        from srsa_jax.features.data import TaskSplit
        from srsa_jax.progress import ChunkProgress, Heartbeat
        from srsa_jax.retrieval import TrainedPredictor

        self._ensure()
        pcfg = self.predictor_config
        splits = []
        for train_ids in train_sets:
            train_set = set(train_ids)
            splits.append(
                TaskSplit(
                    train=tuple(t for t in self.task_ids if t in train_set),
                    test=tuple(t for t in self.task_ids if t not in train_set),
                )
            )
        sizes = sorted({len(s.train) for s in splits})
        what = f"F x {len(splits)} ({'/'.join(map(str, sizes))} training tasks)"
        with Heartbeat(what) as beat:
            progress = ChunkProgress("", beat.say, parts=4)
            member_params = pipeline.train_transfer_predictors(
                self._encoders,
                self._task_data,
                matrix,
                splits,
                [int(s) for s in seeds],
                pcfg,
                on_chunk=lambda chunk, num_chunks, loss: progress(what, chunk, num_chunks, loss),
                source_success=source_success,
                print_fn=beat.say,
            )
        index = {t: k for k, t in enumerate(self._task_data.task_ids)}
        fits = []
        for params in member_params:
            samples = pipeline.srsa_feature_samples(
                params["encoders"], self._task_data, self._encoders.config, pcfg
            )

            def with_samples(task_ids, samples=samples):
                table = self.records(task_ids)
                return {t: r.with_srsa_samples(samples[index[t]]) for t, r in table.items()}

            predictor = TrainedPredictor(
                params["predictor"], pcfg.hidden, source_success is not None
            )
            fits.append(PredictorFit(predictor, with_samples))
        return fits
