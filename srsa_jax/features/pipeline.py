"""Training all feature encoders on a task set, and encoding a task with frozen encoders."""

import dataclasses
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from ml_collections import ConfigDict

from srsa_jax.errors import SrsaError
from srsa_jax.features import actions, behavior, data, dynamics, pointnet, signature
from srsa_jax.features.record import TaskFeatures


def default_config() -> ConfigDict:
    return ConfigDict(
        dict(
            seed=0,
            geometry=pointnet.default_config(),
            dynamics=dynamics.default_config(),
            action=actions.default_config(),
            behavior=behavior.default_config(),
            signature=signature.default_config(),
            encode=dict(
                cloud_samplings=8,  # geometry feature = mean latent over this many samplings
                segment_stride=1,  # dynamics/action feature = mean over every stride-th segment
                srsa_samples=8,  # per-sample features kept for F (predictions average over them)
            ),
        )
    )


@dataclasses.dataclass(frozen=True, eq=False)
class FeatureEncoders:
    """Trained parameters of every feature network, with the data statistics they were fit on."""

    config: ConfigDict
    geometry: Any  # PointNetAutoencoder params
    dynamics: Any  # DynamicsModel params
    action: Any  # ActionAutoencoder params
    behavior: Any  # StateActionVAE params
    state_norm: data.Normalizer
    action_norm: data.Normalizer

    def encoder_params(self) -> dict:
        """The three encoders F fine-tunes: {"geometry", "dynamics", "action"}."""
        return {
            "geometry": self.geometry["params"]["encoder"],
            "dynamics": self.dynamics["params"]["encoder"],
            "action": self.action["params"]["encoder"],
        }


@dataclasses.dataclass(frozen=True)
class TaskData:
    """What encoding needs for K tasks: normalised cloud pools and normalised trajectories."""

    task_ids: tuple[str, ...]
    pools: jax.Array  # (K, 3, P, 3)
    states: jax.Array  # (K, N, T, ds) normalised
    actions: jax.Array  # (K, N, T, da) normalised
    fingertip_pos: jax.Array  # (K, N, T, 3) metres, for signatures


def build_task_data(
    task_ids: Sequence[str],
    pools: np.ndarray,
    trajectories: dict[str, dict[str, np.ndarray]],
    config: ConfigDict,
    state_norm: data.Normalizer | None = None,
    action_norm: data.Normalizer | None = None,
) -> tuple[TaskData, data.Normalizer, data.Normalizer]:
    """Stacks and normalises; fits the normalisers when none are given (training)."""
    raw = data.stack_trajectories(trajectories, task_ids, config.dynamics.include_joint_pos)
    if state_norm is None:
        state_norm = data.fit_normalizer(np.asarray(raw.states))
        action_norm = data.fit_normalizer(np.asarray(raw.actions))
    steps = raw.states.shape[2]
    positions = np.stack(
        [trajectories[t]["fingertip_pos"][: raw.states.shape[1], :steps] for t in task_ids]
    )
    task_data = TaskData(
        task_ids=tuple(task_ids),
        pools=jnp.asarray(pools, jnp.float32),
        states=state_norm(raw.states),
        actions=action_norm(raw.actions),
        fingertip_pos=jnp.asarray(positions),
    )
    return task_data, state_norm, action_norm


def train_feature_encoders(
    task_data: TaskData,
    state_norm: data.Normalizer,
    action_norm: data.Normalizer,
    config: ConfigDict,
) -> tuple[FeatureEncoders, dict[str, np.ndarray]]:
    """Trains geometry, dynamics, action and behavior networks; returns them and their losses."""
    if config.dynamics.horizon != config.action.horizon:
        raise SrsaError("dynamics.horizon and action.horizon must be equal (segments are shared)")
    root = jax.random.PRNGKey(config.seed)
    geometry_key, dynamics_key, action_key, behavior_key = jax.random.split(root, 4)
    trajectories = data.TrajectoryBatch(task_data.states, task_data.actions)
    pools = task_data.pools.reshape(-1, *task_data.pools.shape[2:])
    geometry_params, geometry_losses = pointnet.train_geometry(geometry_key, pools, config.geometry)
    dynamics_params, dynamics_losses = dynamics.train_dynamics(
        dynamics_key, trajectories, config.dynamics
    )
    action_params, action_losses = actions.train_actions(action_key, trajectories, config.action)
    behavior_params, behavior_losses = behavior.train_behavior(
        behavior_key, trajectories, config.behavior
    )
    encoders = FeatureEncoders(
        config=config,
        geometry=geometry_params,
        dynamics=dynamics_params,
        action=action_params,
        behavior=behavior_params,
        state_norm=state_norm,
        action_norm=action_norm,
    )
    losses = {
        "geometry_chamfer": geometry_losses,
        "dynamics_mse": dynamics_losses,
        "action_mse": action_losses,
        "behavior_elbo": behavior_losses,
    }
    return encoders, losses


# ----------------------------------------------------------------------------- sampled features


