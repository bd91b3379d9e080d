"""Vectorized episode rollouts on the raw gymnasium tasks.

Every episode runs in its own sub-environment, all in one vector environment, so a batch of
policies (one per seed) and hundreds of episodes advance with one batched action call per step.
The observation shown to the policy can be transformed (spurious features) while a reference
policy (the expert) keeps acting on the raw state, which gives the official "action match".
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from icil.envs.acrobot import AcrobotVectorEnv
from icil.envs.box2d import require_box2d
from icil.envs.pool import EnvBank

ActFn = Callable[[np.ndarray], np.ndarray]
"""Maps a batch of observations ``(n, d)`` to integer actions ``(n,)``."""

ObserveFn = Callable[[np.ndarray], np.ndarray]
"""Maps a batch of raw states ``(n, d_raw)`` to the observations the policy sees."""


@dataclass(frozen=True)
class RolloutResult:
    """Per-episode returns and lengths, and the fraction of steps matching a reference policy."""

    returns: np.ndarray
    lengths: np.ndarray
    action_match: np.ndarray | None


NATIVE_VECTOR_ENVS: dict[str, Callable[[int], gym.vector.VectorEnv]] = {"Acrobot-v1": AcrobotVectorEnv}
"""Tasks gymnasium does not vectorize natively but icil does (same dynamics, same seeding)."""


def native_vector_env(gym_id: str, num_envs: int) -> gym.vector.VectorEnv | None:
    """``num_envs`` copies of ``gym_id`` in one natively vectorized environment; None if there is none."""
    if gym_id in NATIVE_VECTOR_ENVS:
        return NATIVE_VECTOR_ENVS[gym_id](num_envs)
    if gym.spec(gym_id).vector_entry_point:
        return gym.make_vec(gym_id, num_envs=num_envs, vectorization_mode="vector_entry_point")
    return None


class _GroupedEpisodes:
    """``count`` episodes for each of several groups, one sub-environment per episode.

    Vectorized tasks get one vector environment per group, stepped whole (cheap). The others
    (Box2D) are separate environments in one ``EnvBank`` spread over the cores, and only running
    episodes are stepped, so short episodes cost no more than their length. Episode ``i`` of a group
    seeded ``s`` is seeded ``s + i`` either way.
    """

    def __init__(self, gym_id: str, count: int, n_groups: int) -> None:
        self.count = count
        first = native_vector_env(gym_id, count)
        if first is not None:
            self.vector_envs = [first] + [native_vector_env(gym_id, count) for _ in range(n_groups - 1)]
            self.bank = None
        else:
            self.vector_envs = []
            self.bank = EnvBank(gym_id, n_groups * count)

    def reset(self, seeds: Sequence[int]) -> np.ndarray:
        """States ``(groups, count, d)``; group ``g``'s episodes seeded ``seeds[g], seeds[g] + 1, ...``."""
        if self.bank is None:
            return np.stack(
                [env.reset(seed=seed)[0] for env, seed in zip(self.vector_envs, seeds, strict=True)]
            )
        episode_seeds = (np.asarray(seeds)[:, None] + np.arange(self.count)).ravel()
        return self.bank.reset(episode_seeds).reshape(len(seeds), self.count, -1)

    def step(
        self, states: np.ndarray, actions: np.ndarray, running: np.ndarray, active: np.ndarray
    ) -> tuple[np.ndarray, ...]:
        """States, rewards, terminated, truncated ``(groups, count, ...)``; only ``active`` groups move."""
        if self.bank is not None:
            flat = self.bank.step(actions.reshape(-1), running.reshape(-1))
            return tuple(part.reshape(*running.shape, *part.shape[1:]) for part in flat)
        states = states.copy()
        rewards = np.zeros(running.shape)
        terminated = np.zeros(running.shape, dtype=bool)
        truncated = np.zeros(running.shape, dtype=bool)
        for g in active:
            states[g], rewards[g], terminated[g], truncated[g] = self.vector_envs[g].step(actions[g])[:4]
        return states, rewards, terminated, truncated

    def close(self) -> None:
        for env in [*self.vector_envs, *([self.bank] if self.bank is not None else [])]:
            env.close()


def run_episodes(
    gym_id: str,
    act: ActFn,
    n_episodes: int,
    seed: int,
    observe: ObserveFn | None = None,
    reference_act: ActFn | None = None,
    max_parallel: int = 1000,
) -> RolloutResult:
    """Run ``n_episodes`` episodes of ``gym_id`` with ``act`` and return their returns.

    Episodes are seeded ``seed, seed + 1, ...`` so the same seed gives the same episodes.
    ``act`` receives ``observe(raw_states)`` (or the raw states when ``observe`` is None).
    """
    (result,) = run_episode_groups(
        gym_id,
        lambda obs: np.asarray(act(obs[0]))[None],
        n_episodes,
        [EpisodeGroup(seed, observe)],
        reference_act,
        max_parallel,
    )
    return result


@dataclass(frozen=True)
class EpisodeGroup:
    """Episodes seeded ``seed, seed + 1, ...``, seen through their own ``observe``."""

    seed: int
    observe: ObserveFn | None = None


GroupActFn = Callable[[np.ndarray], np.ndarray]
"""Maps observations ``(groups, n, d)`` to integer actions ``(groups, n)``."""


