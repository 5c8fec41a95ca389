"""The transfer predictor F: its loss by hand, fitting a synthetic low-rank success matrix from
sampled features and ranking held-out targets' sources better than chance, and fine-tuning."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import spearmanr

import srsa_jax  # noqa: F401
from srsa_jax.errors import SrsaError
from srsa_jax.features import data, predictor
from srsa_jax.features.mlp import MLP


def test_loss_is_weighted_binary_cross_entropy():
    logits = jnp.array([0.0, 2.0, -1.0])
    success = jnp.array([0.5, 1.0, 0.25])
    weight = jnp.array([1.0, 1.0, 0.0])
    expected = (np.log(2.0) + np.log1p(np.exp(-2.0))) / 2.0  # p = sigmoid(logit)
    got = float(predictor.transfer_loss(logits, success, weight))
    assert got == pytest.approx(expected, rel=1e-5)
    # minimised at the measured rate, not at 0/1
    grid = jnp.linspace(-4, 4, 801)
    losses = jax.vmap(lambda z: predictor.transfer_loss(z[None], jnp.array([0.25]), jnp.ones(1)))(
        grid
    )
    assert float(jax.nn.sigmoid(grid[jnp.argmin(losses)])) == pytest.approx(0.25, abs=0.01)


def low_rank_problem(num_tasks=40, rank=3, seed=0):
    rng = np.random.default_rng(seed)
    factors = rng.normal(size=(num_tasks, rank))
    skill, need = factors @ rng.normal(size=(rank, rank)), factors @ rng.normal(size=(rank, rank))
    success = 1.0 / (1.0 + np.exp(-(skill @ need.T) * 1.5))  # (S, T), rank-3 logits
    ids = tuple(f"t{i:02d}" for i in range(num_tasks))
    matrix = data.TransferMatrix(success.astype(np.float32), np.full_like(success, 100.0), ids, ids)
    mixing = rng.normal(size=(rank, 16)) / np.sqrt(rank)
    return matrix, jnp.asarray(factors @ mixing, jnp.float32), ids


def noisy_feature_fn(clean, noise=0.1):
    """A stand-in for sampled task features: an 'encoder' (a linear map) of noisy observations."""

    def feature_fn(params, key):
        observed = clean + noise * jax.random.normal(key, clean.shape)
        return MLP((16,)).apply(params, observed)

    return feature_fn


def test_fits_low_rank_matrix_and_ranks_held_out_pairs():
    matrix, clean, ids = low_rank_problem()
    split = data.split_tasks(ids, 0.2, seed=0)
    pairs = predictor.make_pairs(matrix, ids, split.train, sources=split.train)
    feature_fn = noisy_feature_fn(clean)
    encoder_params = MLP((16,)).init(jax.random.PRNGKey(1), clean)
    config = predictor.default_config()
    config.update(epochs=150, batch_size=256, steps_per_log=200, num_seeds=2)
    result = predictor.train_predictor(pairs, feature_fn, encoder_params, config)
    assert result.losses.shape[1] == 2 and result.losses[-1].max() < 0.8 * result.losses[0].min()

    index = {t: i for i, t in enumerate(ids)}
    sources = [index[t] for t in split.train]
    targets = [index[t] for t in split.test]
    for seed in range(2):
        params = predictor.seed_params(result.params, seed)
        samples = jnp.stack(
            [feature_fn(params["encoders"], k) for k in jax.random.split(jax.random.PRNGKey(9), 8)]
        )
        predicted = np.asarray(
            predictor.predict_success(params["predictor"], samples[:, sources], samples[:, targets])
        )  # (S, T)
        measured = matrix.success[np.ix_(sources, targets)]
        rho = spearmanr(predicted.ravel(), measured.ravel()).statistic
        assert rho > 0.6, rho
        # retrieval on held-out targets: F's choice beats the average source clearly
        chosen = measured[np.argmax(predicted, axis=0), np.arange(len(targets))]
        assert chosen.mean() > measured.mean() + 0.5 * (measured.max(0).mean() - measured.mean())


def test_frozen_encoders_stay_put_and_finetuned_ones_move():
    matrix, clean, ids = low_rank_problem(num_tasks=12)
    pairs = predictor.make_pairs(matrix, ids, ids)
    feature_fn = noisy_feature_fn(clean)
    encoder_params = MLP((16,)).init(jax.random.PRNGKey(1), clean)
    config = predictor.default_config()
    config.update(epochs=5, steps_per_log=5)
    for finetune in (False, True):
        config.finetune_encoders = finetune
        result = predictor.train_predictor(pairs, feature_fn, encoder_params, config)
        change = jax.tree.map(lambda a, b: a[0] - b, result.params["encoders"], encoder_params)
        moved = sum(float(jnp.sum(x**2)) for x in jax.tree.leaves(change))
        assert (moved > 1e-8) == finetune


def test_unmeasured_pairs_are_left_out():
    matrix, _, ids = low_rank_problem(num_tasks=4)
    counts = matrix.counts.copy()
    counts[0, :] = 0
    matrix = data.TransferMatrix(matrix.success, counts, ids, ids)
    pairs = predictor.make_pairs(matrix, ids, ids)
    assert pairs.weight.sum() == 12
    with pytest.raises(SrsaError, match="no features"):
        predictor.make_pairs(matrix, ids[:2], ids)


def test_transfer_matrix_loading(tmp_path):
    path = tmp_path / "matrix.npz"
    success = np.array([[0.9, np.nan], [0.1, 0.5]], np.float32)
    np.savez(
        path,
        success=success,
        counts=np.full((2, 2), 10.0),
        source_ids=np.array(["a", "b"]),
        target_ids=np.array(["a", "c"]),
    )
    matrix = data.load_transfer_matrix(path)
    assert matrix.source_ids == ("a", "b") and matrix.target_ids == ("a", "c")
    assert matrix.counts[0, 1] == 0 and matrix.entry("b", "c") == pytest.approx(0.5)
    with pytest.raises(SrsaError, match="no transfer matrix"):
        data.load_transfer_matrix(tmp_path / "missing.npz")


def test_members_side_by_side_match_solo_fits():
    """Fs of different training sets and seeds trained at once give each member's solo F (to
    float tolerance): no gradient or sample crosses between members."""
    matrix, clean, ids = low_rank_problem(num_tasks=12)
    feature_fn = noisy_feature_fn(clean)
    encoder_params = MLP((16,)).init(jax.random.PRNGKey(1), clean)
    config = predictor.default_config()
    config.update(epochs=4, batch_size=32, steps_per_log=4)
    sets = [ids[:8], ids[4:], ids[:8]]  # 64 pairs each: 2 steps an epoch
    pair_sets = [predictor.make_pairs(matrix, ids, s, sources=s) for s in sets]
    seeds = [3, 3, 7]
    together = predictor.train_predictors(pair_sets, seeds, feature_fn, encoder_params, config)
    for member, (pairs, seed) in enumerate(zip(pair_sets, seeds, strict=True)):
        config.seed = seed
        alone = predictor.train_predictor(pairs, feature_fn, encoder_params, config)
        for a, b in zip(
            jax.tree.leaves(predictor.seed_params(together.params, member)),
            jax.tree.leaves(predictor.seed_params(alone.params, 0)),
            strict=True,
        ):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)
    first = predictor.seed_params(together.params, 0)["predictor"]
    other = predictor.seed_params(together.params, 1)["predictor"]
    assert not np.allclose(jax.tree.leaves(first)[0], jax.tree.leaves(other)[0])
    with pytest.raises(SrsaError, match="steps an epoch"):
        small = predictor.make_pairs(matrix, ids, ids[:4], sources=ids[:4])  # 16 pairs: 1 step
        predictor.train_predictors(
            [pair_sets[0], small], [0, 1], feature_fn, encoder_params, config
        )
