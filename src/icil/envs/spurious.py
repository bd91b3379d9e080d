"""Spurious features for vector-state tasks (paper section 5.1, appendix E).

The expert acts on the raw state ``s`` (dimension d). Environment ``e`` records

    x = [s + eta,  spurious_e(s),  id_e]

with ``eta ~ N(0, noise_std^2)`` on the last 3 dimensions of ``s``, and ``k`` spurious variables
built from the noise-free last three dimensions of ``s``, cycled (``s[-3], s[-2], s[-1], s[-3], ...``):
either multiplied elementwise by factors ``m_e`` (``m_e * s[-3:]``) or, in the official protocol,
mixed by a ``k x k`` matrix (``s[-3:] @ W_e``).
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from icil.errors import IcilError

NOISY_DIMS = 3


@dataclass(frozen=True)
class SpuriousFeatures:
    """How one environment turns raw states into recorded observations."""

    name: str
    raw_dim: int
    factors: np.ndarray  # (k,) elementwise factors, or (k, k) mixing matrix
    id_value: float
    include_id: bool = True
    noise_std: float = 0.001

    def __post_init__(self) -> None:
        factors = np.array(self.factors, dtype=np.float64)
        if factors.ndim not in (1, 2) or (factors.ndim == 2 and factors.shape[0] != factors.shape[1]):
            raise IcilError(
                f"environment {self.name}: factors must be a vector or a square matrix, got {factors.shape}"
            )
        if self.raw_dim < NOISY_DIMS:
            raise IcilError(f"environment {self.name}: raw states need at least {NOISY_DIMS} dimensions")
        factors.setflags(write=False)
        object.__setattr__(self, "factors", factors)

    @property
    def n_spurious(self) -> int:
        return self.factors.shape[0]

    @property
    def obs_dim(self) -> int:
        return self.raw_dim + self.n_spurious + int(self.include_id)

    def source_columns(self) -> np.ndarray:
        """The raw-state column behind each spurious variable (cycling over the last three)."""
        return self.raw_dim - NOISY_DIMS + np.arange(self.n_spurious) % NOISY_DIMS

    def spurious(self, states: np.ndarray) -> np.ndarray:
        """The spurious block for raw states ``(n, d)``: ``m * s[cycled]`` or ``s[cycled] @ W``."""
        base = states[:, self.source_columns()]
        return base * self.factors if self.factors.ndim == 1 else base @ self.factors

    def observe(self, states: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Recorded observations ``(n, obs_dim)`` for raw states ``(n, raw_dim)``."""
        states = np.asarray(states, dtype=np.float64)
        noisy = states.copy()
        noisy[:, -NOISY_DIMS:] += rng.normal(0.0, self.noise_std, size=(len(states), NOISY_DIMS))
        parts = [noisy, self.spurious(states)]
        if self.include_id:
            parts.append(np.full((len(states), 1), self.id_value))
        return np.concatenate(parts, axis=1).astype(np.float32)

    def to_json(self) -> dict:
        return {
            "name": self.name,
            "factors": self.factors.tolist(),
            "id_value": self.id_value,
            "include_id": self.include_id,
            "noise_std": self.noise_std,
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
