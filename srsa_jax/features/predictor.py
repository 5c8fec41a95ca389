"""The transfer-success predictor F (seed A.4.2): an MLP with one hidden layer of 128 on
[z_src, z_trg] (2 x 160) giving the probability that the source task's policy solves the target.

Loss: binary cross-entropy of sigmoid(F) against the measured success rate (soft labels in [0, 1]),
each pair weighted by whether it was measured. The measured rate is the mean of Bernoulli episode
outcomes, and BCE is the matching log-likelihood, minimised exactly at the rate; unlike MSE on a
sigmoid it keeps a useful gradient when a prediction saturates at the wrong end (0 vs 1 entries
are common in transfer matrices).

F is trained while fine-tuning the three feature encoders: at every step each task's feature is
sampled afresh (cloud subsets and segments, `pipeline.sample_features`), so F sees the sampling
noise it will see at retrieval time, where predictions are averaged over sampled features.
"""

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from ml_collections import ConfigDict

from srsa_jax.errors import SrsaError
from srsa_jax.features import training
from srsa_jax.features.data import TransferMatrix
from srsa_jax.features.mlp import MLP


def default_config() -> ConfigDict:
    return ConfigDict(
        dict(
            hidden=128,
            epochs=50,  # one epoch = as many pairs as there are measured training pairs
            batch_size=256,
            learning_rate=1e-3,
            encoder_learning_rate=1e-4,
            finetune_encoders=True,
            num_points=2000,  # points per cloud when sampling features
            segments_per_sample=4,  # segments averaged into one sampled dynamics/action feature
            num_seeds=1,  # seeds trained at once (vmapped); seed s uses PRNGKey(seed + s)
            seed=0,
            steps_per_log=50,
        )
    )


@dataclasses.dataclass(frozen=True)
class TrainedPredictor:
    """F for retrieval: one seed's params, its hidden width, and whether it also reads each
    source skill's success on its own task (seed A.7: that rate appended to the source feature)."""

    params: dict
    hidden: int = 128
    source_success: bool = False


class TransferPredictor(nn.Module):
    hidden: int = 128

    @nn.compact
    def __call__(self, source: jax.Array, target: jax.Array) -> jax.Array:
        """source, target: (..., D) task features (broadcast) -> (...,) logit of the success."""
        shape = jnp.broadcast_shapes(source.shape[:-1], target.shape[:-1])
        source = jnp.broadcast_to(source, (*shape, source.shape[-1]))
        target = jnp.broadcast_to(target, (*shape, target.shape[-1]))
        inputs = jnp.concatenate([source, target], axis=-1)
        return MLP((self.hidden, 1), name="mlp")(inputs)[..., 0]


@dataclasses.dataclass(frozen=True)
class PairSet:
    """Measured (source, target) pairs, as indices into a list of task ids."""

    task_ids: tuple[str, ...]
    source: np.ndarray  # (P,) int
    target: np.ndarray  # (P,) int
    success: np.ndarray  # (P,) float in [0, 1]
    weight: np.ndarray  # (P,) float, 0 for unmeasured


def make_pairs(
    matrix: TransferMatrix,
    task_ids: Sequence[str],
    targets: Sequence[str],
    sources: Sequence[str] | None = None,
) -> PairSet:
    """Every measured pair of `sources` (default: all of the matrix's) x `targets`."""
    index = {t: i for i, t in enumerate(task_ids)}
    sources = list(matrix.source_ids if sources is None else sources)
    missing = sorted({*sources, *targets} - set(index))
    if missing:
        raise SrsaError(f"no features for tasks {missing[:5]}: encode them first")
    rows, cols, src, trg = [], [], [], []
    for s in sources:
        for t in targets:
            rows.append(matrix.source_ids.index(s))
            cols.append(matrix.target_ids.index(t))
            src.append(index[s])
            trg.append(index[t])
    rows, cols = np.asarray(rows, int), np.asarray(cols, int)
    weight = (matrix.counts[rows, cols] > 0).astype(np.float32)
    return PairSet(
        task_ids=tuple(task_ids),
        source=np.asarray(src, np.int32),
        target=np.asarray(trg, np.int32),
        success=np.clip(matrix.success[rows, cols], 0.0, 1.0).astype(np.float32),
        weight=weight,
    )


def transfer_loss(logits: jax.Array, success: jax.Array, weight: jax.Array) -> jax.Array:
    """Weighted mean binary cross-entropy. logits, success, weight: (B,)."""
    bce = optax.sigmoid_binary_cross_entropy(logits, success)
    return jnp.sum(weight * bce) / jnp.maximum(jnp.sum(weight), 1.0)


FeatureFn = Callable[[Any, jax.Array], jax.Array]  # (encoder params, key) -> (K, D)


@dataclasses.dataclass(frozen=True)
class PredictorResult:
    params: dict  # {"predictor": F params, "encoders": encoder params}, leading seed axis
    losses: np.ndarray  # (chunks, seeds) mean BCE of each logged chunk
    config: ConfigDict


def train_predictor(
    pairs: PairSet,
    feature_fn: FeatureFn,
    encoder_params: Any,
    config: ConfigDict,
    on_chunk=None,
    source_success: np.ndarray | None = None,
) -> PredictorResult:
    """Trains F (and fine-tunes the encoders behind `feature_fn`) on the measured pairs, for
    `config.num_seeds` seeds at once; `source_success` (K,), one rate per task of
    `pairs.task_ids`, is appended to every source feature when given (the SRSA + source
    success rate variant)."""
    seeds = [int(config.seed) + s for s in range(config.num_seeds)]
    return train_predictors(
        [pairs] * len(seeds), seeds, feature_fn, encoder_params, config, on_chunk, source_success
    )


