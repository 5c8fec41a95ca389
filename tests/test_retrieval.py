"""Every retrieval method returns a valid ranking, picks the obvious source on hand-built records,
fails clearly on an empty library or an unknown method; oracle and evaluation on a small matrix."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import srsa_jax  # noqa: F401
from srsa_jax import retrieval
from srsa_jax.errors import SrsaError
from srsa_jax.features.data import TaskSplit, TransferMatrix
from srsa_jax.features.predictor import TransferPredictor
from srsa_jax.features.record import TaskFeatures


def record(task_id, rng, base=None, noise=0.0):
    """A record; with `base`, a noisy copy of it (a near neighbour in every feature)."""
    if base is None:
        return TaskFeatures(
            task_id=task_id,
            geometry=rng.normal(size=96).astype(np.float32),
            dynamics=rng.normal(size=32).astype(np.float32),
            action=rng.normal(size=32).astype(np.float32),
            behavior=rng.normal(size=(40, 16)).astype(np.float32),
            signatures=rng.normal(size=(10, 39)).astype(np.float32),
            srsa_samples=rng.normal(size=(4, 160)).astype(np.float32),
        )

    def jitter(x):
        return (x + noise * rng.normal(size=x.shape)).astype(np.float32)

    return TaskFeatures(
        task_id,
        jitter(base.geometry),
        jitter(base.dynamics),
        jitter(base.action),
        jitter(base.behavior),
        jitter(base.signatures),
        jitter(base.srsa_samples),
    )


@pytest.fixture(scope="module")
def library():
    rng = np.random.default_rng(0)
    sources = [record(f"s{i}", rng) for i in range(6)]
    target = record("target", rng, base=sources[3], noise=0.05)
    return sources, target


def srsa_predictor_preferring(source_feature_index: int):
    """A hand-set F whose logit is relu(source feature `source_feature_index`)."""
    params = TransferPredictor(1).init(jax.random.PRNGKey(0), jnp.zeros(160), jnp.zeros(160))
    kernel0 = np.zeros((320, 1), np.float32)
    kernel0[source_feature_index, 0] = 1.0
    params = jax.tree.map(np.zeros_like, params)
    params["params"]["mlp"]["dense_0"]["kernel"] = kernel0
    params["params"]["mlp"]["dense_1"]["kernel"] = np.ones((1, 1), np.float32)
    return retrieval.TrainedPredictor(params, hidden=1)


@pytest.mark.parametrize("method", [m for m in retrieval.METHODS if m != "srsa"])
def test_nearest_methods_find_the_near_copy(method, library):
    sources, target = library
    ranking = retrieval.retrieve(method, sources, target)
    assert sorted(i for i, _ in ranking) == sorted(s.task_id for s in sources)
    scores = [score for _, score in ranking]
    assert scores == sorted(scores, reverse=True)
    assert ranking[0][0] == "s3"
    if method in ("behavior", "signature"):
        assert ranking[0][1] == pytest.approx(1.0)  # every target item voted for s3
        assert sum(scores) == pytest.approx(1.0)


def test_srsa_ranks_by_predicted_success(library):
    sources, target = library
    # make source s5 the one with the largest first feature in every sample
    boosted = [
        s
        if s.task_id != "s5"
        else s.with_srsa_samples(np.concatenate([np.full((4, 1), 10.0), s.srsa_samples[:, 1:]], 1))
        for s in sources
    ]
    ranking = retrieval.retrieve("srsa", boosted, target, predictor=srsa_predictor_preferring(0))
    assert ranking[0][0] == "s5"
    assert all(0.0 <= score <= 1.0 for _, score in ranking)
    # the score is the mean over sampled features of sigmoid(F)
    expected = {
        s.task_id: float(np.mean(1 / (1 + np.exp(-np.maximum(s.srsa_samples[:, 0], 0)))))
        for s in boosted
    }
    for task_id, score in ranking:
        assert score == pytest.approx(expected[task_id], rel=1e-5)


def test_errors_are_clear(library):
    sources, target = library
    with pytest.raises(SrsaError, match="skill library at /lib is empty: add skills with srsa"):
        retrieval.retrieve("l2", [], target, library="/lib")
    with pytest.raises(SrsaError, match="unknown retrieval method 'nearest'.*srsa, geometry"):
        retrieval.retrieve("nearest", sources, target)
    with pytest.raises(SrsaError, match="needs a trained predictor"):
        retrieval.retrieve("srsa", sources, target)
    bare = TaskFeatures(
        "bare", target.geometry, target.dynamics, target.action, target.behavior, target.signatures
    )
    with pytest.raises(SrsaError, match="fine-tuned encoders"):
        retrieval.retrieve("srsa", sources, bare, predictor=srsa_predictor_preferring(0))


def test_distance_scores_by_hand():
    rng = np.random.default_rng(1)
    base = record("x", rng)
    far = TaskFeatures(
        "far", base.geometry + 2.0, base.dynamics, base.action, base.behavior, base.signatures
    )
    ranking = dict(retrieval.retrieve("l2", [base, far], base))
    assert ranking["x"] == 0.0
    assert ranking["far"] == pytest.approx(-2.0 * np.sqrt(96), rel=1e-6)
    assert dict(retrieval.retrieve("l1", [far], base))["far"] == pytest.approx(-192.0, rel=1e-6)
    assert dict(retrieval.retrieve("cosine", [base], base))["x"] == pytest.approx(1.0)


def test_oracle_and_evaluation():
    ids = ("a", "b", "c", "d")
    success = np.array(
        [[0.9, 0.2, 0.1, 0.3], [0.1, 0.8, 0.7, 0.2], [0.2, 0.1, 0.9, 0.9], [0.3, 0.3, 0.6, 0.8]],
        np.float32,
    )
    matrix = TransferMatrix(success, np.ones_like(success), ids, ids)
    assert retrieval.oracle_choice(matrix, "c") == ("c", pytest.approx(0.9))
    assert retrieval.oracle_choice(matrix, "c", ["a", "b", "d"]) == ("b", pytest.approx(0.7))
    rng = np.random.default_rng(2)
    features = {t: record(t, rng) for t in ids}
    # target d's features copy a's, so l2 retrieves a (success 0.3 on d)
    features["d"] = record("d", rng, base=features["a"], noise=0.01)
    split = TaskSplit(train=("a", "b"), test=("c", "d"))
    result = retrieval.evaluate_retrieval("l2", matrix, split, features)
    assert result.per_target["d"]["retrieved"] == "a"
    assert result.per_target["d"]["success"] == pytest.approx(0.3)
    assert result.per_target["d"]["oracle"] == "a"  # a 0.3 vs b 0.2 on target d
    assert result.per_target["c"]["oracle"] == "b"  # test task c itself is never a candidate
    assert result.mean_oracle == pytest.approx((0.7 + 0.3) / 2)
    assert result.mean_success <= result.mean_oracle
