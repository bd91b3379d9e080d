"""Network modules shared by the methods (paper appendix E: 2x64 hidden layers on vectors; on
BeamRider's frames a CNN of 3 convolutions with 32, 64, 64 filters and a dense layer of 64, ReLU)."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "elu": nn.elu,
    "relu": nn.relu,
    "tanh": nn.tanh,
}


class MLP(nn.Module):
    """Dense layers with an activation between them and a linear output layer."""

    hidden_sizes: Sequence[int]
    out_size: int
    activation: str = "elu"
    use_output_bias: bool = True

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        act = ACTIVATIONS[self.activation]
        for size in self.hidden_sizes:
            x = act(nn.Dense(size)(x))
        return nn.Dense(self.out_size, use_bias=self.use_output_bias)(x)


class FrameCNN(nn.Module):
    """Appendix E's pixel network: frame stacks ``(n, 4, 84, 84)`` uint8 scaled to [0, 1] (float
    stacks are taken as already scaled: SGLD samples), three ReLU convolutions (32 8x8 stride 4,
    64 4x4 stride 2, 64 3x3 stride 1), a dense ReLU layer of 64 and a linear output layer of
    ``out_size``."""

    out_size: int
    filters: Sequence[int] = (32, 64, 64)
    hidden: int = 64

    @nn.compact
    def __call__(self, frames: jax.Array) -> jax.Array:
        x = frames.astype(jnp.float32) / 255.0 if frames.dtype == jnp.uint8 else frames
        x = jnp.transpose(x, (0, 2, 3, 1))
        for filters, kernel, stride in zip(self.filters, (8, 4, 3), (4, 2, 1), strict=True):
            x = nn.relu(nn.Conv(filters, (kernel, kernel), (stride, stride), padding="VALID")(x))
        x = nn.relu(nn.Dense(self.hidden)(x.reshape(x.shape[0], -1)))
        return nn.Dense(self.out_size)(x)


def observation_network(
    spec_is_frames: bool, hidden_sizes: Sequence[int], out_size: int, activation: str = "elu"
) -> nn.Module:
    """The network a method applies to observations: the CNN on frames, else the MLP."""
    return FrameCNN(out_size) if spec_is_frames else MLP(tuple(hidden_sizes), out_size, activation)
