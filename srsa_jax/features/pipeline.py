"""Training all feature encoders on a task set, and encoding a task with frozen encoders."""

import dataclasses
import zlib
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


def load_task_data(
    task_ids: Sequence[str],
    dataset_dir,
    config: ConfigDict,
    state_norm: data.Normalizer | None = None,
    action_norm: data.Normalizer | None = None,
    automate_dir=None,
) -> tuple[TaskData, data.Normalizer, data.Normalizer]:
    """TaskData from the catalogue's meshes (point clouds) and `<dataset_dir>/<id>.npz` paths."""
    from srsa_jax.tasks import get_task

    trajectories = data.load_trajectories(dataset_dir, task_ids)
    pools = np.stack(
        [
            data.task_cloud_pool(
                get_task(t, automate_dir), config.geometry.pool_points, config.geometry.cloud_scale
            )
            for t in task_ids
        ]
    )
    return build_task_data(task_ids, pools, trajectories, config, state_norm, action_norm)


def describe_task_data(task_data: TaskData, dataset_dir) -> dict:
    """What the encoders were trained on, for the JSON description."""
    num_tasks, num_traj, steps, state_dim = task_data.states.shape
    return {
        "task_ids": list(task_data.task_ids),
        "dataset_dir": str(dataset_dir) if dataset_dir is not None else None,
        "trajectories_per_task": num_traj,
        "steps_per_trajectory": steps,
        "state": "fingertip position minus its first value (3), quaternion wxyz with x >= 0 (4)"
        + (", joint positions (7)" if state_dim > 7 else ""),
        "state_dim": state_dim,
        "action_dim": int(task_data.actions.shape[-1]),
        "clouds": "plug, socket, assembled: centred on the centroid, divided by cloud_scale",
        "cloud_pool_points": int(task_data.pools.shape[2]),
    }


