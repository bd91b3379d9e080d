"""Energy-based models and Langevin sampling with a persistent buffer.

Shared by ICIL (an energy model of the expert's observations, appendix B, Algorithm 1) and EDM
(whose policy logits define a joint energy). The chains follow

    x_k = x_{k-1} - alpha * grad_x E(x_{k-1}) + omega,   omega ~ N(0, sigma^2 I)

(Langevin *descent* of the energy; ``ascent=True`` flips the sign of the gradient step, which is
the official ICIL code's sign error, kept behind ``quirks="official"``).

ICIL's observation energy model (``energy_network``: 2x64 ReLU MLP to a scalar) is trained by
persistent contrastive divergence (``pcd_update``: one iteration of Algorithm 1) on the losses
``contrastive_divergence_loss`` (L_CD) and ``energy_regularization_loss`` (L_RG).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from icil.methods.nets import MLP
from icil.methods.train_state import Optimizer, TrainState, optimizer_step

EnergyFn = Callable[[jax.Array], jax.Array]
"""Maps a batch of points ``(n, d)`` to energies ``(n,)``."""


def langevin_chain(
    energy: EnergyFn,
    x0: jax.Array,
    key: jax.Array,
    steps: int,
    step_size: float,
    noise_scale: float,
    ascent: bool = False,
    unroll: bool = False,
) -> jax.Array:
    """Run ``steps`` Langevin steps from ``x0`` on ``energy``; no gradient flows back to ``x0``.

    ``unroll`` unrolls the steps: XLA's CPU backend runs convolutions (a CNN's energy on frames)
    about 16x slower inside a loop.
    """
    grad_energy = jax.grad(lambda x: energy(x).sum())
    direction = 1.0 if ascent else -1.0
    x0 = jax.lax.stop_gradient(x0)

    if steps * x0.size <= _PREDRAWN_NOISE_LIMIT:
        # Draw every step's noise at once: one vectorised draw is far cheaper than one per step.
        def step(x, noise):
            return x + direction * step_size * grad_energy(x) + noise_scale * noise, None

        x, _ = jax.lax.scan(step, x0, jax.random.normal(key, (steps, *x0.shape), x0.dtype), unroll=unroll)
    else:

        def step(x, step_key):
            noise = jax.random.normal(step_key, x.shape, x.dtype)
            return x + direction * step_size * grad_energy(x) + noise_scale * noise, None

        x, _ = jax.lax.scan(step, x0, jax.random.split(key, steps), unroll=unroll)
    return jax.lax.stop_gradient(x)


_PREDRAWN_NOISE_LIMIT = 1 << 22
"""Chains with at most this many noise values in all are given their noise in one draw (16 MB)."""


def init_replay_buffer(
    key: jax.Array, size: int, shape: int | tuple[int, ...], low: float = -1.0, high: float = 1.0
) -> jax.Array:
    """A persistent chain buffer of ``size`` points drawn from U(low, high) of ``shape`` each."""
    shape = (shape,) if isinstance(shape, int) else tuple(shape)
    return jax.random.uniform(key, (size, *shape), minval=low, maxval=high)


def draw_chain_starts(
    buffer: jax.Array,
    key: jax.Array,
    batch_size: int,
    reinit_prob: float = 0.05,
    low: float = -1.0,
    high: float = 1.0,
) -> tuple[jax.Array, jax.Array]:
    """Chain starts: buffer points (with probability 1 - reinit_prob) or fresh U(low, high) noise.

    Returns the starts and the buffer indices they were drawn from, to write the chains back.
    """
    index_key, reinit_key, noise_key = jax.random.split(key, 3)
    index = jax.random.randint(index_key, (batch_size,), 0, buffer.shape[0])
    fresh = jax.random.uniform(noise_key, (batch_size, *buffer.shape[1:]), minval=low, maxval=high)
    reinit = jax.random.uniform(reinit_key, (batch_size,) + (1,) * (buffer.ndim - 1)) < reinit_prob
    return jnp.where(reinit, fresh, buffer[index]), index


# --------------------------------------------------------------------------- ICIL's observation EBM
#
# Paper appendix B, Algorithm 1: an energy model E(x) of the expert's observations (a 2x64 ReLU MLP
# with a scalar output; low energy = expert-like), trained by persistent contrastive divergence with
# Langevin chains, then frozen and used by ICIL's L_energy.


@dataclass(frozen=True)
class PCDSettings:
    """Persistent contrastive divergence settings (Algorithm 1; appendix B values by default).

    ``ascent`` flips the Langevin gradient step (the official code's sign error; its other quirk, a
    clip of the parameter gradient, is in the optimiser given to ``pcd_update``). ``start_range`` is
    the uniform range of fresh chain starts: U(-1, 1) in the paper; U(0, 1) for pixels scaled to
    [0, 1].
    """

    chain_steps: int = 100
    step_size: float = 0.01
    noise_scale: float = 0.01
    reinit_prob: float = 0.05
    ascent: bool = False
    start_range: tuple[float, float] = (-1.0, 1.0)


class EnergyTrainState(NamedTuple):
    """The energy model's parameters with their Adam state, and the persistent chain buffer."""

    model: TrainState
    buffer: jax.Array  # (buffer_size, obs_dim)


