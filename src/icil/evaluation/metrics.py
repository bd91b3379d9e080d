"""Action-matching metrics against logged actions: ACC, AUC and APR (average precision), with
bootstrap confidence intervals.

The numbers are scikit-learn's (``tests/test_metrics_sklearn.py`` compares them case by case),
computed here in numpy so that a thousand bootstrap replicates cost one vectorised pass:

- ACC is ``accuracy_score(actions, probabilities.argmax(1))`` (a tie in probabilities goes to the
  lower action, as ``argmax`` does).
- Two actions: AUC and APR score P(action 1) against "action 1 was taken", as
  ``roc_auc_score(actions, p1)`` and ``average_precision_score(actions, p1)``. Tied scores form one
  threshold (ROC ties count half). With one action only in ``actions`` AUC is NaN (scikit-learn >= 1.6
  returns NaN and warns; older versions raise). APR is 0.0 when action 1 was never taken and 1.0 when
  it always was (scikit-learn's values).
- More actions: one-vs-rest, the macro mean over the actions that occur in ``actions``, i.e.
  scikit-learn's ``roc_auc_score`` and ``average_precision_score`` of ``onehot[:, present]`` against
  ``probabilities[:, present]``. An action nobody took is left out: scikit-learn's
  ``roc_auc_score(..., multi_class="ovr", labels=all)`` is NaN then (it raises without ``labels``) and
  ``average_precision_score`` of the full one-hot matrix counts the action as 0.0, and neither says
  anything about the policy. With one action only, AUC is NaN and APR 1.0 (scikit-learn's values).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from icil.errors import IcilError

METRIC_NAMES = ("acc", "auc", "apr")
INTERVAL_NAMES = tuple(f"{name}_{end}" for name in METRIC_NAMES for end in ("lo", "hi"))
"""The keys of ``bootstrap_ci``'s result: ``acc_lo, acc_hi, auc_lo, auc_hi, apr_lo, apr_hi``."""
BOOTSTRAP_CELLS = 300_000
"""Replicates x rows scored at once in a bootstrap: a few float64 arrays of this size (2.4 MB
each) stay in cache; with 16 MB ones the bootstrap took 1.6x as long."""


def action_matching(actions: np.ndarray, probabilities: np.ndarray) -> dict[str, float]:
    """ACC, AUC and APR of action probabilities ``(n, A)`` against logged actions ``(n,)``."""
    actions, probabilities = _checked(actions, probabilities)
    scores = _Scorer(actions, probabilities, np.arange(len(actions)))(np.ones((len(actions), 1)))
    return {name: float(values[0]) for name, values in scores.items()}


