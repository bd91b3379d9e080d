"""The held-out split of a model selection's training environments, and the scores read on it.

Each run holds out a fraction of its trajectories from each training environment, the same for
every method; a config is scored by its action log-likelihood and accuracy there, and each run
keeps its best config (``pick``). No test environment is read.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from icil.data.transitions import Transitions
from icil.errors import IcilError

if TYPE_CHECKING:
    from icil.policy.trained import Policy


# --------------------------------------------------------------------------- the held-out split


def split_holdout(data: Transitions, fraction: float, seed: Sequence[int]) -> tuple[Transitions, Transitions]:
    """(training, held-out) transitions of one run: from each environment, ``round(fraction * n)``
    of its ``n`` trajectories (at least one, and at least one left to train on), drawn by episode
    id with ``seed`` and the environment's index, so the split is the same for every method.

    An environment with a single trajectory (N = 1) cannot lose a whole one: the last
    ``ceil(fraction * T)`` of its ``T`` transitions (by timestep) are held out instead.
    """
    held = np.zeros(len(data), dtype=bool)
    for env, name in enumerate(data.env_names):
        rows = np.flatnonzero(data.env_ids == env)
        episodes = np.unique(data.episode_ids[rows])
        if len(episodes) >= 2:
            count = min(len(episodes) - 1, max(1, math.floor(fraction * len(episodes) + 0.5)))
            rng = np.random.default_rng(np.random.SeedSequence([*seed, env]))
            chosen = rng.choice(episodes, size=count, replace=False)
            held[rows[np.isin(data.episode_ids[rows], chosen)]] = True
        elif len(rows) >= 2:
            order = rows[np.argsort(data.timesteps[rows], kind="stable")]
            held[order[-min(len(rows) - 1, max(1, math.ceil(fraction * len(rows)))) :]] = True
        elif len(rows) == 1:
            raise IcilError(
                f"{data.source}: environment {name} has a single transition; nothing can be held out"
            )
    return data.select(~held), data.select(held)


# --------------------------------------------------------------------------- scores


def action_scores(policy: Policy, datasets: Sequence[Transitions]) -> tuple[np.ndarray, np.ndarray]:
    """Per run ``i``: the mean log pi(a | x) and the accuracy of run ``i``'s policy on ``datasets[i]``,
    each the mean over an environment's transitions, averaged over the environments that have some.

    The runs' datasets are padded to one length, so the logits are one call (and one compile).
    """
    length = max(len(d) for d in datasets)
    obs = np.zeros((len(datasets), length, policy.method.spec.obs_dim), np.float32)
    for run, data in enumerate(datasets):
        obs[run, : len(data)] = data.obs
    logits = policy.logits(obs).astype(np.float64)
    top = logits.max(axis=-1, keepdims=True)
    log_probs = logits - top - np.log(np.exp(logits - top).sum(axis=-1, keepdims=True))
    loglik, accuracy = np.zeros(len(datasets)), np.zeros(len(datasets))
    for run, data in enumerate(datasets):
        rows = np.arange(len(data))
        taken = log_probs[run, rows, data.actions]
        correct = logits[run, rows].argmax(axis=-1) == data.actions
        envs = [e for e in range(data.n_envs) if (data.env_ids == e).any()]
        loglik[run] = np.mean([taken[data.env_ids == e].mean() for e in envs])
        accuracy[run] = np.mean([correct[data.env_ids == e].mean() for e in envs])
    return loglik, accuracy


def pick(scores: np.ndarray) -> np.ndarray:
    """Per run (column), the config (row) with the highest score; ties and NaN (a diverged
    config) go to the lowest config index, and a NaN is never preferred to a number."""
    filled = np.where(np.isfinite(scores), scores, -np.inf)
    return filled.argmax(axis=0)  # argmax returns the first of equal maxima
