"""The Behavior baseline (seed A.4.3, after Du et al. 2023): a VAE over single normalised
state-action pairs (s_t, a_t) of disassembly paths; its posterior mean is the pair's embedding.
Retrieval (srsa_jax.retrieval) matches every target pair to its nearest source pair and votes."""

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
            latent_dim=16,
            encoder_features=(256, 128),
            decoder_features=(128, 256),
            kl_weight=1e-2,
            epochs=200,  # one epoch = K * N pairs
            batch_size=128,
            learning_rate=1e-3,
            pairs_per_task=1000,  # pairs embedded per task for voting
            steps_per_log=500,
        )
    )


class StateActionVAE(nn.Module):
    pair_dim: int
    latent_dim: int = 16
    encoder_features: Sequence[int] = (256, 128)
    decoder_features: Sequence[int] = (128, 256)

    def setup(self):
        self.encoder = MLP((*self.encoder_features, 2 * self.latent_dim))
        self.decoder = MLP((*self.decoder_features, self.pair_dim))

    def posterior(self, pairs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """pairs (..., ds + da) -> mean, log-variance (..., latent_dim)."""
        mean, log_var = jnp.split(self.encoder(pairs), 2, axis=-1)
        return mean, jnp.clip(log_var, -10.0, 10.0)

    def embed(self, pairs: jax.Array) -> jax.Array:
        return self.posterior(pairs)[0]

    def __call__(self, pairs: jax.Array, key: jax.Array):
        mean, log_var = self.posterior(pairs)
        latent = mean + jnp.exp(0.5 * log_var) * jax.random.normal(key, mean.shape)
        return self.decoder(latent), mean, log_var


def make_model(config: ConfigDict, pair_dim: int) -> StateActionVAE:
    return StateActionVAE(
        pair_dim, config.latent_dim, tuple(config.encoder_features), tuple(config.decoder_features)
    )


def elbo_loss(model: StateActionVAE, params, pairs: jax.Array, key: jax.Array, kl_weight: float):
    """Mean over the batch (B, ds + da) of squared reconstruction error plus kl_weight x
    KL(q(z|x) || N(0, I))."""
    reconstruction, mean, log_var = model.apply(params, pairs, key)
    squared_error = jnp.sum((reconstruction - pairs) ** 2, axis=-1)
    kl = 0.5 * jnp.sum(jnp.exp(log_var) + mean**2 - 1.0 - log_var, axis=-1)
    return jnp.mean(squared_error + kl_weight * kl)


def sample_pairs(key: jax.Array, states: jax.Array, actions: jax.Array, batch: int) -> jax.Array:
    """Random (s_t, a_t) pairs (batch, ds + da) from (K, N, T, .) normalised trajectories."""
    flat_states = states.reshape(-1, states.shape[-1])
    flat_actions = actions.reshape(-1, actions.shape[-1])
    index = jax.random.randint(key, (batch,), 0, flat_states.shape[0])
    return jnp.concatenate([flat_states[index], flat_actions[index]], axis=-1)


def train_behavior(
    key: jax.Array, trajectories: data.TrajectoryBatch, config: ConfigDict, on_chunk=None
):
    states, actions = trajectories.states, trajectories.actions
    model = make_model(config, states.shape[-1] + actions.shape[-1])
    init_key, noise_key, train_key = jax.random.split(key, 3)
    params = model.init(init_key, sample_pairs(init_key, states, actions, 2), noise_key)
    optimizer = optax.adam(config.learning_rate)

    def loss_fn(params, batch_key):
        pair_key, noise_key = jax.random.split(batch_key)
        pairs = sample_pairs(pair_key, states, actions, config.batch_size)
        return elbo_loss(model, params, pairs, noise_key, config.kl_weight)

    steps_per_epoch = max(1, -(-states.shape[0] * states.shape[1] // config.batch_size))
    return training.fit(loss_fn, params, optimizer, train_key, steps_per_epoch, config, on_chunk)


def embed_pairs(params, pairs: jax.Array, config: ConfigDict) -> jax.Array:
    model = make_model(config, pairs.shape[-1])
    return model.apply(params, pairs, method=StateActionVAE.embed)
