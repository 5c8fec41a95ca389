"""Dynamics features: a context encoder over 10-step (s, a) segments of disassembly paths and a
forward model that predicts s_{t+1} from (s_t, a_t, z) (seed A.4.1, after context-based meta-RL).

States and actions arrive z-scored (data.Normalizer). The forward model predicts the normalised
change of state, s'_{t+1} = s_t + D(s_t, a_t, z): the same function class as predicting s_{t+1}
directly, but it starts at the identity, which a 4-layer MLP otherwise spends most of training
learning. The loss is the mean squared error to the normalised s_{t+1}.
"""

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from ml_collections import ConfigDict

from srsa_jax.features import data, training
from srsa_jax.features.mlp import MLP


def default_config() -> ConfigDict:
    return ConfigDict(
        dict(
            horizon=10,
            latent_dim=32,
            encoder_features=(256, 128, 64),
            forward_features=(200, 200, 200, 200),
            include_joint_pos=False,  # state = fingertip pose (7); with joints 14
            epochs=200,
            batch_size=128,
            learning_rate=1e-3,
            steps_per_log=500,
        )
    )


class ContextEncoder(nn.Module):
    """Flattened segment (..., h * (ds + da)) -> (..., latent_dim)."""

    latent_dim: int = 32
    features: Sequence[int] = (256, 128, 64)

    @nn.compact
    def __call__(self, context: jax.Array) -> jax.Array:
        return MLP((*self.features, self.latent_dim), name="mlp")(context)


class ForwardModel(nn.Module):
    state_dim: int
    features: Sequence[int] = (200, 200, 200, 200)

    @nn.compact
    def __call__(self, state: jax.Array, action: jax.Array, latent: jax.Array) -> jax.Array:
        inputs = jnp.concatenate([state, action, latent], axis=-1)
        hidden = MLP(tuple(self.features), activate_final=True, name="mlp")(inputs)
        return state + nn.Dense(self.state_dim, name="delta")(hidden)


class DynamicsModel(nn.Module):
    state_dim: int
    latent_dim: int = 32
    encoder_features: Sequence[int] = (256, 128, 64)
    forward_features: Sequence[int] = (200, 200, 200, 200)

    def setup(self):
        self.encoder = ContextEncoder(self.latent_dim, self.encoder_features)
        self.forward_model = ForwardModel(self.state_dim, self.forward_features)

    def encode(self, context: jax.Array) -> jax.Array:
        return self.encoder(context)

    def __call__(self, segments: data.Segments) -> jax.Array:
        """Predicted normalised next state (B, ds)."""
        latent = self.encoder(segments.context)
        return self.forward_model(segments.state, segments.action, latent)


def make_model(config: ConfigDict, state_dim: int) -> DynamicsModel:
    return DynamicsModel(
        state_dim=state_dim,
        latent_dim=config.latent_dim,
        encoder_features=tuple(config.encoder_features),
        forward_features=tuple(config.forward_features),
    )


def encoder_module(config: ConfigDict) -> ContextEncoder:
    """The context encoder alone; its params are `params["params"]["encoder"]`."""
    return ContextEncoder(config.latent_dim, tuple(config.encoder_features))


def forward_loss(model: DynamicsModel, params, segments: data.Segments) -> jax.Array:
    """Mean over the batch of |s'_{t+1} - s_{t+1}|^2 / ds (normalised states)."""
    predicted = model.apply(params, segments)
    return jnp.mean((predicted - segments.next_state) ** 2)


def train_dynamics(
    key: jax.Array, trajectories: data.TrajectoryBatch, config: ConfigDict, on_chunk=None
):
    """Trains encoder and forward model over all tasks' normalised trajectories.

    One epoch = as many segments as there are trajectories (K * N), in minibatches.
    Returns (params, losses).
    """
    model = make_model(config, trajectories.states.shape[-1])
    return train_segment_model(key, model, forward_loss, trajectories, config, on_chunk)


def train_segment_model(
    key: jax.Array, model, segment_loss, trajectories: data.TrajectoryBatch, config, on_chunk=None
):
    """Fits `model` to `segment_loss(model, params, segments)` on segments sampled afresh each step.

    Shared by the dynamics and action models. One epoch = as many segments as there are
    trajectories (K * N). Returns (params, losses).
    """
    states, actions = trajectories.states, trajectories.actions
    num_tasks, num_traj = states.shape[:2]
    init_key, train_key = jax.random.split(key)
    example = data.sample_segments(init_key, states, actions, 2, config.horizon)
    params = model.init(init_key, example)
    optimizer = optax.adam(config.learning_rate)

    def loss_fn(params, batch_key):
        segments = data.sample_segments(
            batch_key, states, actions, config.batch_size, config.horizon
        )
        return segment_loss(model, params, segments)

    steps_per_epoch = max(1, -(-num_tasks * num_traj // config.batch_size))
    return training.fit(loss_fn, params, optimizer, train_key, steps_per_epoch, config, on_chunk)
