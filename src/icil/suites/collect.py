"""Expert demonstrations in a suite's training environments, as ``Transitions``.

The expert acts on the raw state; each training environment records its own observation of it
(spurious features, noise, identifier). Transitions are ``(x_t, a_t, x_{t+stride})``, with the
reward collected over those ``stride`` steps and whether the episode ended there by termination or
by the time limit (truncation). The same seed gives the same dataset: episode seeds and observation
noise come from ``SeedSequence([seed, env])``.
"""

from __future__ import annotations

import importlib.metadata
from pathlib import Path
from typing import Any

import numpy as np

from icil.data.store import save_dataset
from icil.data.transitions import Transitions
from icil.envs.rollout import ActFn, Trajectory, record_episodes
from icil.envs.spurious import SpuriousFeatures
from icil.errors import IcilError
from icil.experts import load_expert
from icil.suites.control import ControlSuite

EPISODE_SEED_SPACING = 1_000_000


def collect(suite: ControlSuite, n_traj: int, seed: int, expert: ActFn | None = None) -> Transitions:
    """``n_traj`` expert trajectories from each training environment of ``suite``."""
    act = expert if expert is not None else load_expert(suite.name).act
    envs = suite.train_envs()
    parts = []
    for index, env in enumerate(envs):
        sequence = np.random.SeedSequence([seed, index])
        episode_seed, noise_seed = sequence.generate_state(2)
        trajectories = record_episodes(suite.gym_id, act, n_traj, int(episode_seed % EPISODE_SEED_SPACING))
        rng = np.random.default_rng(noise_seed)
        parts.append(_transitions(trajectories, env, index, suite, rng, [e.name for e in envs]))
    return Transitions.concatenate(parts)


def _transitions(
    trajectories: list[Trajectory],
    env: SpuriousFeatures,
    env_index: int,
    suite: ControlSuite,
    rng: np.random.Generator,
    env_names: list[str],
) -> Transitions:
    stride = suite.stride
    columns: dict[str, list[np.ndarray]] = {
        k: [] for k in ("obs", "actions", "next_obs", "terminated", "truncated", "rewards", "t", "episode")
    }
    for episode, trajectory in enumerate(trajectories):
        observations = env.observe(trajectory.states, rng)
        length = trajectory.length
        if suite.protocol == "official":
            # Official buffer: every stride-th step of range(T - stride - 1); never a terminal.
            starts = np.arange(0, max(length - stride - 1, 0), suite.subsample)
        else:
            starts = np.arange(0, max(length - stride + 1, 0))
        ends = starts + stride
        columns["obs"].append(observations[starts])
        columns["actions"].append(trajectory.actions[starts])
        columns["next_obs"].append(observations[ends])
        columns["terminated"].append((ends == length) & trajectory.terminated)
        columns["truncated"].append((ends == length) & trajectory.truncated)
        columns["rewards"].append(_stride_rewards(trajectory.rewards, starts, stride))
        columns["t"].append(starts)
        columns["episode"].append(np.full(len(starts), episode))
    n = sum(len(a) for a in columns["actions"])
    return Transitions(
        obs=np.concatenate(columns["obs"]),
        actions=np.concatenate(columns["actions"]),
        next_obs=np.concatenate(columns["next_obs"]),
        terminated=np.concatenate(columns["terminated"]),
        truncated=np.concatenate(columns["truncated"]),
        rewards=np.concatenate(columns["rewards"]),
        env_ids=np.full(n, env_index),
        episode_ids=np.concatenate(columns["episode"]),
        timesteps=np.concatenate(columns["t"]),
        env_names=tuple(env_names),
        n_actions=suite.n_actions,
    )


def _stride_rewards(rewards: np.ndarray, starts: np.ndarray, stride: int) -> np.ndarray:
    """The reward summed over steps ``start .. start + stride - 1`` for each start (exact for stride 1)."""
    if len(starts) == 0:  # an episode shorter than the stride: no window, no transition
        return np.zeros(0)
    return np.lib.stride_tricks.sliding_window_view(rewards, stride).sum(axis=1)[starts]


def collect_dataset(suite: ControlSuite, n_traj: int, seed: int) -> tuple[Transitions, dict[str, Any]]:
    """``collect``'s transitions with the manifest ``collect_to_dir`` saves beside them (suite,
    environments, expert, ``n_traj``, seed, package versions); refused where the suite's stride
    leaves an environment without transitions."""
    transitions = collect(suite, n_traj, seed)
    empty = [
        name for name, count in zip(transitions.env_names, transitions.env_counts(), strict=True) if not count
    ]
    if empty:  # refused before anything is written (a dataset without rows does not load)
        raise IcilError(
            f"suite {suite.name}: stride {suite.stride} (--stride) leaves no transition in environment(s) "
            f"{', '.join(empty)}: each of its {n_traj} episode(s) is shorter than that; use a smaller --stride"
        )
    expert = load_expert(suite.name)
    manifest = {
        "suite": suite.to_json(),
        "environments": {env.name: env.to_json() for env in suite.train_envs()},
        "expert": {
            "task": suite.name,
            **{k: expert.metadata.get(k) for k in ("algo", "mean_return", "gym_id")},
        },
        "n_traj": n_traj,
        "seed": seed,
        "versions": package_versions(),
    }
    return transitions, manifest


def collect_to_dir(suite: ControlSuite, n_traj: int, seed: int, out: Path) -> Path:
    """Collect and save a dataset directory with its manifest."""
    return save_dataset(out, *collect_dataset(suite, n_traj, seed))


def package_versions() -> dict[str, str]:
    names = ("icil", "jax", "flax", "optax", "numpy", "gymnasium")
    return {name: importlib.metadata.version(name) for name in names}