def bootstrap_ci(
    actions: np.ndarray,
    probabilities: np.ndarray,
    n_boot: int = 1000,
    seed: int = 0,
    level: float = 0.95,
    groups: np.ndarray | None = None,
) -> dict[str, float]:
    """Percentile bootstrap intervals of ACC, AUC and APR: ``{"acc_lo", "acc_hi", "auc_lo", ...}``.

    Replicate ``b`` draws ``m`` units with replacement by ``numpy.random.default_rng([seed, b])
    .integers(0, m, m)``: the ``m`` rows, or with ``groups`` (one label per row, e.g. the stay) the
    ``m`` distinct groups, each drawn with all its rows, since a patient's hours are not independent.
    The bounds are the ``(1 - level) / 2`` and ``(1 + level) / 2`` quantiles (numpy's linear ones)
    of the replicates' scores; a replicate where a metric is undefined (NaN: one class drawn) is left
    out of that metric's interval, and a metric undefined in every replicate gets NaN bounds.
    """
    actions, probabilities = _checked(actions, probabilities)
    if n_boot < 1:
        raise IcilError(f"bootstrap: n_boot must be at least 1, got {n_boot}")
    if not 0 < level < 1:
        raise IcilError(f"bootstrap: level must lie strictly between 0 and 1, got {level}")
    unit_of_row = _units(groups, len(actions))
    scorer = _Scorer(actions, probabilities, unit_of_row)
    n_units = len(scorer.rows_per_unit)
    chunk = max(1, BOOTSTRAP_CELLS // len(actions))
    replicates: dict[str, list[np.ndarray]] = {name: [] for name in METRIC_NAMES}
    for first in range(0, n_boot, chunk):
        counts = np.stack(
            [
                np.bincount(np.random.default_rng([seed, b]).integers(0, n_units, n_units), minlength=n_units)
                for b in range(first, min(first + chunk, n_boot))
            ],
            axis=1,
        )
        for name, values in scorer(counts.astype(np.float64)).items():
            replicates[name].append(values)
    bounds = {}
    for name in METRIC_NAMES:
        values = np.concatenate(replicates[name])
        values = values[~np.isnan(values)]
        low, high = np.quantile(values, [(1 - level) / 2, (1 + level) / 2]) if len(values) else (np.nan,) * 2
        bounds |= {f"{name}_lo": float(low), f"{name}_hi": float(high)}
    return bounds


def _units(groups: np.ndarray | None, n_rows: int) -> np.ndarray:
    """Each row's resampling unit, numbered from 0: the row itself, or its group."""
    if groups is None:
        return np.arange(n_rows)
    if np.shape(groups) != (n_rows,):
        raise IcilError(f"bootstrap: groups of shape {np.shape(groups)} do not match {n_rows} rows")
    return np.unique(groups, return_inverse=True)[1].ravel()


def _checked(actions: np.ndarray, probabilities: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Actions as integers in ``[0, A)`` and finite float64 probabilities ``(n, A)``, or an IcilError."""
    actions = np.asarray(actions)
    probabilities = np.asarray(probabilities, dtype=np.float64)
    if probabilities.ndim != 2 or actions.ndim != 1 or len(probabilities) != len(actions):
        raise IcilError(f"probabilities of shape {probabilities.shape} do not match {len(actions)} actions")
    if len(actions) == 0:
        raise IcilError("no rows to score: action matching needs at least one logged action")
    if not np.issubdtype(actions.dtype, np.integer):
        raise IcilError(f"actions must be integers, got dtype {actions.dtype}")
    outside = (actions < 0) | (actions >= probabilities.shape[1])
    if outside.any():
        raise IcilError(
            f"action {actions[outside][0]} in row {np.flatnonzero(outside)[0]} is outside "
            f"0..{probabilities.shape[1] - 1} (the probabilities' columns)"
        )
    if not np.isfinite(probabilities).all():
        row = np.flatnonzero(~np.isfinite(probabilities).all(axis=1))[0]
        raise IcilError(f"probabilities are not finite (NaN or inf) in row {row}")
    return actions, probabilities


class _Scorer:
    """ACC, AUC and APR of fixed actions and probabilities under many weightings of their rows.

    A weighting gives each unit (a row, or a group of rows) a count; the rankings that AUC and APR
    need are sorted once here, so each weighting costs a few vectorised passes over the rows.
    """

    def __init__(self, actions: np.ndarray, probabilities: np.ndarray, unit_of_row: np.ndarray) -> None:
        n_units = int(unit_of_row.max()) + 1
        self.rows_per_unit = np.bincount(unit_of_row, minlength=n_units).astype(np.float64)
        correct = probabilities.argmax(axis=1) == actions
        self.correct_per_unit = np.bincount(unit_of_row, weights=correct, minlength=n_units)
        self.binary = probabilities.shape[1] == 2
        classes = [1] if self.binary else np.unique(actions)
        self.rankings = [_ranking(actions == c, probabilities[:, c], unit_of_row) for c in classes]

    def __call__(self, counts: np.ndarray) -> dict[str, np.ndarray]:
        """Each metric ``(B,)`` under unit counts ``(n_units, B)``."""
        acc = self.correct_per_unit @ counts / (self.rows_per_unit @ counts)
        per_class = [_binary_scores(ranking, counts) for ranking in self.rankings]
        auc = np.stack([a for a, _ in per_class])
        apr = np.stack([p for _, p in per_class])
        if self.binary:  # no positive: scikit-learn's APR is 0.0
            return {"acc": acc, "auc": auc[0], "apr": np.nan_to_num(apr[0], nan=0.0)}
        return {"acc": acc, "auc": _mean_of_defined(auc), "apr": _mean_of_defined(apr)}


class _Ranking(NamedTuple):
    """One class's rows by decreasing score, split into positives and negatives, and for each
    positive how many positives score at least as high and how many negatives score at least as
    high and strictly higher: where its threshold's counts lie in the cumulative sums."""

    pos_units: np.ndarray
    neg_units: np.ndarray
    pos_at_or_above: np.ndarray
    neg_at_or_above: np.ndarray
    neg_above: np.ndarray


def _ranking(hit: np.ndarray, scores: np.ndarray, unit_of_row: np.ndarray) -> _Ranking:
    order = np.argsort(-scores, kind="mergesort")
    hit, descending, units = hit[order], -scores[order], unit_of_row[order]
    pos, neg = descending[hit], descending[~hit]
    return _Ranking(
        units[hit],
        units[~hit],
        np.searchsorted(pos, pos, side="right"),
        np.searchsorted(neg, pos, side="right"),
        np.searchsorted(neg, pos, side="left"),
    )


def _binary_scores(ranking: _Ranking, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ROC AUC (NaN without both classes) and average precision (NaN without a positive) of one
    class under each column of ``counts``; tied scores form one threshold.

    Only positive rows are summed over, so a rare class costs little more than its negatives' one
    cumulative sum: AUC adds each positive's weight times the negatives it outranks (half those tied
    with it), APR each positive's weight times the precision at its threshold.
    """
    weights = counts[ranking.pos_units]
    true_pos, false_pos = _cumulative(weights), _cumulative(counts[ranking.neg_units])
    n_pos, n_neg = true_pos[-1], false_pos[-1]
    tp_at, fp_at = true_pos[ranking.pos_at_or_above], false_pos[ranking.neg_at_or_above]
    fp_above = false_pos[ranking.neg_above]
    with np.errstate(invalid="ignore", divide="ignore"):
        auc = (weights * (n_neg - (fp_above + fp_at) / 2)).sum(axis=0) / (n_pos * n_neg)
        seen = tp_at + fp_at
        precision = np.divide(tp_at, seen, out=np.zeros_like(seen), where=seen > 0)
        apr = (weights * precision).sum(axis=0) / n_pos
    auc[(n_pos == 0) | (n_neg == 0)] = np.nan
    apr[n_pos == 0] = np.nan
    return auc, apr


def _cumulative(weights: np.ndarray) -> np.ndarray:
    """Cumulative sums down the rows, after a row of zeros (entry ``k``: the first ``k`` rows)."""
    total = np.zeros((len(weights) + 1, weights.shape[1]))
    np.cumsum(weights, axis=0, out=total[1:])
    return total


def _mean_of_defined(values: np.ndarray) -> np.ndarray:
    """Mean over axis 0 of the values that are not NaN (NaN where none is)."""
    defined = ~np.isnan(values)
    count = defined.sum(axis=0)
    total = np.where(defined, values, 0.0).sum(axis=0)
    return np.divide(total, count, out=np.full(total.shape, np.nan), where=count > 0)
