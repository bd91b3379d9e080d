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
    def __call__(self, x: jax.Array, features_only: bool = False) -> jax.Array:
        """The output layer's values, or (``features_only``) its input: the last hidden layer."""
        act = ACTIVATIONS[self.activation]
        for size in self.hidden_sizes:
            x = act(nn.Dense(size)(x))
        if features_only:
            return x
        return nn.Dense(self.out_size, use_bias=self.use_output_bias)(x)

    def features(self, x: jax.Array) -> jax.Array:
        """The penultimate features ``(n, hidden_sizes[-1])``, the activations the output layer reads."""
        return self(x, features_only=True)


def scaled_pixels(frames: jax.Array) -> jax.Array:
    """uint8 pixels as floats scaled to [0, 1]; float arrays (already scaled: SGLD samples, ICIL's
    decoder outputs, vectors) as they are."""
    return frames.astype(jnp.float32) / 255.0 if frames.dtype == jnp.uint8 else frames


class FrameCNN(nn.Module):
    """Appendix E's pixel network: frame stacks ``(n, 4, 84, 84)`` uint8 scaled to [0, 1] (float
    stacks are taken as already scaled: SGLD samples), three ReLU convolutions (32 8x8 stride 4,
    64 4x4 stride 2, 64 3x3 stride 1), a dense ReLU layer of 64 and a linear output layer of
    ``out_size``."""

    out_size: int
    filters: Sequence[int] = (32, 64, 64)
    hidden: int = 64
    use_output_bias: bool = True

    @nn.compact
    def __call__(
        self, frames: jax.Array, extra: jax.Array | None = None, features_only: bool = False
    ) -> jax.Array:
        """``extra`` ``(n, k)`` (ValueDICE's action) joins the convolutions' features before the dense layer;
        ``features_only`` stops at the dense layer's activations, the output layer's input."""
        x = scaled_pixels(frames)
        x = jnp.transpose(x, (0, 2, 3, 1))
        for filters, kernel, stride in zip(self.filters, (8, 4, 3), (4, 2, 1), strict=True):
            x = nn.relu(nn.Conv(filters, (kernel, kernel), (stride, stride), padding="VALID")(x))
        x = x.reshape(x.shape[0], -1)
        if extra is not None:
            x = jnp.concatenate([x, extra], axis=-1)
        x = nn.relu(nn.Dense(self.hidden)(x))
        if features_only:
            return x
        return nn.Dense(self.out_size, use_bias=self.use_output_bias)(x)

    def features(self, frames: jax.Array) -> jax.Array:
        """The penultimate features ``(n, hidden)``, the activations the output layer reads."""
        return self(frames, features_only=True)


class PatchTransposedConv(nn.Module):
    """A VALID transposed convolution (``features`` filters, a square ``kernel`` that is a whole
    multiple of ``stride``) as one matmul and an overlap-add of shifted blocks:

        y[h s + i, w s + j, f] = b_f + sum_c x[h, w, c] K[i, j, c, f]

    It is the function ``nn.ConvTranspose`` computes (with the kernel's orientation as written), but
    XLA's CPU backend differentiates it faster: ``FrameDecoder``'s gradient on 64 stacks takes 76 ms,
    against 279 ms with ``nn.ConvTranspose`` (a dilated convolution), on this project's 2-core CPU.
    """

    features: int
    kernel: int
    stride: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        n, height, width, channels = x.shape
        k, s, f = self.kernel, self.stride, self.features
        if k % s:
            raise ValueError(f"kernel {k} is not a multiple of stride {s}")
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (k, k, channels, f))
        bias = self.param("bias", nn.initializers.zeros, (f,))
        m = k // s
        patches = jnp.einsum("nhwc,ijcf->nhwijf", x, kernel).reshape(n, height, width, m, s, m, s, f)
        out = jnp.zeros((n, (height + m - 1) * s, (width + m - 1) * s, f), x.dtype)
        for a in range(m):  # the kernel's (a, b)-th s x s block lands a*s rows, b*s columns further on
            for b in range(m):
                block = patches[:, :, :, a, :, b].transpose(0, 1, 3, 2, 4, 5)
                block = block.reshape(n, height * s, width * s, f)
                out = out + jnp.pad(
                    block, ((0, 0), (a * s, (m - 1 - a) * s), (b * s, (m - 1 - b) * s), (0, 0))
                )
        return out + bias


class FrameDecoder(nn.Module):
    """Appendix E's ICIL decoder psi on frames: dense ReLU layers of 64 and 64x7x7, then 3 transposed
    convolutions mirroring ``FrameCNN`` (3x3 stride 1, 4x4 stride 2, 8x8 stride 4: 7 -> 9 -> 20 -> 84
    pixels), ReLU between them and a linear last one. Appendix E's "64, 64, 32 filters" is read as the
    encoder's mirror: the layers take 64, 64 and 32 channels in and give 64, 32 and ``frames`` out.
    (Read as 64, 64, 32 channels *out* followed by a 1x1 convolution to the frames, the last layer alone
    is 6.7 GFLOP per 64-stack batch, 16 times the encoder's first layer.) Returns frame stacks
    ``(n, frames, 84, 84)`` in scaled pixel units."""

    frames: int = 4
    hidden: int = 64

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = nn.relu(nn.Dense(self.hidden)(x))
        x = nn.relu(nn.Dense(64 * 7 * 7)(x)).reshape(x.shape[0], 7, 7, 64)
        x = nn.relu(PatchTransposedConv(64, 3, 1)(x))
        x = nn.relu(PatchTransposedConv(32, 4, 2)(x))
        x = PatchTransposedConv(self.frames, 8, 4)(x)
        return jnp.transpose(x, (0, 3, 1, 2))