def energy_network(hidden_sizes: Sequence[int] = (64, 64)) -> MLP:
    """E_theta(x): an MLP with ReLU hidden layers and one linear output (appendix B)."""
    return MLP(tuple(hidden_sizes), 1, activation="relu")


def energy_values(network: MLP, params: Any, x: jax.Array) -> jax.Array:
    """Energies ``(n,)`` of points ``(n, d)``."""
    return network.apply(params, x)[..., 0]


def contrastive_divergence_loss(energy_pos: jax.Array, energy_neg: jax.Array) -> jax.Array:
    """L_CD = 1/N sum_i E(x_i^+) - E(x_i^-)   (Algorithm 1).

    Lowers the energy of expert observations x^+ and raises that of the Langevin samples x^-
    (which must already be stop-gradient'ed: x^- = Omega(x^K)).
    """
    return jnp.mean(energy_pos - energy_neg)


def energy_regularization_loss(energy_pos: jax.Array, energy_neg: jax.Array) -> jax.Array:
    """L_RG = 1/N sum_i E(x_i^+)^2 + E(x_i^-)^2   (Algorithm 1); keeps energies near zero."""
    return jnp.mean(energy_pos**2 + energy_neg**2)


def init_energy_state(
    network: MLP, optimizer: Optimizer, key: jax.Array, obs_dim: int, buffer_size: int
) -> EnergyTrainState:
    """Fresh energy parameters, Adam state and a U(-1, 1) buffer of ``buffer_size`` points."""
    param_key, buffer_key = jax.random.split(key)
    params = network.init(param_key, jnp.zeros((1, obs_dim)))
    return EnergyTrainState(
        TrainState.create(optimizer, params), init_replay_buffer(buffer_key, buffer_size, obs_dim)
    )


def pcd_update(
    network: MLP,
    optimizer: Optimizer,
    settings: PCDSettings,
    state: EnergyTrainState,
    positives: jax.Array,
    key: jax.Array,
) -> tuple[EnergyTrainState, dict[str, jax.Array]]:
    """One iteration of Algorithm 1.

    Draw chain starts x^0 from the buffer (fresh U(start_range) with probability ``reinit_prob``), run
    K Langevin steps x^k = x^{k-1} - alpha grad_x E(x^{k-1}) + omega, take x^- = Omega(x^K),
    step the parameters on grad (L_CD + L_RG) by ``optimizer`` (a clip chained before Adam clips it),
    and write x^- back to the buffer slots it came from. ``ebm_grad_norm`` is the gradient's norm
    before any clip.
    """
    start_key, chain_key = jax.random.split(key)
    starts, index = draw_chain_starts(
        state.buffer, start_key, positives.shape[0], settings.reinit_prob, *settings.start_range
    )

    def energy(x: jax.Array) -> jax.Array:
        return energy_values(network, state.model.params, x)

    negatives = langevin_chain(
        energy,
        starts,
        chain_key,
        settings.chain_steps,
        settings.step_size,
        settings.noise_scale,
        ascent=settings.ascent,
    )

    def loss_fn(params):
        both = energy_values(network, params, jnp.concatenate([positives, negatives]))
        e_pos, e_neg = both[: positives.shape[0]], both[positives.shape[0] :]
        cd = contrastive_divergence_loss(e_pos, e_neg)
        rg = energy_regularization_loss(e_pos, e_neg)
        return cd + rg, (cd, rg, e_pos.mean(), e_neg.mean())

    model, loss, (cd, rg, e_pos, e_neg), grads = optimizer_step(optimizer, state.model, loss_fn)
    return EnergyTrainState(model, state.buffer.at[index].set(negatives)), {
        "ebm_loss": loss,
        "ebm_loss_cd": cd,
        "ebm_loss_rg": rg,
        "ebm_energy_pos": e_pos,
        "ebm_energy_neg": e_neg,
        "ebm_grad_norm": optax.tree.norm(grads),
    }