def run_episode_groups(
    gym_id: str,
    act: GroupActFn,
    n_episodes: int,
    groups: Sequence[EpisodeGroup],
    reference_act: ActFn | None = None,
    max_parallel: int = 1000,
) -> list[RolloutResult]:
    """``n_episodes`` episodes for each group, all groups stepped in lockstep.

    One ``act`` call per step serves every group (a policy with one set of weights per run, say),
    and each group's episodes are the same as if it had been run alone.
    """
    parts: list[list[RolloutResult]] = [[] for _ in groups]
    for start in range(0, n_episodes, max_parallel):
        count = min(max_parallel, n_episodes - start)
        results = _run_lockstep(gym_id, act, count, start, groups, reference_act)
        for part, result in zip(parts, results, strict=True):
            part.append(result)
    return [
        RolloutResult(
            returns=np.concatenate([r.returns for r in part]),
            lengths=np.concatenate([r.lengths for r in part]),
            action_match=None if reference_act is None else np.concatenate([r.action_match for r in part]),
        )
        for part in parts
    ]


def _run_lockstep(
    gym_id: str,
    act: GroupActFn,
    count: int,
    offset: int,
    groups: Sequence[EpisodeGroup],
    reference_act: ActFn | None,
) -> list[RolloutResult]:
    episodes = _GroupedEpisodes(gym_id, count, len(groups))
    try:
        states = episodes.reset([g.seed + offset for g in groups])
        obs = np.stack([g.observe(s) if g.observe else s for g, s in zip(groups, states, strict=True)])
        shape = (len(groups), count)
        returns = np.zeros(shape, dtype=np.float64)
        lengths = np.zeros(shape, dtype=np.int64)
        matched = np.zeros(shape, dtype=np.int64)
        running = np.ones(shape, dtype=bool)
        while running.any():
            actions = np.asarray(act(obs)).astype(np.int64)
            active = np.flatnonzero(running.any(axis=1))
            if reference_act is not None:
                expert = np.asarray(reference_act(states[active].reshape(-1, states.shape[-1])))
                matched[active] += running[active] & (expert.reshape(len(active), count) == actions[active])
            states, rewards, terminated, truncated = episodes.step(states, actions, running, active)
            for g in active:
                returns[g] += np.where(running[g], rewards[g], 0.0)
                lengths[g] += running[g]
                # With next-step autoreset a finished sub-environment restarts on the following
                # step; masking keeps every sub-environment to exactly one episode.
                running[g] &= ~(terminated[g] | truncated[g])
                if running[g].any():
                    observe = groups[g].observe
                    obs[g] = observe(states[g]) if observe is not None else states[g]
    finally:
        episodes.close()
    match = matched / np.maximum(lengths, 1)
    return [
        RolloutResult(returns[g], lengths[g], match[g] if reference_act is not None else None)
        for g in range(len(groups))
    ]


def random_policy(n_actions: int, seed: int) -> ActFn:
    """A uniformly random policy with its own seeded generator."""
    rng = np.random.default_rng(seed)
    return lambda obs: rng.integers(0, n_actions, size=len(obs))


@dataclass(frozen=True)
class Trajectory:
    """One episode: raw states ``(T + 1, d)`` (the last is the final state), actions and rewards ``(T,)``.

    ``terminated``: the final state is terminal; ``truncated``: the episode was cut by the time limit.
    """

    states: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminated: bool
    truncated: bool

    @property
    def length(self) -> int:
        return len(self.actions)


def record_episodes(gym_id: str, act: ActFn, n_episodes: int, seed: int) -> list[Trajectory]:
    """Record ``n_episodes`` episodes of ``act`` on the raw task, episode ``i`` seeded ``seed + i``.

    Sub-environments are seeded one by one, so the first ``n`` episodes are the same whatever
    ``n_episodes`` is (a dataset of 5 trajectories is the first 5 of the one of 10).
    """
    require_box2d(gym_id)
    env = gym.make_vec(gym_id, num_envs=n_episodes, vectorization_mode="sync")
    try:
        states, _ = env.reset(seed=seed)
        history_states = [[s] for s in states]
        history_actions: list[list[int]] = [[] for _ in range(n_episodes)]
        history_rewards: list[list[float]] = [[] for _ in range(n_episodes)]
        terminated_at = np.zeros(n_episodes, dtype=bool)
        truncated_at = np.zeros(n_episodes, dtype=bool)
        running = np.ones(n_episodes, dtype=bool)
        while running.any():
            actions = np.asarray(act(states)).astype(np.int64)
            next_states, rewards, terminated, truncated, _ = env.step(actions)
            for i in np.flatnonzero(running):
                history_actions[i].append(int(actions[i]))
                history_rewards[i].append(float(rewards[i]))
                history_states[i].append(next_states[i])
            terminated_at |= running & terminated
            truncated_at |= running & truncated
            running &= ~(terminated | truncated)
            states = next_states
    finally:
        env.close()
    return [
        Trajectory(
            np.asarray(s, dtype=np.float64),
            np.asarray(a, dtype=np.int64),
            np.asarray(r, dtype=np.float64),
            bool(term),
            bool(trunc),
        )
        for s, a, r, term, trunc in zip(
            history_states, history_actions, history_rewards, terminated_at, truncated_at, strict=True
        )
    ]
