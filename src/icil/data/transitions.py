"""Demonstrations: the frozen, validated ``Transitions`` type.

``Transitions`` holds expert transitions pooled over environments, every field checked on
construction (a bad array is an ``IcilError`` naming the field). Saving and loading them as a
dataset directory is ``icil.data.store``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Self

import numpy as np

from icil.errors import IcilError

_INT32 = np.iinfo(np.int32)

FIELDS: dict[str, tuple[type, int]] = {
    # name: (dtype, number of dimensions)
    "obs": (np.float32, 2),
    "actions": (np.int32, 1),
    "next_obs": (np.float32, 2),
    "terminated": (np.bool_, 1),
    "env_ids": (np.int32, 1),
    "episode_ids": (np.int32, 1),
    "timesteps": (np.int32, 1),
}
OPTIONAL_FIELDS: dict[str, tuple[type, int]] = {
    "rewards": (np.float32, 1),
    "truncated": (np.bool_, 1),
}


class EnvRows:
    """What every kind of transitions says about its environments (``env_ids`` into ``env_names``);
    ``for_env`` needs the class's ``select``."""

    @property
    def n_envs(self) -> int:
        return len(self.env_names)

    def env_counts(self) -> np.ndarray:
        """Number of transitions of each environment, in ``env_names`` order."""
        return np.bincount(self.env_ids, minlength=self.n_envs)

    def require_every_env(self) -> None:
        """Refuse transitions where an environment of ``env_names`` has no rows."""
        empty = [name for name, count in zip(self.env_names, self.env_counts(), strict=True) if count == 0]
        if empty:
            raise IcilError(
                f"{self.source}: environment(s) {', '.join(map(repr, empty))} have no rows; "
                "every training environment needs demonstrations"
            )

    def for_env(self, env: int | str) -> Self:
        index = self.env_names.index(env) if isinstance(env, str) else env
        return self.select(self.env_ids == index)


@dataclass(frozen=True)
class Transitions(EnvRows):
    """Expert transitions ``(x_t, a_t, x_{t+stride})`` pooled over environments.

    ``env_ids[i]`` indexes ``env_names``; ``episode_ids`` are unique within an environment;
    ``terminated[i]`` says that ``next_obs[i]`` is a terminal observation. The optional
    ``rewards[i]`` is the reward collected from ``obs[i]`` to ``next_obs[i]`` and ``truncated[i]``
    says that the episode was cut (a time limit) at ``next_obs[i]``; both are None where the source
    had none (keyword-only). Arrays are read-only copies, validated on construction: a bad array
    raises ``IcilError`` naming the field. Integer
    fields are range-checked before they are cast to int32, so no value wraps around. An
    environment may have no rows (``for_env`` and ``select`` make such subsets); callers that need
    every environment call ``require_every_env``.
    """

    obs: np.ndarray
    actions: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray
    env_ids: np.ndarray
    episode_ids: np.ndarray
    timesteps: np.ndarray
    env_names: tuple[str, ...]
    n_actions: int
    source: str = field(default="<memory>", compare=False)
    rewards: np.ndarray | None = field(default=None, kw_only=True)
    truncated: np.ndarray | None = field(default=None, kw_only=True)

    def __post_init__(self) -> None:
        kinds = {**FIELDS, **{k: v for k, v in OPTIONAL_FIELDS.items() if getattr(self, k) is not None}}
        raw = {
            name: checked_field(self.source, name, getattr(self, name), *kind) for name, kind in kinds.items()
        }
        object.__setattr__(self, "env_names", tuple(self.env_names))
        object.__setattr__(self, "n_actions", checked_n_actions(self.source, self.n_actions))
        check_row_counts(self.source, raw, "obs")
        if raw["next_obs"].shape != raw["obs"].shape:
            raise IcilError(
                f"{self.source}: field 'next_obs' has shape {raw['next_obs'].shape}, "
                f"'obs' has {raw['obs'].shape}"
            )
        check_env_names(self.source, self.env_names)
        check_row_ranges(self.source, raw, row_limits(self.n_actions, self.env_names))
        for name, (dtype, _) in kinds.items():
            object.__setattr__(self, name, frozen(raw[name], dtype))
        for name in ("obs", "next_obs", "rewards"):
            if getattr(self, name) is not None:
                check_finite(self.source, name, getattr(self, name))

    def __len__(self) -> int:
        return len(self.obs)

    @property
    def obs_dim(self) -> int:
        return self.obs.shape[1]

    @property
    def optional_fields(self) -> tuple[str, ...]:
        """The optional fields (``rewards``, ``truncated``) these transitions hold."""
        return tuple(name for name in OPTIONAL_FIELDS if getattr(self, name) is not None)

    def arrays(self) -> dict[str, np.ndarray]:
        """Every array field, the optional ones included where present."""
        return {name: getattr(self, name) for name in (*FIELDS, *self.optional_fields)}

    def select(self, mask: np.ndarray) -> Transitions:
        """The transitions where ``mask`` is true (same environment names and fields)."""
        return Transitions(
            **{name: value[mask] for name, value in self.arrays().items()},
            env_names=self.env_names,
            n_actions=self.n_actions,
            source=self.source,
        )

    @staticmethod
    def concatenate(parts: Sequence[Transitions]) -> Transitions:
        """Pool transitions that share environment names and action count."""
        if not parts:
            raise IcilError("cannot concatenate an empty list of Transitions")
        first = parts[0]
        for part in parts[1:]:
            if part.env_names != first.env_names or part.n_actions != first.n_actions:
                raise IcilError(
                    f"cannot pool {part.source} (envs {part.env_names}, {part.n_actions} actions) with "
                    f"{first.source} (envs {first.env_names}, {first.n_actions} actions)"
                )
            if part.optional_fields != first.optional_fields:
                raise IcilError(
                    f"cannot pool {part.source} (optional fields {list(part.optional_fields)}) with "
                    f"{first.source} (optional fields {list(first.optional_fields)})"
                )
        return Transitions(
            **{name: np.concatenate([p.arrays()[name] for p in parts]) for name in first.arrays()},
            env_names=first.env_names,
            n_actions=first.n_actions,
            source=first.source,
        )


