"""Aggregate scores with interval estimates, following rliable (Agarwal et al., "Deep Reinforcement
Learning at the Edge of the Statistical Precipice", NeurIPS 2021).

Scores are given per *task* (a stratum: in a report, one N or one k): a sequence of 1-D arrays, one
array of run scores per task (tasks may hold different numbers of runs), or rliable's matrix of
shape (runs, tasks), whose columns are the tasks.

Definitions:

- **IQM** (interquartile mean): the mean of the middle 50% of every task's scores pooled, as
  rliable's ``aggregate_iqm``: ``scipy.stats.trim_mean(scores, 0.25)``, which cuts
  ``floor(n / 4)`` of the n scores from each end.
- **mean**: the mean over tasks of each task's mean score (rliable's ``aggregate_mean``).
- **probability of improvement** P(X > Y): in each task, the probability that a run of X scores
  higher than a run of Y, ties counting one half (the Mann-Whitney U statistic over n_x n_y), averaged
  over tasks (rliable's ``probability_of_improvement``).
- **performance profile**: at each threshold tau, the fraction of runs scoring above tau (in each
  task, averaged over tasks; rliable's run-score distribution).
- **stratified bootstrap**: a resample draws, in each task independently, as many runs as the task
  has, with replacement (rliable's ``StratifiedBootstrap``); for the probability of improvement X's
  and Y's runs are drawn independently of each other (``StratifiedIndependentBootstrap``). The
  interval is the percentile interval of the statistic over the resamples (95% unless told).

The point estimates are rliable's own functions (``rliable.metrics``). The bootstrap is icil's:
rliable's ``rliable.library`` does not work with the versions here (arch >= 8, which pandas 3 needs,
rejects the ``random_state`` argument rliable passes it; arch 7.2 does not import with pandas 3),
and its bootstrap draws from NumPy's global random state, so two reports would differ. Here every
interval draws from its own ``numpy.random.Generator`` seeded with ``seed``: a report is the same
byte for byte every time, whatever else ran before it. The resamples are evaluated in one batch
(the same formulas, vectorized over resamples; the tests check them against rliable's).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.stats
from rliable import metrics

REPS = 2000
"""Bootstrap resamples per interval."""
SEED = 0
"""The seed of every interval's generator (a fixed seed: reports are reproducible)."""
CONFIDENCE = 0.95

Scores = np.ndarray | Sequence[np.ndarray]
"""A (runs, tasks) matrix, or one 1-D array of run scores per task."""


@dataclass(frozen=True)
class Interval:
    """A point estimate and its bootstrap percentile interval [low, high]."""

    point: float
    low: float
    high: float

    def side_of(self, value: float) -> int:
        """+1 where the interval lies entirely above ``value``, -1 entirely below, 0 if it holds it."""
        if self.low > value:
            return 1
        if self.high < value:
            return -1
        return 0


@dataclass(frozen=True)
class Profile:
    """A performance profile: at each ``taus[i]``, ``fraction[i]`` of runs score above it, with the
    bootstrap band [``low[i]``, ``high[i]``]."""

    taus: np.ndarray
    fraction: np.ndarray
    low: np.ndarray
    high: np.ndarray


def _columns(scores: Scores) -> list[np.ndarray]:
    if isinstance(scores, np.ndarray) and scores.ndim == 2:
        scores = list(scores.T)
    return [np.asarray(task, dtype=float).ravel() for task in scores]


def as_tasks(scores: Scores) -> list[np.ndarray]:
    """``scores`` as one float array of run scores per task (a matrix's columns); empty tasks are
    dropped, and no score at all is an error."""
    tasks = [task for task in _columns(scores) if task.size]
    if not tasks:
        raise ValueError("no scores: every task is empty")
    return tasks


def iqm(scores: Scores) -> float:
    """The interquartile mean of all tasks' scores pooled (rliable's ``aggregate_iqm``)."""
    return float(metrics.aggregate_iqm(np.concatenate(as_tasks(scores))))


def mean(scores: Scores) -> float:
    """The mean over tasks of the task means (rliable's ``aggregate_mean``)."""
    return float(np.mean([metrics.aggregate_mean(task[:, None]) for task in as_tasks(scores)]))


def probability_of_improvement(scores_x: Scores, scores_y: Scores) -> float:
    """P(X > Y) averaged over tasks (rliable's ``probability_of_improvement``, one task at a time so
    that X and Y may have different numbers of runs in each task); tasks are paired by position."""
    x, y = _paired_tasks(scores_x, scores_y)
    return float(
        np.mean(
            [metrics.probability_of_improvement(a[:, None], b[:, None]) for a, b in zip(x, y, strict=True)]
        )
    )


def stratified_resamples(
    tasks: Sequence[np.ndarray], reps: int, rng: np.random.Generator
) -> list[np.ndarray]:
    """``reps`` stratified bootstrap resamples: per task an array (reps, runs) of its runs drawn with
    replacement, independently in each task."""
    return [task[rng.integers(0, task.size, size=(reps, task.size))] for task in tasks]


