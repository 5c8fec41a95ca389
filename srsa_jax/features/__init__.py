"""Task features (seed A.4.1-A.4.3): geometry (PointNet autoencoder on point clouds), dynamics
(context encoder + forward model on disassembly segments), expert actions (action autoencoder),
the Behavior (state-action VAE) and Signature (path signature) baselines, and the transfer-success
predictor F. Learns from meshes and trajectories only, never from the learner.

Modules: chamfer, pointnet, dynamics, actions, behavior, signature, predictor (networks, losses,
training), data (clouds, trajectories, segments, transfer matrix, splits), pipeline (train all,
encode tasks), record (TaskFeatures), store (orbax encoders + JSON description, feature cache).
"""

from srsa_jax.features.pipeline import (
    FeatureEncoders,
    TaskData,
    default_config,
    encode_tasks,
    load_task_data,
    train_feature_encoders,
    train_transfer_predictor,
)
from srsa_jax.features.record import TaskFeatures

__all__ = [
    "FeatureEncoders",
    "TaskData",
    "TaskFeatures",
    "default_config",
    "encode_tasks",
    "load_task_data",
    "train_feature_encoders",
    "train_transfer_predictor",
]
