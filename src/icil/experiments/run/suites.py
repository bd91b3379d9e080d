"""The suites as an experiment cell sees them: one interface over the control and the clinical suites.

The runner asks a cell's suite (control, pixels or clinical) for each run's training data, for the rows of a reference method
(the clinicians' own actions), for the results-table rows of a trained policy and for a model
selection; it never asks which suite it has. ``experiment_suite(cell)`` is the one place that does.
The column-subset reference rows (clinical: ``covariates-only``, ``spurious-only``; control:
``causal-only``, ``spurious-only``) are learnt by BC: the suite gives their cells the subset's
columns, in training and in evaluation.
"""

from __future__ import annotations

import functools
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, NamedTuple

import numpy as np
import pandas as pd

from icil.data.frames import FrameTransitions
from icil.data.transitions import Transitions
from icil.errors import IcilError
from icil.evaluation.metrics import INTERVAL_NAMES
from icil.experiments.run import table2
from icil.experiments.run.search_outcome import SearchOutcome
from icil.experiments.run.selection import fit_search, search_cell
from icil.experiments.spec.cell import COLUMN_REFERENCES
from icil.suites.control import ControlSuite
from icil.suites.pixels import PixelSuite
from icil.suites.suite import Suite, make_suite, suite_family

if TYPE_CHECKING:
    from icil.experiments.spec.cell import Cell
    from icil.policy.trained import Policy
    from icil.suites.clinical import ClinicalCohorts, ClinicalSuite

Row = dict[str, Any]


class Searched(NamedTuple):
    """A model-selection cell's results-table rows, its search, and the seconds spent before evaluation."""

    rows: list[Row]
    outcome: SearchOutcome
    train_s: float


class ExperimentSuite(ABC):
    """What a grid cell needs of its suite. Rows carry ``run``, ``env`` and the results-table columns
    the suite scores (returns for the control suites, ACC/AUC/APR for the clinical one)."""

    kind: ClassVar[str]
    """A word for the suite's family, for messages: ``control`` or ``clinical``."""
    supports_selection: ClassVar[bool] = False
    supports_oracle: ClassVar[bool] = False
    """Whether a selection may report the test-environment oracle (a rollout in a test environment)."""
    reference_methods: ClassVar[tuple[str, ...]] = ()
    """Rows beside the learnt methods': read off the data (their rows come from ``reference_rows``)
    or learnt by BC on a subset of the columns (``COLUMN_REFERENCES``)."""

    @classmethod
    @abstractmethod
    def of(cls, cell: Cell) -> ExperimentSuite:
        """The suite built with ``cell``'s options (its N and k)."""

    @abstractmethod
    def to_json(self) -> dict[str, Any]:
        """The suite's description, kept in each trained policy's info."""

    @abstractmethod
    def training_data(self, cell: Cell) -> list[Transitions]:
        """Each run's training transitions (run ``r`` at index ``r``)."""

    @abstractmethod
    def evaluate(self, policy: Policy, cell: Cell, saved: Path | None = None) -> list[Row]:
        """Results-table rows of each run's policy in each of the cell's evaluation environments.
        An evaluation that takes hours keeps its finished rows in ``saved`` and resumes from them."""

    def reference_rows(self, cell: Cell) -> list[Row] | None:
        """The rows of a reference method's cell; None where the cell's method is learnt."""
        return None

    def search(self, cell: Cell, saved: Path | None = None) -> Searched:
        """Model selection in ``cell`` (its trained configs kept in ``saved``, as ``fit_search``
        does); refused in one line where the suite does not support it."""
        raise IcilError(f"model selection runs on the control suites; {cell.suite} is {self.kind}")


def demonstrations(suite: Suite, n_traj: int, run: int) -> Transitions | FrameTransitions:
    """Run ``run``'s demonstrations, cached: every method of a grid sees the same data."""
    cached = _frame_demonstrations if suite.family == "pixels" else _vector_demonstrations
    return cached(suite, n_traj, run)