def _batched_iqm(samples: Sequence[np.ndarray]) -> np.ndarray:
    return scipy.stats.trim_mean(np.concatenate(samples, axis=1), 0.25, axis=1)


def _batched_mean(samples: Sequence[np.ndarray]) -> np.ndarray:
    return np.mean([sample.mean(axis=1) for sample in samples], axis=0)


AGGREGATES: dict[str, tuple[Callable[[Scores], float], Callable[[Sequence[np.ndarray]], np.ndarray]]] = {
    "iqm": (iqm, _batched_iqm),
    "mean": (mean, _batched_mean),
}
"""Each aggregate's point estimate and its batched form (one value per resample)."""


def _percentiles(values: np.ndarray, confidence: float) -> tuple[float, float]:
    tail = 100 * (1 - confidence) / 2
    low, high = np.percentile(values, [tail, 100 - tail])
    return float(low), float(high)


def interval_estimate(
    scores: Scores, aggregate: str = "iqm", reps: int = REPS, seed: int = SEED, confidence: float = CONFIDENCE
) -> Interval:
    """``aggregate`` (a name in ``AGGREGATES``) of ``scores`` and its stratified-bootstrap percentile
    interval; one task is a plain bootstrap over runs."""
    point, batched = AGGREGATES[aggregate]
    tasks = as_tasks(scores)
    values = batched(stratified_resamples(tasks, reps, np.random.default_rng(seed)))
    return Interval(point(tasks), *_percentiles(values, confidence))


def _paired_tasks(scores_x: Scores, scores_y: Scores) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The tasks of X and Y paired by position, keeping the pairs where both have runs."""
    x, y = _columns(scores_x), _columns(scores_y)
    if len(x) != len(y):
        raise ValueError(f"X has {len(x)} tasks and Y {len(y)}: tasks must pair up")
    pairs = [(a, b) for a, b in zip(x, y, strict=True) if a.size and b.size]
    if not pairs:
        raise ValueError("no task where both X and Y have scores")
    return [a for a, _ in pairs], [b for _, b in pairs]


def _batched_improvement(xs: Sequence[np.ndarray], ys: Sequence[np.ndarray]) -> np.ndarray:
    """P(X > Y) of each resample: per task the share of (x run, y run) pairs with x > y, ties one
    half, averaged over tasks."""
    per_task = [
        (x[:, :, None] > y[:, None, :]).mean(axis=(1, 2))
        + 0.5 * (x[:, :, None] == y[:, None, :]).mean(axis=(1, 2))
        for x, y in zip(xs, ys, strict=True)
    ]
    return np.mean(per_task, axis=0)


def improvement_interval(
    scores_x: Scores, scores_y: Scores, reps: int = REPS, seed: int = SEED, confidence: float = CONFIDENCE
) -> Interval:
    """P(X > Y) and its percentile interval, X's and Y's runs resampled independently within each
    task (rliable's ``StratifiedIndependentBootstrap``)."""
    x, y = _paired_tasks(scores_x, scores_y)
    rng = np.random.default_rng(seed)
    values = _batched_improvement(stratified_resamples(x, reps, rng), stratified_resamples(y, reps, rng))
    return Interval(probability_of_improvement(x, y), *_percentiles(values, confidence))


def profile_taus(scores: Sequence[Scores], points: int = 101) -> np.ndarray:
    """A threshold grid for the profiles of ``scores`` (one entry per method): from
    min(0, lowest score) to max(1, highest score), ``points`` thresholds."""
    pooled = np.concatenate([np.concatenate(as_tasks(s)) for s in scores])
    return np.linspace(min(0.0, pooled.min()), max(1.0, pooled.max()), points)


def _batched_fraction_above(samples: Sequence[np.ndarray], taus: np.ndarray) -> np.ndarray:
    """(resamples, thresholds): the fraction of runs above each threshold, averaged over tasks."""
    return np.mean([(sample[:, :, None] > taus).mean(axis=1) for sample in samples], axis=0)


def performance_profile(
    scores: Scores, taus: np.ndarray, reps: int = REPS, seed: int = SEED, confidence: float = CONFIDENCE
) -> Profile:
    """The fraction of runs with score > tau at each of ``taus``, with stratified-bootstrap
    percentile bands."""
    tasks = as_tasks(scores)
    taus = np.asarray(taus, dtype=float)
    fraction = _batched_fraction_above([task[None, :] for task in tasks], taus)[0]
    values = _batched_fraction_above(stratified_resamples(tasks, reps, np.random.default_rng(seed)), taus)
    tail = 100 * (1 - confidence) / 2
    low, high = np.percentile(values, [tail, 100 - tail], axis=0)
    return Profile(taus, fraction, low, high)