def sample_features(
    encoder_params: dict,
    key: jax.Array,
    pools: jax.Array,
    states: jax.Array,
    actions_: jax.Array,
    config: ConfigDict,
    num_points: int,
    segments_per_sample: int,
) -> jax.Array:
    """One sampled 160-D feature per task from fresh cloud subsets and random segments.

    Args:
      encoder_params: {"geometry", "dynamics", "action"} encoder params (see FeatureEncoders).
      pools: (K, 3, P, 3) normalised clouds; states, actions_: (K, N, T, .) normalised.
    Returns:
      (K, 96 + 32 + 32): three geometry latents, mean context and mean action embeddings over
      `segments_per_sample` segments.
    """
    cloud_key, traj_key, start_key = jax.random.split(key, 3)
    clouds = data.sample_from_pool(cloud_key, pools, num_points)
    clouds = clouds - clouds.mean(axis=-2, keepdims=True)
    geometry_encoder = pointnet.encoder_module(config.geometry)
    latents = geometry_encoder.apply({"params": encoder_params["geometry"]}, clouds)
    geometry = latents.reshape(latents.shape[0], -1)

    num_tasks, num_traj, steps = states.shape[:3]
    horizon = config.dynamics.horizon
    shape = (num_tasks, segments_per_sample)
    traj = jax.random.randint(traj_key, shape, 0, num_traj)
    start = jax.random.randint(start_key, shape, 0, steps - horizon - 1)
    segments = jax.vmap(lambda s, a, n, t: data.gather_segments(s, a, n, t, horizon))(
        states, actions_, traj, start
    )
    context_encoder = dynamics.encoder_module(config.dynamics)
    action_encoder = actions.encoder_module(config.action)
    dyn = context_encoder.apply({"params": encoder_params["dynamics"]}, segments.context)
    act = action_encoder.apply({"params": encoder_params["action"]}, segments.context)
    return jnp.concatenate([geometry, dyn.mean(axis=1), act.mean(axis=1)], axis=-1)


def encode_tasks(
    encoders: FeatureEncoders,
    task_data: TaskData,
    finetuned_encoder_params: dict | None = None,
    predictor_config: ConfigDict | None = None,
) -> list[TaskFeatures]:
    """TaskFeatures for every task in `task_data` with the (frozen) encoders.

    When fine-tuned encoder params (from the transfer predictor) are given, each record also gets
    `encode.srsa_samples` sampled features under them, drawn as during F's training.
    """
    config = encoders.config
    root = jax.random.PRNGKey(config.seed + 1)
    cloud_key, pair_key, srsa_key = jax.random.split(root, 3)
    num_tasks = len(task_data.task_ids)

    geometry_encoder = pointnet.encoder_module(config.geometry)
    geometry_params = {"params": encoders.encoder_params()["geometry"]}
    samplings = config.encode.cloud_samplings

    @jax.jit
    def geometry_features(key):
        keys = jax.random.split(key, samplings)

        def one(k):
            clouds = data.sample_from_pool(k, task_data.pools, config.geometry.num_points)
            clouds = clouds - clouds.mean(axis=-2, keepdims=True)
            return geometry_encoder.apply(geometry_params, clouds).reshape(num_tasks, -1)

        return jax.lax.map(one, keys).mean(axis=0)

    geometry = np.asarray(geometry_features(cloud_key))

    horizon = config.dynamics.horizon
    num_traj, steps = task_data.states.shape[1:3]
    traj, start = data.all_segment_starts(num_traj, steps, horizon, config.encode.segment_stride)
    context_encoder = dynamics.encoder_module(config.dynamics)
    action_encoder = actions.encoder_module(config.action)
    behavior_model = behavior.make_model(
        config.behavior, task_data.states.shape[-1] + task_data.actions.shape[-1]
    )

    @jax.jit
    def trajectory_features(task_keys):
        def one(inputs):  # one task: mean embeddings over all segments, sampled pair embeddings
            states, actions_, key = inputs
            segments = data.gather_segments(states, actions_, traj, start, horizon)
            dyn = context_encoder.apply(
                {"params": encoders.dynamics["params"]["encoder"]}, segments.context
            )
            act = action_encoder.apply(
                {"params": encoders.action["params"]["encoder"]}, segments.context
            )
            pairs = behavior.sample_pairs(
                key, states[None], actions_[None], config.behavior.pairs_per_task
            )
            embedded = behavior_model.apply(
                encoders.behavior, pairs, method=behavior.StateActionVAE.embed
            )
            return dyn.mean(axis=0), act.mean(axis=0), embedded

        return jax.lax.map(one, (task_data.states, task_data.actions, task_keys))

    dyn, act, embeddings = (
        np.asarray(x) for x in trajectory_features(jax.random.split(pair_key, num_tasks))
    )
    signatures = np.asarray(
        signature.trajectory_signatures(task_data.fingertip_pos, config.signature)
    )

    srsa = None
    if finetuned_encoder_params is not None:
        if predictor_config is None:
            raise ValueError("predictor_config is needed with finetuned_encoder_params")
        srsa = np.asarray(
            sample_feature_sets(
                finetuned_encoder_params,
                srsa_key,
                task_data,
                config,
                predictor_config,
                config.encode.srsa_samples,
            )
        )  # (M, K, 160)

    return [
        TaskFeatures(
            task_id=task_id,
            geometry=geometry[k].astype(np.float32),
            dynamics=dyn[k].astype(np.float32),
            action=act[k].astype(np.float32),
            behavior=embeddings[k].astype(np.float32),
            signatures=signatures[k].astype(np.float32),
            srsa_samples=None if srsa is None else srsa[:, k].astype(np.float32),
        )
        for k, task_id in enumerate(task_data.task_ids)
    ]


def sample_feature_sets(
    encoder_params: dict,
    key: jax.Array,
    task_data: TaskData,
    config: ConfigDict,
    predictor_config: ConfigDict,
    num_samples: int,
) -> jax.Array:
    """(num_samples, K, 160) sampled features, drawn as during the predictor's training."""

    @jax.jit
    def draw(key):
        return jax.lax.map(
            lambda k: sample_features(
                encoder_params,
                k,
                task_data.pools,
                task_data.states,
                task_data.actions,
                config,
                predictor_config.num_points,
                predictor_config.segments_per_sample,
            ),
            jax.random.split(key, num_samples),
        )

    return draw(key)