@functools.lru_cache(maxsize=256)
def _vector_demonstrations(suite: Suite, n_traj: int, run: int) -> Transitions:
    return suite.demonstrations(n_traj, seed=run)


@functools.lru_cache(maxsize=8)
def _frame_demonstrations(suite: Suite, n_traj: int, run: int) -> FrameTransitions:
    """Fewer kept: a run of 20 BeamRider games per camera holds about 0.7 GB of frames."""
    return suite.demonstrations(n_traj, seed=run)


CONTROL_REFERENCES = ("causal-only", "spurious-only")


@dataclass(frozen=True)
class ControlExperiment(ExperimentSuite):
    """A control suite: demonstrations of its expert per run, scored by rollouts. A reference row's
    cell sees the suite through its columns (``causal`` or ``spurious``), in training and in rollouts."""

    suite: ControlSuite
    kind: ClassVar[str] = "control"
    supports_selection: ClassVar[bool] = True
    supports_oracle: ClassVar[bool] = True
    reference_methods: ClassVar[tuple[str, ...]] = CONTROL_REFERENCES

    @classmethod
    def of(cls, cell: Cell) -> ControlExperiment:
        options = dict(cell.suite_options)
        if cell.method in CONTROL_REFERENCES:
            options["columns"] = COLUMN_REFERENCES[cell.method]
        return cls(make_suite(cell.suite, n_spurious=cell.n_spurious, **options))

    def to_json(self) -> dict[str, Any]:
        return self.suite.to_json()

    def training_data(self, cell: Cell) -> list[Transitions]:
        return [demonstrations(self.suite, cell.n_traj, run) for run in range(cell.runs)]

    def evaluate(self, policy: Policy, cell: Cell, saved: Path | None = None) -> list[Row]:
        from icil.evaluation.control import evaluate_policy

        return rollout_rows(evaluate_policy(policy, self.suite, envs=cell.eval_envs, episodes=cell.episodes))

    def search(self, cell: Cell, saved: Path | None = None) -> Searched:
        started = time.perf_counter()
        datasets = self.training_data(cell)
        collected = time.perf_counter() - started
        outcome = search_cell(cell, self.suite, datasets, saved)
        return Searched(rollout_rows(outcome.rows), outcome, collected + outcome.train_s)


@dataclass(frozen=True)
class PixelExperiment(ExperimentSuite):
    """A pixel suite (BeamRider through a turned camera): demonstrations of its CNN expert per run,
    scored by whole games (or games cut at the suite option ``max_steps``)."""

    suite: PixelSuite
    kind: ClassVar[str] = "pixels"

    @classmethod
    def of(cls, cell: Cell) -> PixelExperiment:
        return cls(make_suite(cell.suite, **dict(cell.suite_options)))

    def to_json(self) -> dict[str, Any]:
        return self.suite.to_json()

    def training_data(self, cell: Cell) -> list[FrameTransitions]:
        return [demonstrations(self.suite, cell.n_traj, run) for run in range(cell.runs)]

    def evaluate(self, policy: Policy, cell: Cell, saved: Path | None = None) -> list[Row]:
        from icil.evaluation.frames import evaluate_frame_policy

        frame = evaluate_frame_policy(
            policy, self.suite, envs=cell.eval_envs, episodes=cell.episodes, saved=saved
        )
        return rollout_rows(frame.rename(columns={"camera_degrees": "factors"}))  # the camera is the factor


def rollout_rows(frame: pd.DataFrame) -> list[Row]:
    """``evaluate_policy`` rows as results-table rows (a selection cell's carry their choice)."""
    chosen = ("selection", "config_id", "val_loglik")
    return [
        {
            "run": int(row["run"]),
            "env": row["env"],
            "return": row["return"],
            "normalized_return": row["normalized_return"],
            "action_match": row["action_match"],
            "test_factors": " ".join(f"{v:.6g}" for v in np.ravel(row["factors"])),
            **{name: row[name] for name in chosen if name in row},
        }
        for row in frame.to_dict("records")
    ]


