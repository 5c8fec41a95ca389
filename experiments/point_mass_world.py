"""The test preset's world: a point mass whose commanded velocity each task rotates by its own
angle (several tasks side by side in one env, like the insertion env), and its FeatureSpace,
features fixed functions of the angle with the real predictor F trained on them."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from srsa_jax import adapt as adaptation
from srsa_jax.errors import SrsaError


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