def checked_field(source: str, name: str, value: object, dtype: type, ndim: int) -> np.ndarray:
    """A row field as given, with its dimensions and kind of dtype checked (not yet cast)."""
    value = np.asarray(value)
    if value.ndim != ndim:
        raise IcilError(f"{source}: field '{name}' must have {ndim} dimension(s), got shape {value.shape}")
    if dtype is np.bool_:
        if value.dtype != np.bool_:
            raise IcilError(f"{source}: field '{name}' must be boolean, got {value.dtype}")
    elif np.issubdtype(dtype, np.integer):
        if not np.issubdtype(value.dtype, np.integer):
            raise IcilError(f"{source}: field '{name}' must hold integers, got {value.dtype}")
    elif not np.issubdtype(value.dtype, np.floating):
        raise IcilError(f"{source}: field '{name}' must hold floats, got {value.dtype}")
    return value


def checked_n_actions(source: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise IcilError(f"{source}: field 'n_actions' must be an integer, got {value!r}")
    if not 1 <= value <= _INT32.max:
        raise IcilError(f"{source}: field 'n_actions' must be positive, got {value}")
    return int(value)


def check_row_counts(source: str, raw: dict[str, np.ndarray], reference: str) -> None:
    n = len(raw[reference])
    for name, value in raw.items():
        if len(value) != n:
            raise IcilError(f"{source}: field '{name}' has {len(value)} rows, '{reference}' has {n}")


def check_env_names(source: str, names: tuple[str, ...]) -> None:
    if not names or len(set(names)) != len(names) or not all(isinstance(n, str) and n for n in names):
        raise IcilError(f"{source}: field 'env_names' must be non-empty, unique strings, got {names!r}")


def row_limits(n_actions: int, env_names: tuple[str, ...]) -> dict[str, tuple[int, int]]:
    """The half-open range of each integer row field every kind of transitions has."""
    return {
        "actions": (0, n_actions),
        "env_ids": (0, len(env_names)),
        "episode_ids": (_INT32.min, _INT32.max + 1),
        "timesteps": (0, _INT32.max + 1),
    }


def check_row_ranges(source: str, raw: dict[str, np.ndarray], limits: dict[str, tuple[int, int]]) -> None:
    """Range checks on the values as given: a cast first would wrap 2**32 to 0. A row of a 2-D field
    is out of range where any of its values is."""
    for name, (low, high) in limits.items():
        bad = (raw[name] < low) | (raw[name] >= high)
        if bad.ndim == 2:
            bad = bad.any(axis=1)
        if bad.any():
            raise IcilError(f"{source}: field '{name}' outside [{low}, {high}) in rows {_rows(bad)}")


def frozen(value: np.ndarray, dtype: type) -> np.ndarray:
    """A read-only copy of ``value`` as ``dtype``."""
    with np.errstate(over="ignore"):  # floats beyond float32 become inf, refused by check_finite
        value = value.astype(dtype, copy=True)
    value.setflags(write=False)
    return value


def check_finite(source: str, name: str, value: np.ndarray) -> None:
    finite = np.isfinite(value)
    bad = ~(finite.all(axis=1) if finite.ndim == 2 else finite)
    if bad.any():
        raise IcilError(
            f"{source}: field '{name}' has non-finite values in rows {_rows(bad)} "
            "(NaN, inf or beyond the float32 range)"
        )


def _rows(mask: np.ndarray, limit: int = 10) -> str:
    rows = np.flatnonzero(mask)
    shown = ", ".join(str(r) for r in rows[:limit])
    return shown + (f" ... ({len(rows)} rows)" if len(rows) > limit else "")
