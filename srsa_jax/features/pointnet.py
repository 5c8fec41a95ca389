"""Geometry features: a PointNet autoencoder trained with the Chamfer distance (seed A.4.1).

Encoder: a per-point MLP shared by all points, max-pooled over points, then an MLP to the latent.
Decoder: an MLP from the latent to `num_points` x 3 coordinates. Clouds are normalised by
`data.normalize_cloud` (centroid, fixed scale) before they reach the encoder.
"""

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from ml_collections import ConfigDict

from srsa_jax.features import data, training
from srsa_jax.features.chamfer import chamfer_distance
from srsa_jax.features.mlp import MLP


def default_config() -> ConfigDict:
    return ConfigDict(
        dict(
            latent_dim=32,
            point_features=(64, 128, 256),
            head_features=(256,),
            decoder_features=(256, 512),
            num_points=2000,  # points per training cloud and per decoded cloud
            pool_points=8000,  # points sampled once per part; each step takes a fresh subset
            cloud_scale=0.02,  # m; see data.normalize_cloud
            rotation_augment="none",  # none | yaw | so3
            epochs=23000,  # seed A.4.1; one epoch = one pass over all parts in minibatches
            batch_size=64,
            learning_rate=1e-3,
            chamfer_chunk=512,
            steps_per_log=200,
        )
    )


class PointNetEncoder(nn.Module):
    latent_dim: int = 32
    point_features: Sequence[int] = (64, 128, 256)
    head_features: Sequence[int] = (256,)

    @nn.compact
    def __call__(self, points: jax.Array) -> jax.Array:
        """points: (..., N, 3) -> (..., latent_dim)."""
        per_point = MLP(tuple(self.point_features), activate_final=True, name="per_point")(points)
        pooled = jnp.max(per_point, axis=-2)
        return MLP((*self.head_features, self.latent_dim), name="head")(pooled)


class PointDecoder(nn.Module):
    num_points: int = 2000
    features: Sequence[int] = (256, 512)

    @nn.compact
    def __call__(self, latent: jax.Array) -> jax.Array:
        """latent: (..., latent_dim) -> (..., num_points, 3)."""
        flat = MLP((*self.features, self.num_points * 3), name="mlp")(latent)
        return flat.reshape(*latent.shape[:-1], self.num_points, 3)


class PointNetAutoencoder(nn.Module):
    latent_dim: int = 32
    point_features: Sequence[int] = (64, 128, 256)
    head_features: Sequence[int] = (256,)
    decoder_features: Sequence[int] = (256, 512)
    num_points: int = 2000

    def setup(self):
        self.encoder = PointNetEncoder(self.latent_dim, self.point_features, self.head_features)
        self.decoder = PointDecoder(self.num_points, self.decoder_features)

    def encode(self, points: jax.Array) -> jax.Array:
        return self.encoder(points)

    def __call__(self, points: jax.Array) -> jax.Array:
        return self.decoder(self.encoder(points))


def make_autoencoder(config: ConfigDict) -> PointNetAutoencoder:
    return PointNetAutoencoder(
        latent_dim=config.latent_dim,
        point_features=tuple(config.point_features),
        head_features=tuple(config.head_features),
        decoder_features=tuple(config.decoder_features),
        num_points=config.num_points,
    )


def encoder_module(config: ConfigDict) -> PointNetEncoder:
    """The encoder alone; its params are `params["params"]["encoder"]` of the autoencoder."""
    return PointNetEncoder(
        config.latent_dim, tuple(config.point_features), tuple(config.head_features)
    )


def reconstruction_loss(
    model: PointNetAutoencoder, params, clouds: jax.Array, chunk_size: int
) -> jax.Array:
    """Mean Chamfer distance between clouds (B, N, 3) and their reconstructions."""
    return jnp.mean(chamfer_distance(model.apply(params, clouds), clouds, chunk_size))


def sample_training_clouds(key: jax.Array, pools: jax.Array, config: ConfigDict) -> jax.Array:
    """A minibatch (batch_size, num_points, 3) of fresh subsets of random parts, re-centred and
    optionally rotated. pools: (P, pool_points, 3) normalised."""
    part_key, point_key, rotation_key = jax.random.split(key, 3)
    parts = jax.random.randint(part_key, (config.batch_size,), 0, pools.shape[0])
    clouds = data.sample_from_pool(point_key, pools[parts], config.num_points)
    clouds = clouds - clouds.mean(axis=-2, keepdims=True)
    rotations = data.random_rotations(rotation_key, (config.batch_size,), config.rotation_augment)
    return jnp.einsum("bij,bnj->bni", rotations, clouds)


def train_geometry(key: jax.Array, pools: np.ndarray, config: ConfigDict, on_chunk=None):
    """Trains the autoencoder on every part cloud in `pools` (P, pool_points, 3), normalised.

    Returns (params, losses): losses is the mean Chamfer distance of each logged chunk.
    """
    model = make_autoencoder(config)
    pools = jnp.asarray(pools)
    init_key, train_key = jax.random.split(key)
    params = model.init(init_key, pools[:1, : config.num_points])
    optimizer = optax.adam(config.learning_rate)

    def loss_fn(params, batch_key):
        clouds = sample_training_clouds(batch_key, pools, config)
        return reconstruction_loss(model, params, clouds, config.chamfer_chunk)

    steps_per_epoch = max(1, -(-pools.shape[0] // config.batch_size))
    return training.fit(loss_fn, params, optimizer, train_key, steps_per_epoch, config, on_chunk)


def encode_clouds(params, clouds: jax.Array, config: ConfigDict) -> jax.Array:
    """Latents (..., latent_dim) of normalised clouds (..., N, 3) with trained params."""
    return make_autoencoder(config).apply(params, clouds, method=PointNetAutoencoder.encode)
