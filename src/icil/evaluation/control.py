"""Evaluation of learnt policies: returns in suite environments and action matching on logged data.

``evaluate_policy`` runs each run's policy for ``episodes`` episodes in each named environment,
all runs in lockstep. Run ``i`` (seed ``s_i``) meets its own test environment
``suite.test_env(s_i)``, and its episodes and observation noise are seeded from ``s_i`` alone. One row per run and
environment: raw and normalized return, and the fraction of steps where the policy took the
expert's action on the raw state (the official code's "action match"). ``evaluate_act`` scores any
action function (a stable-baselines3 model, say) the same way, as the run of one seed.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from icil.data.transitions import Transitions
from icil.envs.rollout import ActFn, EpisodeGroup, GroupActFn, run_episode_groups
from icil.errors import IcilError
from icil.evaluation.metrics import action_matching
from icil.experts import load_expert
from icil.policy.trained import Policy
from icil.suites.control import ControlSuite, get_suite

DEFAULT_EPISODES = 300
EVAL_SEED_OFFSET = 10_000_000  # keeps evaluation episodes apart from the demonstrations' episodes


def evaluate_policy(
    policy: Policy,
    suite: ControlSuite,
    envs: Sequence[str] = ("train0", "test"),
    episodes: int = DEFAULT_EPISODES,
) -> pd.DataFrame:
    """Returns of each run's policy in each environment, one row per (run, environment)."""
    return _evaluate(policy.act, policy.seeds, suite, envs, episodes)


def evaluate_act(
    act: ActFn,
    suite: ControlSuite | str,
    envs: Sequence[str] = ("train0", "test"),
    episodes: int = DEFAULT_EPISODES,
    seed: int = 0,
) -> pd.DataFrame:
    """Returns of any action function, scored as ``evaluate_policy`` scores a policy of one run seeded ``seed``.

    ``act`` maps observations ``(n, obs_dim)`` (float32, the suite's layout) to integer actions
    ``(n,)``; e.g. a stable-baselines3 model's ``lambda obs: model.predict(obs, deterministic=True)[0]``.
    It meets the same episodes, observation noise and test environment as run seed ``seed`` of a
    policy, so the rows (one per environment) compare with ``evaluate_policy``'s.
    """
    chosen = get_suite(suite) if isinstance(suite, str) else suite
    if not isinstance(seed, int | np.integer) or isinstance(seed, bool) or seed < 0:
        raise IcilError(f"seed must be a non-negative integer, got {seed!r}")

    def act_for_one_run(obs: np.ndarray) -> np.ndarray:
        return _checked_actions(act(obs[0]), len(obs[0]), chosen)[None]

    return _evaluate(act_for_one_run, (int(seed),), chosen, envs, episodes)


def _checked_actions(actions: object, n: int, suite: ControlSuite) -> np.ndarray:
    """``actions`` as ``(n,)`` integers in ``0 .. n_actions - 1``, or an error saying what ``act`` returned."""
    actions = np.asarray(actions)
    if actions.shape != (n,):
        raise IcilError(
            f"the action function returned shape {actions.shape} for {n} observations; "
            f"it must return one integer action per observation, shape ({n},)"
        )
    wrong = ~np.isin(actions, np.arange(suite.n_actions))
    if wrong.any():
        raise IcilError(
            f"the action function returned action {actions[wrong][0].item()!r}; suite {suite.name} "
            f"has actions 0 to {suite.n_actions - 1}"
        )
    return actions.astype(np.int64)


