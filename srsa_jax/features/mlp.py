"""The plain multilayer perceptron every feature network is built from."""

from collections.abc import Sequence

import flax.linen as nn
import jax


class MLP(nn.Module):
    """Dense layers of `features` units with ReLU between them (and after the last if asked)."""

    features: Sequence[int]
    activate_final: bool = False

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for index, width in enumerate(self.features):
            x = nn.Dense(width, name=f"dense_{index}")(x)
            if index < len(self.features) - 1 or self.activate_final:
                x = nn.relu(x)
        return x
