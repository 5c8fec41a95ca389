"""Expert-action features: an encoder of 10-step (s, a) segments and a decoder that reconstructs
the segment's 10 actions (seed A.4.1). Segments arrive normalised; the loss is the mean squared
error over the normalised actions."""

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
from ml_collections import ConfigDict

from srsa_jax.features import data
from srsa_jax.features.dynamics import ContextEncoder, train_segment_model
from srsa_jax.features.mlp import MLP


def default_config() -> ConfigDict:
    return ConfigDict(
        dict(
            horizon=10,
            latent_dim=32,
            encoder_features=(256, 128, 64),
            decoder_features=(200, 200, 200, 200),
            epochs=200,
            batch_size=128,
            learning_rate=1e-3,
            steps_per_log=500,
        )
    )


class ActionAutoencoder(nn.Module):
    action_sequence_dim: int  # horizon * action_dim
    latent_dim: int = 32
    encoder_features: Sequence[int] = (256, 128, 64)
    decoder_features: Sequence[int] = (200, 200, 200, 200)

    def setup(self):
        self.encoder = ContextEncoder(self.latent_dim, self.encoder_features)
        self.decoder = MLP((*self.decoder_features, self.action_sequence_dim))

    def encode(self, context: jax.Array) -> jax.Array:
        return self.encoder(context)

    def __call__(self, segments: data.Segments) -> jax.Array:
        """Reconstructed normalised actions (B, h * da)."""
        return self.decoder(self.encoder(segments.context))


def make_model(config: ConfigDict, action_dim: int) -> ActionAutoencoder:
    return ActionAutoencoder(
        action_sequence_dim=config.horizon * action_dim,
        latent_dim=config.latent_dim,
        encoder_features=tuple(config.encoder_features),
        decoder_features=tuple(config.decoder_features),
    )


def encoder_module(config: ConfigDict) -> ContextEncoder:
    """The action encoder alone; its params are `params["params"]["encoder"]`."""
    return ContextEncoder(config.latent_dim, tuple(config.encoder_features))


def reconstruction_loss(model: ActionAutoencoder, params, segments: data.Segments) -> jax.Array:
    """Mean squared error between the context's actions (B, h * da) and their reconstruction."""
    return jnp.mean((model.apply(params, segments) - segments.context_actions) ** 2)


def train_actions(
    key: jax.Array, trajectories: data.TrajectoryBatch, config: ConfigDict, on_chunk=None
):
    """Trains encoder and decoder over all tasks' normalised trajectories; (params, losses)."""
    model = make_model(config, trajectories.actions.shape[-1])
    return train_segment_model(key, model, reconstruction_loss, trajectories, config, on_chunk)