def evaluation_seeds(seed: int, episodes: int = DEFAULT_EPISODES) -> list[int]:
    """The ``reset`` seeds of run ``seed``'s evaluation episodes, the same in every environment.

    ``evaluate_policy`` (``icil evaluate``) plays episode ``i`` of the run seeded ``seed`` from
    these seeds: Acrobot's and LunarLander's episode ``i`` starts where
    ``gymnasium.make("icil/Acrobot-spurious-v0", env="test", run_seed=seed).reset(seed=seeds[i])``
    does. CartPole's episodes run in gymnasium's vectorized CartPole, which draws every start from
    one generator seeded ``seeds[0]``: there only a one-episode evaluation starts where
    ``reset(seed=seeds[0])`` does. The observation noise is icil's own stream in an evaluation and
    the environment's per reset, so returns agree exactly where the policy's actions do not turn on
    that noise (always with the suite option ``noise_std=0``).
    """
    if not isinstance(seed, int | np.integer) or isinstance(seed, bool) or seed < 0:
        raise IcilError(f"seed must be a non-negative integer, got {seed!r}")
    if episodes < 1:
        raise IcilError(f"episodes must be at least 1, got {episodes}")
    first = _evaluation_streams(int(seed))[0]
    return [first + i for i in range(episodes)]


def _evaluation_streams(seed: int) -> tuple[int, int]:
    """The first episode's reset seed and the observation-noise seed of run ``seed``'s evaluation."""
    episode_seed, noise_seed = np.random.SeedSequence([seed, EVAL_SEED_OFFSET]).generate_state(2)
    return int(episode_seed % EVAL_SEED_OFFSET), int(noise_seed)


def _evaluate(
    act: GroupActFn,
    seeds: Sequence[int],
    suite: ControlSuite,
    envs: Sequence[str],
    episodes: int,
) -> pd.DataFrame:
    """Rows of ``evaluate_policy`` for ``act``, which acts for every run (seed) at once."""
    if episodes < 1:
        raise IcilError(f"episodes must be at least 1, got {episodes}")
    expert = load_expert(suite.name)
    rows = []
    for env_name in envs:
        features = [suite.env(env_name, seed) for seed in seeds]
        groups = []
        for seed, run_features in zip(seeds, features, strict=True):
            first_episode, noise_seed = _evaluation_streams(seed)
            rng = np.random.default_rng(noise_seed)
            observe = lambda states, f=run_features, rng=rng: f.observe(states, rng)  # noqa: E731
            groups.append(EpisodeGroup(first_episode, observe))
        # every run's episodes advance together: one policy call per step for all runs
        results = run_episode_groups(suite.gym_id, act, episodes, groups, reference_act=expert.act)
        for run, (seed, result) in enumerate(zip(seeds, results, strict=True)):
            rows.append(
                {
                    "run": run,
                    "seed": seed,
                    "env": env_name,
                    "episodes": episodes,
                    "return": float(result.returns.mean()),
                    "return_std": float(result.returns.std()),
                    "normalized_return": float(suite.normalize(result.returns.mean())),
                    "action_match": float(result.action_match.mean()),
                    "factors": features[run].factors.round(6).tolist(),
                }
            )
    return pd.DataFrame(rows)


def action_match_table(
    policy: Policy, transitions: Transitions, runs: Sequence[int] | None = None
) -> pd.DataFrame:
    """ACC, AUC and APR of each run's policy (or of ``runs``) against the logged actions, per environment."""
    rows = []
    for index, env_name in enumerate(transitions.env_names):
        part = transitions.for_env(index)
        if len(part) == 0:
            continue
        logits = policy.logits(part.obs)
        probabilities = np.exp(logits - logits.max(axis=-1, keepdims=True))
        probabilities /= probabilities.sum(axis=-1, keepdims=True)
        for run in range(policy.n_runs) if runs is None else runs:
            scores = action_matching(part.actions, probabilities[run])
            rows.append({"run": run, "seed": policy.seeds[run], "env": env_name, **scores})
    return pd.DataFrame(rows)


def summarize(
    rows: pd.DataFrame, by: Sequence[str] = ("env",), value: str = "normalized_return"
) -> pd.DataFrame:
    """Mean, standard deviation and standard error over runs."""
    grouped = rows.groupby(list(by), sort=False)[value]
    table = grouped.agg(["mean", "std", "count"]).reset_index()
    table["sem"] = table["std"] / np.sqrt(table["count"])
    return table
