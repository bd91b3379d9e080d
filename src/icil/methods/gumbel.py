"""Straight-through Gumbel-softmax: one-hot actions forward, softmax gradients backward."""

from __future__ import annotations

import jax
import jax.numpy as jnp

_TINY = 1e-10


def gumbel_noise(key: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    """Gumbel(0, 1) draws from clamped uniforms, so that log(0) never occurs."""
    u = jax.random.uniform(key, shape, minval=_TINY, maxval=1.0 - _TINY)
    return -jnp.log(-jnp.log(u))


def straight_through_gumbel_softmax(key: jax.Array, logits: jax.Array, temperature: float = 1.0) -> jax.Array:
    """y_hard + y_soft - stop_gradient(y_soft), with y_soft = softmax((logits + G) / tau).

    The forward value is the one-hot argmax of the perturbed logits; the gradient is the
    gradient of the relaxed sample ``y_soft`` (Jang et al. 2017, Maddison et al. 2017).
    """
    y_soft = jax.nn.softmax((logits + gumbel_noise(key, logits.shape)) / temperature, axis=-1)
    y_hard = jax.nn.one_hot(jnp.argmax(y_soft, axis=-1), logits.shape[-1], dtype=y_soft.dtype)
    return y_hard + y_soft - jax.lax.stop_gradient(y_soft)
