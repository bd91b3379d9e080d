"""Spurious features for vector-state tasks (paper section 5.1, appendix E).

The expert acts on the raw state ``s`` (dimension d). Environment ``e`` records

    x = [s + eta,  spurious_e(s),  id_e]

with ``eta ~ N(0, noise_std^2)`` on the copied dimensions of ``s`` (the paper's: the last 3), and
``k`` spurious variables built from the noise-free copied dimensions, cycled (``s[-3], s[-2], s[-1],
s[-3], ...``): either multiplied elementwise by factors ``m_e`` (``m_e * s[-3:]``) or, in the
official protocol, mixed by a ``k x k`` matrix (``s[-3:] @ W_e``).

``columns`` keeps part of the observation, for the reference rows of the control grids:
``causal`` is ``s + eta`` alone (no copies, no identifier), ``spurious`` the copies and the
identifier alone. The noise is drawn for every copied dimension whichever columns are kept, so a
reference row sees exactly the columns of the full observation.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from icil.errors import IcilError

NOISY_DIMS = 3
COLUMN_SETS = ("all", "causal", "spurious")


@dataclass(frozen=True)
class SpuriousFeatures:
    """How one environment turns raw states into recorded observations."""

    name: str
    raw_dim: int
    factors: np.ndarray  # (k,) elementwise factors, or (k, k) mixing matrix
    id_value: float
    include_id: bool = True
    noise_std: float = 0.001
    copied: tuple[int, ...] | None = None
    """The raw-state columns that are noised and copied (None: the last three)."""
    columns: str = "all"

    def __post_init__(self) -> None:
        factors = np.array(self.factors, dtype=np.float64)
        if factors.ndim not in (1, 2) or (factors.ndim == 2 and factors.shape[0] != factors.shape[1]):
            raise IcilError(
                f"environment {self.name}: factors must be a vector or a square matrix, got {factors.shape}"
            )
        if self.raw_dim < NOISY_DIMS:
            raise IcilError(f"environment {self.name}: raw states need at least {NOISY_DIMS} dimensions")
        if self.columns not in COLUMN_SETS:
            raise IcilError(f"environment {self.name}: columns must be one of {', '.join(COLUMN_SETS)}")
        if not (self.noise_std >= 0 and np.isfinite(self.noise_std)):
            raise IcilError(f"environment {self.name}: noise_std must be a non-negative number")
        copied = self.copied_columns()
        if not copied or len(set(copied)) != len(copied) or not all(0 <= c < self.raw_dim for c in copied):
            raise IcilError(
                f"environment {self.name}: copied must name distinct raw-state columns 0 to "
                f"{self.raw_dim - 1}, got {list(self.copied or ())}"
            )
        factors.setflags(write=False)
        object.__setattr__(self, "factors", factors)

    def copied_columns(self) -> tuple[int, ...]:
        """The raw-state columns that are noised and behind the spurious copies."""
        if self.copied is None:
            return tuple(range(self.raw_dim - NOISY_DIMS, self.raw_dim))
        return tuple(int(c) for c in self.copied)

    @property
    def n_spurious(self) -> int:
        return self.factors.shape[0]

    @property
    def obs_dim(self) -> int:
        causal = self.raw_dim if self.columns != "spurious" else 0
        spurious = self.n_spurious + int(self.include_id) if self.columns != "causal" else 0
        return causal + spurious

    def source_columns(self) -> np.ndarray:
        """The raw-state column behind each spurious variable (cycling over the copied columns)."""
        copied = np.array(self.copied_columns())
        return copied[np.arange(self.n_spurious) % len(copied)]

    def spurious(self, states: np.ndarray) -> np.ndarray:
        """The spurious block for raw states ``(n, d)``: ``m * s[cycled]`` or ``s[cycled] @ W``."""
        base = states[:, self.source_columns()]
        return base * self.factors if self.factors.ndim == 1 else base @ self.factors

    def observe(self, states: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Recorded observations ``(n, obs_dim)`` for raw states ``(n, raw_dim)``."""
        states = np.asarray(states, dtype=np.float64)
        noisy = states.copy()
        copied = list(self.copied_columns())
        noisy[:, copied] += rng.normal(0.0, self.noise_std, size=(len(states), len(copied)))
        spurious = [self.spurious(states)]
        if self.include_id:
            spurious.append(np.full((len(states), 1), self.id_value))
        parts = {"all": [noisy, *spurious], "causal": [noisy], "spurious": spurious}[self.columns]
        return np.concatenate(parts, axis=1).astype(np.float32)

    def to_json(self) -> dict:
        return {
            "name": self.name,
            "factors": self.factors.tolist(),
            "id_value": self.id_value,
            "include_id": self.include_id,
            "noise_std": self.noise_std,
            **({"copied": list(self.copied_columns())} if self.copied is not None else {}),
            **({"columns": self.columns} if self.columns != "all" else {}),
        }


class SpuriousObservation(gym.ObservationWrapper):
    """A gymnasium wrapper showing ``features.observe(s)``; the raw state is in ``info["raw_state"]``.

    The observation noise is drawn from a generator seeded by ``seed``, and reseeded by every
    ``reset(seed=r)`` from ``SeedSequence([seed, r])``, so a seeded reset fixes the episode and its
    noise alike (what ``gymnasium.utils.env_checker.check_env`` asks of an environment).
    """

    def __init__(self, env: gym.Env, features: SpuriousFeatures, seed: int) -> None:
        super().__init__(env)
        if env.observation_space.shape != (features.raw_dim,):
            raise IcilError(
                f"environment {features.name} expects {features.raw_dim}-dimensional states, "
                f"{env.spec.id if env.spec else env} has {env.observation_space.shape}"
            )
        self.features = features
        self.noise_seed = seed
        self.rng = np.random.default_rng(seed)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (features.obs_dim,), np.float32)
        self._raw_state: np.ndarray | None = None

    def observation(self, observation: np.ndarray) -> np.ndarray:
        self._raw_state = np.asarray(observation)
        return self.features.observe(self._raw_state[None], self.rng)[0]

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        if seed is not None:
            self.rng = np.random.default_rng(np.random.SeedSequence([self.noise_seed, seed]))
        obs, info = super().reset(seed=seed, options=options)
        return obs, {**info, "raw_state": self._raw_state}

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        return obs, reward, terminated, truncated, {**info, "raw_state": self._raw_state}
