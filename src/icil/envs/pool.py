"""Separate environments (tasks gymnasium cannot vectorize, such as Box2D) stepped over every core.

An ``EnvBank`` holds one environment per episode. With one process it steps them here; with
``workers`` processes, environment ``k`` is in share ``k % workers``: share 0 is stepped in this
process while ``workers - 1`` worker processes step the others, each sent its share's actions and
gathered for its states. A worker steps exactly the calls the
in-process bank would, so the episodes and returns are the same whatever the number of workers.
Workers are started once and reused until the process exits.
"""

from __future__ import annotations

import atexit
from collections.abc import Sequence

import gymnasium as gym
import numpy as np

from icil.envs.box2d import require_box2d
from icil.runtime.backend import available_cores
from icil.runtime.workers import WorkerProcess, serve

Step = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
"""States, rewards, terminated, truncated of every environment of a bank (or of one worker's share)."""


BOOKKEEPING_WRAPPERS = (gym.wrappers.TimeLimit, gym.wrappers.OrderEnforcing, gym.wrappers.PassiveEnvChecker)
"""The wrappers ``gym.make`` adds that change no state, reward or termination, only checks and the step limit."""


class IntDiscrete(gym.spaces.Discrete):
    """A ``Discrete`` space whose membership test takes a Python int without NumPy.

    LunarLander checks every action against its space; gymnasium's check turns an int into a NumPy
    scalar and looks up its dtype's limits, about 2.5 us a step, a few percent of the step.
    """

    def contains(self, x: object) -> bool:
        if type(x) is int:
            return int(self.start) <= x < int(self.start) + int(self.n)
        return super().contains(x)


def bare_env(gym_id: str) -> tuple[gym.Env, int | None]:
    """``gym.make(gym_id)`` without its bookkeeping wrappers, and the step limit its ``TimeLimit`` set.

    The wrappers cost about a tenth of a LunarLander step in Python; the bank counts the steps
    itself, so the episodes are the same. An environment with any other wrapper is kept whole.
    A ``Discrete`` action space becomes the same ``IntDiscrete`` space.
    """
    env = gym.make(gym_id)
    layer, limit = env, None
    while isinstance(layer, gym.Wrapper):
        if not isinstance(layer, BOOKKEEPING_WRAPPERS):
            return env, None
        if isinstance(layer, gym.wrappers.TimeLimit):
            limit = layer._max_episode_steps
        layer = layer.env
    space = layer.action_space
    if type(space) is gym.spaces.Discrete:
        layer.action_space = IntDiscrete(int(space.n), start=int(space.start), dtype=space.dtype)
    return layer, limit


class _Envs:
    """Environments stepped one by one, only while their episode runs."""

    def __init__(self, gym_id: str, count: int) -> None:
        made = [bare_env(gym_id) for _ in range(count)]
        self.envs = [env for env, _ in made]
        self.limit = made[0][1] if made else None
        self.steps = np.zeros(count, dtype=np.int64)
        self.states: np.ndarray | None = None

    def reset(self, seeds: Sequence[int]) -> np.ndarray:
        self.states = np.stack([env.reset(seed=int(s))[0] for env, s in zip(self.envs, seeds, strict=True)])
        self.steps[:] = 0
        return self.states

    def step(self, actions: np.ndarray, running: np.ndarray) -> Step:
        """Finished environments are not stepped and keep their last state."""
        rewards = np.zeros(len(self.envs))
        terminated = np.zeros(len(self.envs), dtype=bool)
        truncated = np.zeros(len(self.envs), dtype=bool)
        actions = actions.tolist()  # Python ints, which IntDiscrete checks without NumPy
        moving = np.flatnonzero(running)
        if len(moving):  # gathered, then written once: a row write per step costs more than the step's Python
            steps = [self.envs[i].step(actions[i]) for i in moving.tolist()]
            self.states[moving] = np.stack([step[0] for step in steps])
            rewards[moving], terminated[moving], truncated[moving] = zip(
                *(step[1:4] for step in steps), strict=True
            )
        if self.limit is not None:
            self.steps += running
            truncated |= running & (self.steps >= self.limit)
        return self.states, rewards, terminated, truncated

    def close(self) -> None:
        for env in self.envs:
            env.close()


class _WorkerEnvs:
    """A worker's side: its share of a bank's environments, remade on each ``make``."""

    def __init__(self) -> None:
        self.envs: _Envs | None = None

    def __call__(self, message: tuple) -> object:
        command, *payload = message
        if command == "make":
            self.close()
            self.envs = _Envs(*payload)
            return None
        return self.envs.reset(*payload) if command == "reset" else self.envs.step(*payload)

    def close(self) -> None:
        if self.envs is not None:
            self.envs.close()
            self.envs = None


class _Workers:
    """Persistent environment workers (``python -m icil.envs.pool``) and this process's own share.

    Share 0 is stepped here while the workers step theirs, so this process is not idle and the
    bank uses ``len(processes) + 1`` cores.
    """

    def __init__(self, count: int) -> None:
        self.processes = [WorkerProcess("icil.envs.pool") for _ in range(count)]
        self.here = _WorkerEnvs()

    def call(self, messages: Sequence[tuple]) -> list:
        """Answer message ``i`` in share ``i``: the workers' all at once, share 0 here meanwhile."""
        for worker, message in zip(self.processes, messages[1:], strict=True):
            worker.send(message)
        return [self.here(messages[0]), *(worker.recv() for worker in self.processes)]

    def stop(self) -> None:
        self.here.close()
        for worker in self.processes:
            worker.stop()


_POOL: _Workers | None = None


def _workers(count: int) -> _Workers:
    """The shared workers (``count`` processes besides this one), (re)started when the count changes."""
    global _POOL
    if _POOL is None or len(_POOL.processes) != count:
        if _POOL is not None:
            _POOL.stop()
        _POOL = _Workers(count)
    return _POOL


@atexit.register
def _stop_workers() -> None:
    if _POOL is not None:
        _POOL.stop()


class EnvBank:
    """``count`` separate environments of ``gym_id``, stepped over ``workers`` processes, this one included."""

    def __init__(self, gym_id: str, count: int, workers: int | None = None) -> None:
        require_box2d(gym_id)  # a missing Box2D is one error here, not one per worker
        workers = min(available_cores() if workers is None else workers, count)
        self.count = count
        self.local = _Envs(gym_id, count) if workers <= 1 else None
        if self.local is None:
            self.pool = _workers(workers - 1)
            self.shares = [np.arange(w, count, workers) for w in range(workers)]
            self.pool.call([("make", gym_id, len(share)) for share in self.shares])

    def reset(self, seeds: Sequence[int]) -> np.ndarray:
        seeds = np.asarray(seeds)
        if self.local is not None:
            return self.local.reset(seeds)
        parts = self.pool.call([("reset", seeds[share].tolist()) for share in self.shares])
        return self._gather(parts)

    def step(self, actions: np.ndarray, running: np.ndarray) -> Step:
        if self.local is not None:
            return self.local.step(actions, running)
        parts = self.pool.call([("step", actions[share], running[share]) for share in self.shares])
        return tuple(self._gather([part[i] for part in parts]) for i in range(4))

    def _gather(self, parts: Sequence[np.ndarray]) -> np.ndarray:
        whole = np.empty((self.count, *parts[0].shape[1:]), dtype=parts[0].dtype)
        for share, part in zip(self.shares, parts, strict=True):
            whole[share] = part
        return whole

    def close(self) -> None:
        if self.local is not None:
            self.local.close()
        else:
            self.pool.here.close()


if __name__ == "__main__":
    serve(_WorkerEnvs())
