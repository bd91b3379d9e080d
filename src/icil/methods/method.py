"""The interface every method implements, and the types it trains on.

A method is a ``Method`` subclass: a frozen config (a ``MethodConfig``, read from JSON or from the
command line's strings), ``init`` (parameters and optimiser states as one pytree), one or more
``Phase`` s (a pure, jittable ``update(state, batch, key, step)`` of a ``Batch``), and ``logits``
for acting. ``icil.engine.training.fit`` trains it.
"""

from __future__ import annotations

import abc
import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple, Self

import jax
import jax.numpy as jnp

from icil.data.frames import FrameTransitions
from icil.data.transitions import Transitions
from icil.errors import IcilError
from icil.methods.observations import FrameObservations, VectorObservations

Params = Any
State = Any
Metrics = dict[str, jax.Array]


@dataclass(frozen=True)
class MethodConfig:
    """Hyperparameters common to every method (paper appendix E)."""

    steps: int = 10_000
    batch_size: int = 64
    learning_rate: float = 1e-3
    hidden_sizes: tuple[int, ...] = (64, 64)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(f.default, tuple) and isinstance(value, list):
                object.__setattr__(self, f.name, tuple(value))
        if self.steps < 1:
            raise IcilError(f"config field 'steps' must be at least 1, got {self.steps}")
        if self.batch_size < 1:
            raise IcilError(f"config field 'batch_size' must be at least 1, got {self.batch_size}")
        if not 0 < self.learning_rate < math.inf:
            raise IcilError(
                f"config field 'learning_rate' must be a positive finite number, got {self.learning_rate}"
            )
        if not self.hidden_sizes or min(self.hidden_sizes) < 1:
            raise IcilError(f"config field 'hidden_sizes' must be positive sizes, got {self.hidden_sizes}")

    def to_dict(self) -> dict[str, Any]:
        return {f.name: _jsonable(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> Self:
        """Build a config from JSON-like values; unknown fields are an error, not ignored."""
        known = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - set(known))
        if unknown:
            raise IcilError(
                f"unknown config field(s) {', '.join(_printable(name) for name in unknown)} for {cls.__name__}; "
                f"known fields: {', '.join(sorted(known))}"
            )
        return cls(**{name: _coerce(known[name], value) for name, value in values.items()})

    def replace(self, **changes: Any) -> Self:
        return self.from_dict({**self.to_dict(), **changes})


def _printable(name: str) -> str:
    """A field name as a one-line message shows it: quoted where it holds a space or a control character."""
    return name if name.isidentifier() else repr(name)


def _jsonable(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


def _coerce(f: dataclasses.Field, value: Any) -> Any:
    default = f.default
    if isinstance(default, tuple):
        if isinstance(value, str):
            value = value.strip().strip("[]()").split(",")
        try:
            kind = type(default[0]) if default else float
            return tuple(kind(v) for v in value if not isinstance(v, str) or v.strip())
        except (TypeError, ValueError):
            raise IcilError(f"config field '{f.name}' must be a list like 64,64; got {value!r}") from None
    if isinstance(default, bool):
        if isinstance(value, str):
            if value.lower() in ("true", "1", "yes"):
                return True
            if value.lower() in ("false", "0", "no"):
                return False
            raise IcilError(f"config field '{f.name}' must be true or false, got {value!r}")
        return bool(value)
    if isinstance(default, int) and isinstance(value, str | float):
        try:
            number = float(value)
        except ValueError:
            number = math.nan
        if not number.is_integer():  # 1.5 is not an integer, and is not read as 1
            raise IcilError(f"config field '{f.name}' must be an integer, got {value!r}")
        return int(number)
    if isinstance(default, float) and isinstance(value, str | int):
        try:
            return float(value)
        except ValueError:
            raise IcilError(f"config field '{f.name}' must be a number, got {value!r}") from None
    return value


@dataclass(frozen=True)
class DataSpec:
    """What a method needs to know about the data to build its networks."""

    obs_dim: int
    n_actions: int
    env_names: tuple[str, ...]
    obs_shape: tuple[int, ...] | None = None
    """Frame stacks (``(4, 84, 84)`` uint8, ``icil.data.frames``); None for vectors ``(obs_dim,)``."""

    @property
    def n_envs(self) -> int:
        return len(self.env_names)

    @property
    def is_frames(self) -> bool:
        return self.obs_shape is not None

    @property
    def input_shape(self) -> tuple[int, ...]:
        """The shape of one observation as the networks see it."""
        return self.obs_shape if self.obs_shape is not None else (self.obs_dim,)

    def example_input(self) -> jax.Array:
        """One all-zero observation ``(1, *input_shape)`` of the right dtype, to initialise networks."""
        return jnp.zeros((1, *self.input_shape), dtype=self.observations.dtype)

    @property
    def observations(self) -> VectorObservations:
        """The observation kind (``icil.methods.observations``): the networks, float view and
        checks that differ between vectors and frame stacks, which the methods ask instead of
        testing ``is_frames``."""
        return FrameObservations(self.input_shape) if self.is_frames else VectorObservations(self.input_shape)

    @classmethod
    def of(cls, transitions: Transitions | FrameTransitions) -> DataSpec:
        shape = getattr(transitions, "obs_shape", None)
        return cls(transitions.obs_dim, transitions.n_actions, transitions.env_names, shape)


class Batch(NamedTuple):
    """A mini-batch of transitions (one run's, inside the vmapped update)."""

    obs: jax.Array
    actions: jax.Array
    next_obs: jax.Array
    terminated: jax.Array
    env_ids: jax.Array


Update = Callable[[State, Batch, jax.Array, jax.Array], tuple[State, Metrics]]


@dataclass(frozen=True)
class Phase:
    """A stretch of training with one update function, e.g. energy pre-training then the policy.

    ``balanced_envs`` samples ``batch_size // n_envs`` transitions from each environment instead
    of sampling the pooled data.
    """

    name: str
    steps: int
    update: Update
    batch_size: int
    balanced_envs: bool = False


class Method(abc.ABC):
    """An imitation method: its config type, parameter init, training phases and policy."""

    name: ClassVar[str]
    Config: ClassVar[type[MethodConfig]]
    needs_every_env: ClassVar[bool] = False
    """Set by methods with per-environment modules: they need two or more training environments,
    each with transitions (a missing one would be filled from another's rows)."""
    runs_on_frames: ClassVar[bool] = False
    """Set by methods whose networks take frame stacks (appendix E's CNN) as well as vectors."""
    frame_block: ClassVar[int] = 10
    """Updates per compiled, fully unrolled block on frame data (see
    ``icil.engine.programs.chunk_program``)."""

    def __init__(self, config: MethodConfig, spec: DataSpec) -> None:
        if not isinstance(config, self.Config):
            raise IcilError(f"{self.name} needs a {self.Config.__name__}, got {type(config).__name__}")
        if spec.is_frames and not self.runs_on_frames:
            raise IcilError(
                f"{self.name} does not run on frame stacks (pixels) yet; it takes vector observations"
            )
        self.config = config
        self.spec = spec

    @abc.abstractmethod
    def init(self, key: jax.Array) -> State:
        """Parameters and optimiser states of one run."""

    @abc.abstractmethod
    def phases(self) -> Sequence[Phase]:
        """The training phases, run in order."""

    @abc.abstractmethod
    def policy_params(self, state: State) -> Params:
        """The parameters the policy needs to act (everything else is training-only)."""

    @abc.abstractmethod
    def logits(self, params: Params, obs: jax.Array) -> jax.Array:
        """Action logits ``(n, n_actions)`` for raw observations ``(n, obs_dim)``."""
