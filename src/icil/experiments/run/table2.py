"""Table 2 cells: action matching on the ICU-Sepsis hospitals (paper section 5.2).

Run ``r`` gets its own cohorts (seed ``r``): two training hospitals and the held-out one. Each
method is scored by ACC, AUC and APR against the clinicians' actions in every hospital; the
``clinician`` row scores the clinicians' own action probabilities on the held-out hospital, the
ceiling that no learnt policy can beat in expectation. The ``covariates-only`` and ``spurious-only``
rows are BC on a subset of the columns (``column_cohorts``). ``icil.experiments.run.suites`` puts these
rows behind the interface the runner uses for every suite.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

from icil.data.transitions import Transitions
from icil.errors import IcilError
from icil.evaluation.metrics import action_matching, bootstrap_ci
from icil.experiments.spec.cell import COLUMN_REFERENCES
from icil.policy.trained import Policy
from icil.suites.clinical import ClinicalCohorts, ClinicalSuite

CLINICAL_SUITES = ("icu-hospitals",)
CEILING = "clinician"
BOOTSTRAP_REPLICATES = 1000
"""Replicates of each site's bootstrap intervals: 0.3-0.8 s of CPU for a hospital of 2000 stays
(19k rows) with two actions, ~7 s with the 25 full actions; a cell of 10 runs x 3 hospitals gains
~15 s (two actions) beside its ~35 s of training and scoring."""


@functools.lru_cache(maxsize=32)
def cohorts(suite: ClinicalSuite, seed: int) -> ClinicalCohorts:
    """Run ``seed``'s hospitals (cached: every method of a grid sees the same cohorts)."""
    return suite.cohorts(seed)


def with_columns(data: Transitions, columns: np.ndarray) -> Transitions:
    """``data`` with only the observation columns ``columns`` (in ``obs`` and ``next_obs``)."""
    arrays = data.arrays()
    arrays["obs"], arrays["next_obs"] = arrays["obs"][:, columns], arrays["next_obs"][:, columns]
    return Transitions(**arrays, env_names=data.env_names, n_actions=data.n_actions, source=data.source)


def column_cohorts(suite: ClinicalSuite, data: ClinicalCohorts, method: str) -> ClinicalCohorts:
    """The cohorts a cell of ``method`` sees: all columns, or a reference row's subset."""
    if method not in COLUMN_REFERENCES:
        return data
    columns = suite.feature_columns(COLUMN_REFERENCES[method])
    if not len(columns):
        raise IcilError(f"{method} needs {COLUMN_REFERENCES[method]} columns; this suite has none (k = 0?)")
    return data._replace(train=with_columns(data.train, columns), test=with_columns(data.test, columns))


def ceiling_rows(suite: ClinicalSuite, data: list[ClinicalCohorts]) -> list[dict[str, Any]]:
    """The clinicians' own probabilities scored on each run's held-out hospital."""
    return [
        {"run": run, "env": suite.test_env_name, **site_scores(d.test, d.test_probabilities)}
        for run, d in enumerate(data)
    ]


def policy_rows(policy: Policy, data: list[ClinicalCohorts], envs: tuple[str, ...]) -> list[dict[str, Any]]:
    """ACC, AUC and APR (with intervals) of each run's policy in each hospital named in ``envs``."""
    rows = []
    for run, d in enumerate(data):
        for part in (d.train, d.test):
            for index, env in enumerate(part.env_names):
                site = part.for_env(index)
                if env not in envs or len(site) == 0:
                    continue
                # softmax in float32 of every run's logits, as action_match_table has always scored
                logits = policy.logits(site.obs)[run]
                probabilities = np.exp(logits - logits.max(axis=-1, keepdims=True))
                probabilities /= probabilities.sum(axis=-1, keepdims=True)
                rows.append(
                    {"run": run, "seed": policy.seeds[run], "env": env, **site_scores(site, probabilities)}
                )
    return rows


def site_scores(site: Transitions, probabilities: np.ndarray) -> dict[str, float]:
    """ACC, AUC and APR of ``probabilities`` against one hospital's logged actions, and their 95%
    bootstrap intervals (``acc_lo``, ``acc_hi``, ...) over its stays: a stay's hours are drawn
    together, as they are not independent; seed 0, so a rerun gives the same bounds."""
    scores = action_matching(site.actions, probabilities)
    intervals = bootstrap_ci(
        site.actions, probabilities, n_boot=BOOTSTRAP_REPLICATES, groups=site.episode_ids
    )
    return scores | intervals