@dataclass(frozen=True)
class ClinicalExperiment(ExperimentSuite):
    """The ICU hospitals: each run's cohorts, scored by action matching against the clinicians."""

    suite: ClinicalSuite
    kind: ClassVar[str] = "clinical"
    supports_selection: ClassVar[bool] = True
    reference_methods: ClassVar[tuple[str, ...]] = (table2.CEILING, *COLUMN_REFERENCES)

    @classmethod
    def of(cls, cell: Cell) -> ClinicalExperiment:
        options = dict(cell.suite_options)
        return cls(make_suite(cell.suite, n_patients=cell.n_traj, n_spurious=cell.n_spurious, **options))

    def to_json(self) -> dict[str, Any]:
        return self.suite.to_json()

    def cohorts(self, cell: Cell) -> list[ClinicalCohorts]:
        """Each run's hospitals (seed ``r`` for run ``r``), with the columns ``cell``'s method sees."""
        return [
            table2.column_cohorts(self.suite, table2.cohorts(self.suite, seed), cell.method)
            for seed in range(cell.runs)
        ]

    def training_data(self, cell: Cell) -> list[Transitions]:
        return [c.train for c in self.cohorts(cell)]

    def evaluate(self, policy: Policy, cell: Cell, saved: Path | None = None) -> list[Row]:
        return clinical_rows(table2.policy_rows(policy, self.cohorts(cell), cell.eval_envs))

    def reference_rows(self, cell: Cell) -> list[Row] | None:
        if cell.method != table2.CEILING:
            return None
        return clinical_rows(table2.ceiling_rows(self.suite, self.cohorts(cell)))

    def search(self, cell: Cell, saved: Path | None = None) -> Searched:
        """Model selection on each training hospital's held-out stays (``selection.holdout`` of
        them); the held-out hospital is scored, never used to select."""
        if cell.selection.oracle:
            raise IcilError(
                f"suite {cell.suite} has no test environment to roll out in: set oracle = false (--no-oracle)"
            )
        started = time.perf_counter()
        data = self.cohorts(cell)
        collected = time.perf_counter() - started
        fits, selected, counts, train_s = fit_search(cell, self.suite, [d.train for d in data], saved)
        rows = []
        for run, config in enumerate(selected.tolist()):
            fit = fits[config]
            scored = clinical_rows(table2.policy_rows(fit.policy.run(run), [data[run]], cell.eval_envs))
            chosen = {"selection": cell.selection.rule, "config_id": config}
            rows += [
                {**row, "run": run, **chosen, "val_loglik": float(fit.val_loglik[run])} for row in scored
            ]
        outcome = SearchOutcome(pd.DataFrame(rows), fits, selected, None, None, counts, train_s)
        return Searched(rows, outcome, collected + train_s)


def clinical_rows(rows: list[Row]) -> list[Row]:
    """Action-matching rows as results-table rows (ACC is also the table's ``action_match``), with
    their bootstrap intervals."""
    return [
        {
            "run": r["run"],
            "env": r["env"],
            "action_match": r["acc"],
            "acc": r["acc"],
            "auc": r["auc"],
            "apr": r["apr"],
            **{name: r[name] for name in INTERVAL_NAMES},
        }
        for r in rows
    ]


EXPERIMENT_KINDS: dict[str, type[ExperimentSuite]] = {
    "control": ControlExperiment,
    "pixels": PixelExperiment,
    "clinical": ClinicalExperiment,
}
"""The experiment interface of each suite family."""


def suite_kind(name: str) -> type[ExperimentSuite]:
    """The interface class of the suite called ``name`` (its ``supports_selection``, ``reference_methods``)."""
    return EXPERIMENT_KINDS[suite_family(name)]


def experiment_suite(cell: Cell) -> ExperimentSuite:
    """``cell``'s suite, built with the cell's options, behind the one experiment interface."""
    return suite_kind(cell.suite).of(cell)
