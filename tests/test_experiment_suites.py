"""The one interface over the control and the clinical suites that a grid cell runs through."""

from __future__ import annotations

import dataclasses

import pytest

from icil.engine.training import fit
from icil.errors import IcilError
from icil.evaluation.metrics import INTERVAL_NAMES, action_matching
from icil.experiments.results.results_table import ALL_COLUMNS
from icil.experiments.run import table2
from icil.experiments.run.suites import (
    ClinicalExperiment,
    ControlExperiment,
    ExperimentSuite,
    demonstrations,
    experiment_suite,
    suite_kind,
)
from icil.experiments.spec.grid import load_grid
from icil.methods import build_method
from icil.methods.method import DataSpec
from icil.policy.trained import from_fit
from icil.suites.control import TASKS
from icil.suites.pixels import PIXEL_TASKS
from icil.suites.suite import SUITE_FAMILIES


def cell_of(experiment: str, method: str, **changes):
    grid = load_grid(experiment, methods=[method], runs=2, steps=10, episodes=2, **changes)
    return grid.cells()[0]


@pytest.fixture(scope="module")
def cartpole_cell():
    return cell_of("figure3", "bc", suites=["cartpole"], n_traj=[2])


@pytest.fixture(scope="module")
def clinical_cell():
    return cell_of("table2-paper", "bc", n_traj=[30])


def test_every_suite_a_grid_names_has_one_interface_and_an_unknown_one_is_refused_in_one_line():
    assert set(SUITE_FAMILIES) == {*TASKS, *PIXEL_TASKS, *table2.CLINICAL_SUITES}
    assert all(issubclass(suite_kind(name), ExperimentSuite) for name in SUITE_FAMILIES)
    with pytest.raises(IcilError, match="unknown suite 'pong'; choose one of: cartpole") as error:
        suite_kind("pong")
    assert "\n" not in str(error.value)


def test_the_cell_picks_its_suite_and_its_options(cartpole_cell, clinical_cell):
    control = experiment_suite(cartpole_cell)
    assert isinstance(control, ControlExperiment) and control.suite.n_spurious == cartpole_cell.n_spurious
    clinical = experiment_suite(clinical_cell)
    assert isinstance(clinical, ClinicalExperiment) and clinical.suite.n_patients == 30
    assert control.to_json() == control.suite.to_json() and clinical.to_json()["n_patients"] == 30


def test_training_data_is_one_dataset_per_run(cartpole_cell, clinical_cell):
    control = experiment_suite(cartpole_cell)
    datasets = control.training_data(cartpole_cell)
    assert len(datasets) == 2
    assert datasets[1] is demonstrations(control.suite, 2, 1)  # the cache every method of a grid shares
    clinical = experiment_suite(clinical_cell)
    train = clinical.training_data(clinical_cell)
    assert [len(d) for d in train] == [len(clinical.suite.cohorts(seed).train) for seed in (0, 1)]
    assert train[0].env_names == clinical.suite.train_env_names


def test_only_a_reference_method_has_reference_rows(cartpole_cell, clinical_cell):
    assert experiment_suite(cartpole_cell).reference_rows(cartpole_cell) is None
    assert experiment_suite(clinical_cell).reference_rows(clinical_cell) is None
    ceiling = dataclasses.replace(clinical_cell, method=table2.CEILING)
    suite = experiment_suite(ceiling)
    rows = suite.reference_rows(ceiling)
    assert [(r["run"], r["env"]) for r in rows] == [(0, "hospital-3"), (1, "hospital-3")]
    held_out = suite.suite.cohorts(1)  # run 1's hospitals: seed 1
    expected = action_matching(held_out.test.actions, held_out.test_probabilities)
    assert {k: rows[1][k] for k in ("acc", "auc", "apr")} == pytest.approx(expected)
    assert rows[1]["action_match"] == rows[1]["acc"] and rows[0]["acc"] != rows[1]["acc"]


@pytest.mark.parametrize("which", ["cartpole", "clinical"])
def test_evaluation_rows_hold_results_table_columns_only(which, cartpole_cell, clinical_cell):
    cell = cartpole_cell if which == "cartpole" else clinical_cell
    suite = experiment_suite(cell)
    datasets = suite.training_data(cell)
    learner = build_method("bc", DataSpec.of(datasets[0]), cell.method_overrides())
    policy = from_fit(learner, fit(learner, datasets, [0, 1]).state, (0, 1), {"suite": suite.to_json()})
    rows = suite.evaluate(policy, cell)
    clinical = {"acc", "auc", "apr", *INTERVAL_NAMES}
    scored = {"return", "normalized_return", "test_factors"} if which == "cartpole" else clinical
    assert all(set(row) == {"run", "env", "action_match", *scored} for row in rows)
    assert set(scored) | {"run", "env", "action_match"} <= set(ALL_COLUMNS)
    assert sorted((r["run"], r["env"]) for r in rows) == sorted(
        (run, env) for run in (0, 1) for env in cell.eval_envs
    )
