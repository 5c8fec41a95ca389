"""`TaskFeatures`: everything retrieval needs about one task, computed once with frozen encoders.

The skill library stores one record per entry (or reads it from the per-task feature cache,
srsa_jax.features.store). Vectors come from the pre-trained encoders; `srsa_samples` are per-sample
160-D features under the encoders that were fine-tuned together with the transfer predictor F.
"""

import dataclasses

import numpy as np

GEOMETRY_DIM = 96
DYNAMICS_DIM = 32
ACTION_DIM = 32


@dataclasses.dataclass(frozen=True, eq=False)
class TaskFeatures:
    task_id: str
    geometry: np.ndarray  # (96,) plug, socket, assembled latents, mean over cloud samplings
    dynamics: np.ndarray  # (32,) mean context embedding over all segments
    action: np.ndarray  # (32,) mean action embedding over all segments
    behavior: np.ndarray  # (P, zb) state-action VAE embeddings of sampled pairs
    signatures: np.ndarray  # (N, sig_dim) path signature of each disassembly trajectory
    srsa_samples: np.ndarray | None = None  # (M, 160) features under F's fine-tuned encoders

    @property
    def concatenated(self) -> np.ndarray:
        """(160,) geometry, dynamics and action features side by side (seed A.10)."""
        return np.concatenate([self.geometry, self.dynamics, self.action]).astype(np.float32)

    def with_srsa_samples(self, samples: np.ndarray) -> "TaskFeatures":
        return dataclasses.replace(self, srsa_samples=np.asarray(samples, np.float32))
