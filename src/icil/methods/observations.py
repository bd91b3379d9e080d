"""The observation kinds: what a method needs that depends on whether observations are vectors
(the control suites, the clinical MDP) or frame stacks (BeamRider, uint8 ``(4, 84, 84)``).

``DataSpec.observations`` gives ``VectorObservations`` or ``FrameObservations``, as d3rlpy's encoder factories pick an encoder for the observation shape:
the encoder network (appendix E's 2x64 MLP, or its CNN), ICIL's decoder psi, the float view of an
observation (uint8 pixels scaled to [0, 1], ``icil.methods.nets.scaled_pixels``), the uniform range
that fresh energy-model chains start from, and the per-kind config checks. The method files ask
this object and never test the kind themselves.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, ClassVar

import flax.linen as nn
import jax
import jax.numpy as jnp

from icil.errors import IcilError
from icil.methods.nets import MLP, FrameCNN, FrameDecoder, scaled_pixels

MAX_FRAME_BUFFER_BYTES = 512 * 2**20
"""A frame stack is 113 KB as float32: the reference's 10,000 chains would take 1.1 GB per run."""

VectorNetwork = Callable[..., nn.Module]
"""A vector network class taking ``(hidden_sizes, out_size, use_output_bias=...)``."""


class VectorObservations:
    """Observation vectors ``(obs_dim,)`` float32: MLPs, used as they are."""

    dtype: ClassVar[Any] = jnp.float32
    sample_range: ClassVar[tuple[float, float]] = (-1.0, 1.0)
    """The uniform range fresh SGLD chains start from (the reference's U(-1, 1))."""
    unroll_chains: ClassVar[bool] = False
    """Whether an SGLD chain's steps are unrolled in the compiled update (see ``FrameObservations``)."""

    def __init__(self, input_shape: tuple[int, ...]) -> None:
        self.input_shape = tuple(input_shape)
        """One observation's shape as the networks see it (``DataSpec.input_shape``)."""

    def encoder(
        self,
        hidden_sizes: Sequence[int],
        out_size: int,
        activation: str = "elu",
        *,
        use_output_bias: bool = True,
        mlp: VectorNetwork | None = None,
    ) -> nn.Module:
        """The network applied to observations: ``MLP(hidden_sizes, out_size, activation)``, or the
        method's own vector network ``mlp`` (ValueDICE's orthogonal one)."""
        if mlp is not None:
            return mlp(tuple(hidden_sizes), out_size, use_output_bias=use_output_bias)
        return MLP(tuple(hidden_sizes), out_size, activation, use_output_bias)

    def decoder(self, hidden_sizes: Sequence[int]) -> nn.Module:
        """ICIL's psi: an MLP back to the observation vector."""
        return MLP(hidden_sizes, self.input_shape[0])

    def as_float(self, obs: jax.Array) -> jax.Array:
        """Observations as the networks' float inputs (and psi's targets): vectors as they are."""
        return obs

    def with_actions(self, obs: jax.Array, actions: jax.Array) -> Any:
        """The input of a network of state and action (ValueDICE's nu): the vector [x, a]."""
        return jnp.concatenate([obs, actions], axis=1)

    def apply_with_actions(self, fn: Callable[..., Any], inputs: Any) -> Any:
        """``fn`` (a network's ``init`` or ``apply``) on ``with_actions``' inputs."""
        return fn(inputs)

    def energy_dim(self, pool: int) -> int:
        """The size of what ICIL's energy model sees (``energy_view``)."""
        return self.input_shape[0]

    def energy_view(self, obs: jax.Array, pool: int) -> jax.Array:
        """What ICIL's energy model sees: the observation vector."""
        return obs

    def check_energy_pool(self, pool: int) -> None:
        """ICIL's ``ebm_frame_pool`` and decoder checks: nothing to check on vectors."""

    def check_chain_buffer(self, method: str, size: int) -> None:
        """EDM's SGLD replay buffer of ``size`` chains fits on vectors."""

    def check_normalize_states(self, method: str, normalize_states: bool) -> None:
        """ValueDICE's ``normalize_states`` is for vectors."""


class FrameObservations(VectorObservations):
    """Frame stacks ``(frames, height, width)`` uint8: appendix E's CNN, its mirrored decoder, and
    pixels scaled to [0, 1] wherever a float is needed (SGLD chains, psi's targets, nu's penalty)."""

    dtype = jnp.uint8
    sample_range = (0.0, 1.0)  # the data's range in [0, 1] pixels, as U(-1, 1) is for the reference's inputs
    unroll_chains = True  # XLA's CPU backend runs a CNN's convolutions in a rolled loop slowly

    def encoder(
        self,
        hidden_sizes: Sequence[int],
        out_size: int,
        activation: str = "elu",
        *,
        use_output_bias: bool = True,
        mlp: VectorNetwork | None = None,
    ) -> nn.Module:
        """Appendix E's CNN (``hidden_sizes``, ``activation`` and ``mlp`` are the vector network's)."""
        return FrameCNN(out_size, use_output_bias=use_output_bias)

    def decoder(self, hidden_sizes: Sequence[int]) -> nn.Module:
        """ICIL's psi: ``FrameDecoder`` back to the stack's frames, in scaled pixels."""
        return FrameDecoder(self.input_shape[0])

    def as_float(self, obs: jax.Array) -> jax.Array:
        """uint8 stacks as pixels scaled to [0, 1]; float stacks (SGLD samples, psi's outputs) as they are."""
        return scaled_pixels(obs)

    def with_actions(self, obs: jax.Array, actions: jax.Array) -> Any:
        """The pair (stacks as scaled pixels, actions), so that a penalty can interpolate the pixels."""
        return (self.as_float(obs), actions)

    def apply_with_actions(self, fn: Callable[..., Any], inputs: Any) -> Any:
        return fn(*inputs)

    def energy_dim(self, pool: int) -> int:
        return math.prod(side // pool for side in self.input_shape[1:])

    def energy_view(self, obs: jax.Array, pool: int) -> jax.Array:
        """A stack's newest frame in [0, 1], average-pooled by ``pool`` and flattened (uint8 stacks
        and psi's outputs)."""
        newest = self.as_float(obs)[:, -1]
        n, height, width = newest.shape
        return newest.reshape(n, height // pool, pool, width // pool, pool).mean(axis=(2, 4)).reshape(n, -1)

    def check_energy_pool(self, pool: int) -> None:
        sides = self.input_shape[1:]
        if any(side % pool for side in sides):
            raise IcilError(f"config field 'ebm_frame_pool' must divide the frame size {sides}, got {pool}")
        if sides != (84, 84):
            raise IcilError(f"ICIL's frame decoder makes 84x84 frames; these are {sides}")

    def check_chain_buffer(self, method: str, size: int) -> None:
        nbytes = size * math.prod(self.input_shape) * 4
        if nbytes > MAX_FRAME_BUFFER_BYTES:
            fits = MAX_FRAME_BUFFER_BYTES // (math.prod(self.input_shape) * 4)
            raise IcilError(
                f"{method}: a replay buffer of {size} frame stacks takes "
                f"{nbytes / 2**30:.1f} GB per run; set sgld_buffer_size to at most {fits} (--set sgld_buffer_size=1000)"
            )

    def check_normalize_states(self, method: str, normalize_states: bool) -> None:
        if normalize_states:
            raise IcilError(
                f"{method}: normalize_states is for vector states; frames are scaled pixels already"
            )
