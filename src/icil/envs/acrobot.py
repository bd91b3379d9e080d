"""Acrobot-v1 as a natively vectorized numpy environment.

Gymnasium ships a vectorized CartPole but steps Acrobot one Python object per episode, which made
Acrobot evaluation ~30x slower than CartPole's. This class integrates gymnasium's Acrobot
dynamics ("book" equations, RK4 over one step of dt = 0.2, angle wrapping, velocity bounds,
500-step limit) for all sub-environments at once with the same floating-point operations.
Each sub-environment keeps its own generator, seeded ``seed + i`` like gymnasium's
``SyncVectorEnv``, so ``reset(seed=s)`` starts from the same states as
``gym.make_vec("Acrobot-v1", n, vectorization_mode="sync")`` and the episodes are the same.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

DT = 0.2
LINK_LENGTH_1 = 1.0
LINK_MASS_1 = 1.0
LINK_MASS_2 = 1.0
LINK_COM_POS_1 = 0.5
LINK_COM_POS_2 = 0.5
LINK_MOI = 1.0
GRAVITY = 9.8
MAX_VEL_1 = 4 * np.pi
MAX_VEL_2 = 9 * np.pi
TORQUES = np.array([-1.0, 0.0, 1.0])
RESET_LOW, RESET_HIGH = -0.1, 0.1


def _derivatives(state: np.ndarray, torque: np.ndarray) -> np.ndarray:
    """Time derivative of ``(theta1, theta2, dtheta1, dtheta2)``, shape ``(4, n)`` ("book" dynamics)."""
    m1, m2, l1, lc1, lc2 = LINK_MASS_1, LINK_MASS_2, LINK_LENGTH_1, LINK_COM_POS_1, LINK_COM_POS_2
    inertia1 = inertia2 = LINK_MOI
    theta1, theta2, dtheta1, dtheta2 = state
    d1 = m1 * lc1**2 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * np.cos(theta2)) + inertia1 + inertia2
    d2 = m2 * (lc2**2 + l1 * lc2 * np.cos(theta2)) + inertia2
    phi2 = m2 * lc2 * GRAVITY * np.cos(theta1 + theta2 - np.pi / 2.0)
    phi1 = (
        -m2 * l1 * lc2 * dtheta2**2 * np.sin(theta2)
        - 2 * m2 * l1 * lc2 * dtheta2 * dtheta1 * np.sin(theta2)
        + (m1 * lc1 + m2 * l1) * GRAVITY * np.cos(theta1 - np.pi / 2)
        + phi2
    )
    ddtheta2 = (torque + d2 / d1 * phi1 - m2 * l1 * lc2 * dtheta1**2 * np.sin(theta2) - phi2) / (
        m2 * lc2**2 + inertia2 - d2**2 / d1
    )
    ddtheta1 = -(d2 * ddtheta2 + phi1) / d1
    return np.stack([dtheta1, dtheta2, ddtheta1, ddtheta2])


def _rk4_step(state: np.ndarray, torque: np.ndarray) -> np.ndarray:
    half = DT / 2.0
    k1 = _derivatives(state, torque)
    k2 = _derivatives(state + half * k1, torque)
    k3 = _derivatives(state + half * k2, torque)
    k4 = _derivatives(state + DT * k3, torque)
    return state + DT / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def _wrap(angle: np.ndarray) -> np.ndarray:
    angle = angle.copy()
    while (above := angle > np.pi).any():
        angle[above] -= 2 * np.pi
    while (below := angle < -np.pi).any():
        angle[below] += 2 * np.pi
    return angle


class AcrobotVectorEnv(VectorEnv):
    """``num_envs`` Acrobot-v1 episodes stepped together; next-step autoreset like gymnasium's."""

    metadata: ClassVar[dict[str, Any]] = {"autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, max_episode_steps: int = 500):
        self.num_envs = num_envs
        self.max_episode_steps = max_episode_steps
        high = np.array([1.0, 1.0, 1.0, 1.0, MAX_VEL_1, MAX_VEL_2], dtype=np.float32)
        self.single_observation_space = spaces.Box(-high, high, dtype=np.float32)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.single_action_space = spaces.Discrete(3)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._generators = [seeding.np_random(None)[0] for _ in range(num_envs)]
        self.state = np.zeros((4, num_envs))
        self.steps = np.zeros(num_envs, dtype=np.int64)
        self.prev_done = np.zeros(num_envs, dtype=bool)

    def _initial_state(self, index: int) -> np.ndarray:
        # float32 like gymnasium's reset, float64 from the first step on
        return self._generators[index].uniform(RESET_LOW, RESET_HIGH, size=(4,)).astype(np.float32)

    def _observation(self) -> np.ndarray:
        theta1, theta2, dtheta1, dtheta2 = self.state
        obs = [np.cos(theta1), np.sin(theta1), np.cos(theta2), np.sin(theta2), dtheta1, dtheta2]
        return np.stack(obs, axis=1).astype(np.float32)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is not None:
            self._generators = [seeding.np_random(seed + i)[0] for i in range(self.num_envs)]
        self.state = np.stack([self._initial_state(i) for i in range(self.num_envs)], axis=1).astype(
            np.float64
        )
        self.steps[:] = 0
        self.prev_done[:] = False
        return self._observation(), {}

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        actions = np.asarray(actions)
        if actions.shape != (self.num_envs,) or not np.isin(actions, (0, 1, 2)).all():
            raise ValueError(f"expected {self.num_envs} actions in {{0, 1, 2}}, got {actions!r}")
        state = _rk4_step(self.state, TORQUES[actions])
        state[0] = _wrap(state[0])
        state[1] = _wrap(state[1])
        state[2] = np.clip(state[2], -MAX_VEL_1, MAX_VEL_1)
        state[3] = np.clip(state[3], -MAX_VEL_2, MAX_VEL_2)
        self.state = state
        self.steps += 1
        terminated = -np.cos(state[0]) - np.cos(state[1] + state[0]) > 1.0
        truncated = self.steps >= self.max_episode_steps
        reward = np.where(terminated, 0.0, -1.0)
        for index in np.flatnonzero(self.prev_done):
            self.state[:, index] = self._initial_state(index)
        self.steps[self.prev_done] = 0
        reward[self.prev_done] = 0.0
        terminated[self.prev_done] = False
        truncated[self.prev_done] = False
        self.prev_done = terminated | truncated
        return self._observation(), reward, terminated, truncated, {}