def steps_per_epoch(pairs: PairSet, batch_size: int) -> int:
    """Minibatch steps of one epoch over the measured pairs (at least one)."""
    return max(1, -(-int(np.sum(pairs.weight > 0)) // batch_size))


def _measured(pairs: PairSet) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    keep = pairs.weight > 0
    if not keep.any():
        raise SrsaError("the transfer matrix has no measured pairs among the training tasks")
    return pairs.source[keep], pairs.target[keep], pairs.success[keep]


def train_predictors(
    pair_sets: Sequence[PairSet],
    seeds: Sequence[int],
    feature_fn: FeatureFn,
    encoder_params: Any,
    config: ConfigDict,
    on_chunk=None,
    source_success: np.ndarray | None = None,
) -> PredictorResult:
    """Trains one F per member, member m on `pair_sets[m]` from PRNGKey(seeds[m]), all members
    at once under vmap (one compiled program; nothing crosses between members). Every pair
    set must give the same steps an epoch (steps_per_epoch); the result's
    params and losses carry a leading member axis."""
    if len(pair_sets) != len(seeds) or not seeds:
        raise SrsaError(f"{len(pair_sets)} pair sets for {len(seeds)} seeds: give one seed a set")
    measured = [_measured(p) for p in pair_sets]
    counts = [len(m[0]) for m in measured]
    steps = {steps_per_epoch(p, config.batch_size) for p in pair_sets}
    if len(steps) > 1:
        raise SrsaError(
            f"pair sets of {sorted(set(counts))} measured pairs take {sorted(steps)} steps an "
            "epoch: train sets of one step count together"
        )
    width = max(counts)

    def padded(column: int, dtype) -> jax.Array:
        rows = [np.resize(m[column], width) for m in measured]  # repeats: never sampled
        return jnp.asarray(np.stack(rows), dtype)

    data = (
        padded(0, jnp.int32),
        padded(1, jnp.int32),
        padded(2, jnp.float32),
        jnp.asarray(counts, jnp.int32),
    )
    task_count = len(pair_sets[0].task_ids)
    model = TransferPredictor(config.hidden)
    rates = None if source_success is None else jnp.asarray(source_success, jnp.float32)
    if rates is not None and rates.shape != (task_count,):
        raise SrsaError(
            f"source_success has shape {rates.shape}, not one rate per task "
            f"({task_count}): pass the own-task success of every task"
        )

    def source_inputs(features, index):
        if rates is None:
            return features[index]
        return jnp.concatenate([features[index], rates[index][:, None]], axis=-1)

    def labels(path, _):
        return "encoders" if path[0].key == "encoders" else "predictor"

    encoder_tx = (
        optax.adam(config.encoder_learning_rate)
        if config.finetune_encoders
        else optax.set_to_zero()
    )
    optimizer = optax.multi_transform(
        {"predictor": optax.adam(config.learning_rate), "encoders": encoder_tx},
        lambda params: jax.tree_util.tree_map_with_path(labels, params),
    )

    def loss_fn(params, key, source, target, success, count):
        feature_key, batch_key = jax.random.split(key)
        features = feature_fn(params["encoders"], feature_key)  # (K, D)
        batch = jax.random.randint(batch_key, (config.batch_size,), 0, count)
        logits = model.apply(
            params["predictor"], source_inputs(features, source[batch]), features[target[batch]]
        )
        return transfer_loss(logits, success[batch], jnp.ones_like(logits))

    def init(seed_key):
        init_key, train_key = jax.random.split(seed_key)
        dim = feature_fn(encoder_params, init_key).shape[-1]
        extra = 0 if rates is None else 1
        f_params = model.init(init_key, jnp.zeros((dim + extra,)), jnp.zeros((dim,)))
        params = {"predictor": f_params, "encoders": encoder_params}
        return training.init_train_state(params, optimizer, train_key)

    state = jax.vmap(init)(jnp.stack([jax.random.PRNGKey(int(s)) for s in seeds]))
    state, losses = training.run_training(
        training.make_sgd_step(loss_fn, optimizer),
        state,
        num_steps=config.epochs * steps.pop(),
        steps_per_log=config.steps_per_log,
        over_seeds=True,
        on_chunk=on_chunk,
        member_data=data,
    )
    return PredictorResult(params=state.params, losses=losses, config=config)


def seed_params(params: dict, seed_index: int) -> dict:
    """The params of one seed out of a PredictorResult's stacked params."""
    return jax.tree.map(lambda x: x[seed_index], params)


def predict_success(
    predictor_params,
    source_samples: jax.Array,
    target_samples: jax.Array,
    hidden: int = 128,
    source_success: jax.Array | None = None,
) -> jax.Array:
    """Predicted success averaged over every pair of sampled features.

    Args:
      predictor_params: F params (one seed).
      source_samples: (Ms, S, D) sampled features of S source tasks.
      target_samples: (Mt, T, D) sampled features of T target tasks.
      source_success: (S,) own-task success of the sources, for an F trained with them.
    Returns:
      (S, T) mean over Ms x Mt of sigmoid(F(z_src, z_trg)).
    """
    model = TransferPredictor(hidden)
    if source_success is not None:
        rates = jnp.broadcast_to(
            jnp.asarray(source_success, jnp.float32)[None, :, None],
            (*source_samples.shape[:2], 1),
        )
        source_samples = jnp.concatenate([source_samples, rates], axis=-1)

    def pair(src, trg):  # (S, D), (T, D) -> (S, T)
        return jax.nn.sigmoid(model.apply(predictor_params, src[:, None], trg[None, :]))

    per_target_sample = jax.vmap(lambda trg: jax.vmap(lambda src: pair(src, trg))(source_samples))
    return jnp.mean(per_target_sample(target_samples), axis=(0, 1))