def train_feature_encoders(
    task_data: TaskData,
    state_norm: data.Normalizer,
    action_norm: data.Normalizer,
    config: ConfigDict,
    progress=None,
) -> tuple[FeatureEncoders, dict[str, np.ndarray]]:
    """Trains geometry, dynamics, action and behavior networks; returns them and their losses.

    `progress(name, chunk, num_chunks, loss)`, when given, is called after every logged chunk.
    """
    if config.dynamics.horizon != config.action.horizon:
        raise SrsaError("dynamics.horizon and action.horizon must be equal (segments are shared)")
    root = jax.random.PRNGKey(config.seed)
    geometry_key, dynamics_key, action_key, behavior_key = jax.random.split(root, 4)
    trajectories = data.TrajectoryBatch(task_data.states, task_data.actions)
    pools = task_data.pools.reshape(-1, *task_data.pools.shape[2:])

    def reporter(name):
        if progress is None:
            return None
        return lambda chunk, num_chunks, loss: progress(name, chunk, num_chunks, loss)

    geometry_params, geometry_losses = pointnet.train_geometry(
        geometry_key, pools, config.geometry, reporter("geometry_chamfer")
    )
    dynamics_params, dynamics_losses = dynamics.train_dynamics(
        dynamics_key, trajectories, config.dynamics, reporter("dynamics_mse")
    )
    action_params, action_losses = actions.train_actions(
        action_key, trajectories, config.action, reporter("action_mse")
    )
    behavior_params, behavior_losses = behavior.train_behavior(
        behavior_key, trajectories, config.behavior, reporter("behavior_elbo")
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


def task_key(task_id: str, seed: int) -> jax.Array:
    """A key of the task alone, so a task's features do not depend on the tasks encoded with it."""
    return jax.random.fold_in(jax.random.PRNGKey(seed), zlib.crc32(task_id.encode()) & 0x7FFFFFFF)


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
    keys = jnp.stack([task_key(t, config.seed + 1) for t in task_data.task_ids])
    horizon = config.dynamics.horizon
    num_traj, steps = task_data.states.shape[1:3]
    traj, start = data.all_segment_starts(num_traj, steps, horizon, config.encode.segment_stride)
    geometry_encoder = pointnet.encoder_module(config.geometry)
    context_encoder = dynamics.encoder_module(config.dynamics)
    action_encoder = actions.encoder_module(config.action)
    behavior_model = behavior.make_model(
        config.behavior, task_data.states.shape[-1] + task_data.actions.shape[-1]
    )
    params = encoders.encoder_params()

    @jax.jit
    def encode(pools, states, actions_, keys):
        def one(inputs):
            pool, states, actions_, key = inputs  # one task
            cloud_key, pair_key = jax.random.split(key)

            def sampled_geometry(k):
                clouds = data.sample_from_pool(k, pool, config.geometry.num_points)
                clouds = clouds - clouds.mean(axis=-2, keepdims=True)
                return geometry_encoder.apply({"params": params["geometry"]}, clouds).reshape(-1)

            samplings = jax.random.split(cloud_key, config.encode.cloud_samplings)
            geometry = jax.lax.map(sampled_geometry, samplings).mean(axis=0)
            segments = data.gather_segments(states, actions_, traj, start, horizon)
            dyn = context_encoder.apply({"params": params["dynamics"]}, segments.context)
            act = action_encoder.apply({"params": params["action"]}, segments.context)
            pairs = behavior.sample_pairs(
                pair_key, states[None], actions_[None], config.behavior.pairs_per_task
            )
            embedded = behavior_model.apply(
                encoders.behavior, pairs, method=behavior.StateActionVAE.embed
            )
            return geometry, dyn.mean(axis=0), act.mean(axis=0), embedded

        return jax.lax.map(one, (pools, states, actions_, keys))

    geometry, dyn, act, embeddings = (
        np.asarray(x, np.float32)
        for x in encode(task_data.pools, task_data.states, task_data.actions, keys)
    )
    signatures = np.asarray(
        signature.trajectory_signatures(task_data.fingertip_pos, config.signature), np.float32
    )
    srsa = None
    if finetuned_encoder_params is not None:
        if predictor_config is None:
            raise ValueError("predictor_config is needed with finetuned_encoder_params")
        srsa = srsa_feature_samples(finetuned_encoder_params, task_data, config, predictor_config)
    return [
        TaskFeatures(
            task_id=task_id,
            geometry=geometry[k],
            dynamics=dyn[k],
            action=act[k],
            behavior=embeddings[k],
            signatures=signatures[k],
            srsa_samples=None if srsa is None else srsa[k],
        )
        for k, task_id in enumerate(task_data.task_ids)
    ]


def srsa_feature_samples(
    encoder_params: dict,
    task_data: TaskData,
    config: ConfigDict,
    predictor_config: ConfigDict,
) -> np.ndarray:
    """(K, encode.srsa_samples, 160) sampled features of each task under `encoder_params`, drawn
    as during the predictor's training, with each task's own key."""
    keys = jnp.stack([task_key(t, config.seed + 2) for t in task_data.task_ids])

    @jax.jit
    def draw(pools, states, actions_, keys):
        def one(inputs):
            pool, states, actions_, key = inputs

            def sample(k):
                return sample_features(
                    encoder_params,
                    k,
                    pool[None],
                    states[None],
                    actions_[None],
                    config,
                    predictor_config.num_points,
                    predictor_config.segments_per_sample,
                )[0]

            return jax.lax.map(sample, jax.random.split(key, config.encode.srsa_samples))

        return jax.lax.map(one, (pools, states, actions_, keys))

    samples = draw(task_data.pools, task_data.states, task_data.actions, keys)
    return np.asarray(samples, np.float32)


def training_feature_fn(task_data: TaskData, config: ConfigDict, predictor_config: ConfigDict):
    """(encoder params, key) -> (K, 160): one fresh sampled feature per task, for F's training."""

    def feature_fn(encoder_params, key):
        return sample_features(
            encoder_params,
            key,
            task_data.pools,
            task_data.states,
            task_data.actions,
            config,
            predictor_config.num_points,
            predictor_config.segments_per_sample,
        )

    return feature_fn


def _split_pairs(matrix, task_data: TaskData, split):
    """The measured pairs F trains on for a split: non-test sources x train targets."""
    from srsa_jax.features import predictor

    test = set(split.test)
    sources = [s for s in matrix.source_ids if s not in test]
    targets = [t for t in split.train if t in matrix.target_ids]
    return predictor.make_pairs(matrix, task_data.task_ids, targets, sources=sources)


def _rates(task_data: TaskData, source_success: dict | None):
    if source_success is None:
        return None
    return np.asarray([source_success.get(t, 0.0) for t in task_data.task_ids], np.float32)


def train_transfer_predictor(
    encoders: FeatureEncoders,
    task_data: TaskData,
    matrix,
    split,
    predictor_config: ConfigDict,
    on_chunk=None,
    source_success: dict | None = None,
):
    """F trained on the measured pairs among the split's train tasks (sources that are test tasks
    are left out, as are test targets), fine-tuning the encoders on `task_data`'s tasks, for
    `predictor_config.num_seeds` seeds; `source_success` ({task id: own-task success}) makes it
    the SRSA + source success F."""
    from srsa_jax.features import predictor

    return predictor.train_predictor(
        _split_pairs(matrix, task_data, split),
        training_feature_fn(task_data, encoders.config, predictor_config),
        encoders.encoder_params(),
        predictor_config,
        on_chunk,
        _rates(task_data, source_success),
    )


def train_transfer_predictors(
    encoders: FeatureEncoders,
    task_data: TaskData,
    matrix,
    splits,
    seeds,
    predictor_config: ConfigDict,
    on_chunk=None,
    source_success: dict | None = None,
    members_at_once: int = 9,
    print_fn=print,
) -> list[dict]:
    """One F per (split, seed), as train_transfer_predictor; the members whose pairs take the
    same steps an epoch train side by side (predictor.train_predictors), up to
    `members_at_once` a program (memory: the encoders run on every task's clouds for each). A
    program the device has no memory for trains again as two of half its members (the Fs do
    not depend on their neighbours). Returns each member's params ({"predictor",
    "encoders"}), in the order given."""
    from srsa_jax.features import predictor

    pair_sets = [_split_pairs(matrix, task_data, split) for split in splits]
    feature_fn = training_feature_fn(task_data, encoders.config, predictor_config)
    rates = _rates(task_data, source_success)
    groups: dict = {}  # steps an epoch -> member indices
    for member, pairs in enumerate(pair_sets):
        steps = predictor.steps_per_epoch(pairs, predictor_config.batch_size)
        groups.setdefault(steps, []).append(member)
    params: list = [None] * len(pair_sets)
    size = max(1, members_at_once)
    chunks = [m[i : i + size] for m in groups.values() for i in range(0, len(m), size)]
    while chunks:
        members = chunks.pop(0)
        try:
            result = predictor.train_predictors(
                [pair_sets[m] for m in members],
                [int(seeds[m]) for m in members],
                feature_fn,
                encoders.encoder_params(),
                predictor_config,
                on_chunk,
                rates,
            )
        except jax.errors.JaxRuntimeError as error:
            if "RESOURCE_EXHAUSTED" not in str(error):
                raise
            if len(members) == 1:
                raise SrsaError(
                    "F training: one F does not fit the device's memory; lower "
                    "predictor.batch_size or predictor.num_points"
                ) from None
            half = (len(members) + 1) // 2
            print_fn(
                f"F x {len(members)} does not fit the device's memory: "
                f"{half} and {len(members) - half} a program instead"
            )
            chunks[:0] = [members[:half], members[half:]]
            continue
        for index, member in enumerate(members):
            params[member] = predictor.seed_params(result.params, index)
    return params
