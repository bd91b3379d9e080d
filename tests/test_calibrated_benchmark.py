"""The calibrated benchmark's parts: spurious-feature variants as suite options, named test laws,
the causal-only and spurious-only reference rows, the pre-registered calibration rule, and the
calibrated grid that reads its variant from the calibration's choice."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pandas as pd
import pytest

from grids import tiny_grid_toml
from icil.errors import IcilError
from icil.experiments.run import control_calibration as cc
from icil.experiments.run.calibration import choice_reader
from icil.experiments.run.runner import run_grid
from icil.experiments.run.selection import search_cell
from icil.experiments.run.suites import ControlExperiment, demonstrations
from icil.experiments.spec.grid import load_grid
from icil.experiments.spec.known import check_known
from icil.experiments.spec.variant_rule import Variant
from icil.suites.control import ControlSuite, TestLaw, get_suite, suite_from_json

LAWS = (
    {"name": "inside", "uniform": [1.0, 2.0]},
    {"name": "beyond", "uniform": [2.0, 4.0]},
    {"name": "flip", "fixed": -1.0},
)

# --------------------------------------------------------------------------- suite options


def test_the_default_options_are_the_papers_and_leave_the_stored_suite_unchanged():
    paper = get_suite("cartpole")
    explicit = get_suite("cartpole", noise_std=0.001, copied=None, train_factors=(1.0, 2.0), columns="all")
    assert paper == explicit
    assert paper.to_json() == {
        "name": "cartpole",
        "n_spurious": 3,
        "include_id": True,
        "stride": 1,
        "protocol": "paper",
    }
    assert paper.env_names == ("train0", "train1", "test")
    assert paper.test_env(4).id_value == 2.0


def test_a_reference_rows_columns_are_the_slices_of_the_full_observation():
    states = np.random.default_rng(0).normal(size=(5, 4))
    full = get_suite("cartpole").env("train1", 0).observe(states, np.random.default_rng(1))
    causal = (
        get_suite("cartpole", columns="causal").env("train1", 0).observe(states, np.random.default_rng(1))
    )
    spurious = (
        get_suite("cartpole", columns="spurious").env("train1", 0).observe(states, np.random.default_rng(1))
    )
    np.testing.assert_array_equal(causal, full[:, :4])
    np.testing.assert_array_equal(spurious, full[:, 4:])
    np.testing.assert_allclose(spurious[:, :3], 2.0 * states[:, 1:4], rtol=1e-6)  # m = 2, clean copies
    assert get_suite("cartpole", columns="causal").obs_dim == 4
    assert get_suite("cartpole", columns="spurious").obs_dim == 4  # 3 copies + the identifier


def test_the_noise_scale_and_the_copied_columns_move_noise_and_copies_together():
    states = np.zeros((2000, 8))
    suite = get_suite("lunarlander", noise_std=0.5, copied=[3, 4, 5])
    obs = suite.env("train0", 0).observe(states, np.random.default_rng(0))
    stds = obs[:, :8].std(axis=0)
    assert np.all(stds[[3, 4, 5]] > 0.45) and np.all(stds[[0, 1, 2, 6, 7]] == 0)
    ramp = np.tile(np.arange(8.0), (2, 1))
    copies = suite.env("train1", 0).observe(ramp, np.random.default_rng(0))[:, 8:11]
    np.testing.assert_array_equal(copies, np.tile([6.0, 8.0, 10.0], (2, 1)))  # 2 * s[[3, 4, 5]]


def test_training_factors_make_the_training_environments():
    suite = get_suite("acrobot", train_factors=[1.0, 2.0, 3.0])
    assert suite.env_names[:4] == ("train0", "train1", "train2", "test")
    assert [e.factors[0] for e in suite.train_envs()] == [1.0, 2.0, 3.0]
    assert suite.test_env(0).id_value == 3.0  # the identifier after the training ones


def test_each_test_law_draws_its_own_factors_and_moves_no_other_environment():
    plain = get_suite("cartpole")
    suite = get_suite("cartpole", test_laws=LAWS)
    assert suite.env_names == ("train0", "train1", "test", "test-inside", "test-beyond", "test-flip")
    for seed in range(5):
        np.testing.assert_array_equal(suite.env("test", seed).factors, plain.env("test", seed).factors)
        inside = suite.env("test-inside", seed).factors
        assert np.all((inside >= 1.0) & (inside <= 2.0))
        assert np.all(suite.env("test-beyond", seed).factors >= 2.0)
        np.testing.assert_array_equal(suite.env("test-flip", seed).factors, [-1.0, -1.0, -1.0])
    alone = get_suite("cartpole", test_laws=LAWS[1:2])
    np.testing.assert_array_equal(alone.env("test-beyond", 3).factors, suite.env("test-beyond", 3).factors)
    assert suite.env("test-inside", 0).factors.tolist() != suite.env("test-inside", 1).factors.tolist()


def test_a_suite_with_options_survives_its_json():
    suite = get_suite("cartpole", noise_std=0.1, copied=[1, 2], train_factors=[1, 3], test_laws=LAWS)
    stored = json.loads(json.dumps(suite.to_json()))
    assert suite_from_json(stored) == suite
    assert stored["test_laws"][2] == {"name": "flip", "fixed": [-1.0]}


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"noise_std": -1.0}, "noise_std must be a non-negative number"),
        ({"copied": [1, 1]}, "copied must list distinct columns 0 to 3"),
        ({"copied": [9]}, "copied must list distinct columns 0 to 3"),
        ({"train_factors": []}, "train_factors must be finite numbers"),
        ({"columns": "some"}, "columns must be one of all, causal, spurious"),
        ({"test_laws": [{"name": "a", "uniform": [2.0, 1.0]}]}, "uniform = \\[low, high\\] with low <= high"),
        ({"test_laws": [{"name": "a", "normal": [0.0, 1.0]}]}, "a law is a table with a name and one of"),
        ({"test_laws": [{"name": "a", "fixed": "x"}]}, "fixed must be numbers"),
        ({"test_laws": [LAWS[0], LAWS[0]]}, "names a law twice"),
        ({"test_laws": [{"name": "a b", "fixed": 1.0}]}, "test law name"),
    ],
)
def test_a_bad_option_is_a_one_line_error_naming_it(options, message):
    with pytest.raises(IcilError, match=message):
        get_suite("cartpole", **options)


def test_a_fixed_law_with_the_wrong_number_of_values_names_the_law():
    suite = get_suite("cartpole", test_laws=[{"name": "two", "fixed": [1.0, 2.0]}])
    with pytest.raises(IcilError, match="test law 'two': fixed needs 1 or 3 values, got 2"):
        suite.env("test-two", 0)


# --------------------------------------------------------------------------- reference rows


def _grid(tmp_path, methods, eval_envs=("train0", "test"), options=""):
    text = tiny_grid_toml("figure3", [1], runs=2, episodes=2, steps=30, eval_envs=eval_envs)
    text = text.replace('methods = ["bc"]', f"methods = {json.dumps(list(methods))}") + options
    path = tmp_path / "grid.toml"
    path.write_text(text)
    grid = load_grid("figure3", file=path)
    check_known(grid)
    return grid


def test_the_reference_rows_train_and_roll_out_on_their_columns(tmp_path):
    grid = _grid(tmp_path, ["causal-only", "spurious-only"])
    causal, spurious = (ControlExperiment.of(cell).suite for cell in grid.cells())
    assert (causal.columns, causal.obs_dim, spurious.columns, spurious.obs_dim) == (
        "causal",
        4,
        "spurious",
        4,
    )
    full = get_suite("cartpole").demonstrations(1, seed=0)
    np.testing.assert_array_equal(demonstrations(causal, 1, 0).obs, full.obs[:, :4])
    (table,) = run_grid(grid, tmp_path / "out", jobs=1)
    rows = pd.read_csv(table)
    assert set(rows["method"]) == {"causal-only", "spurious-only"} and set(rows["status"]) == {"ok"}
    assert len(rows) == 2 * 2 * 2  # two rows, two runs, two environments


def test_every_test_law_is_a_row_of_every_run(tmp_path):
    laws = '\n[suite_options]\ntest_laws = [{ name = "inside", uniform = [1.0, 2.0] }, { name = "flip", fixed = -1.0 }]\n'
    grid = _grid(tmp_path, ["bc"], ("train0", "test", "test-inside", "test-flip"), laws)
    (table,) = run_grid(grid, tmp_path / "out", jobs=1)
    rows = pd.read_csv(table)
    assert sorted(rows.groupby("run")["env"].apply(tuple).iloc[0]) == sorted(
        ["train0", "test", "test-inside", "test-flip"]
    )
    flip = rows[rows["env"] == "test-flip"]["test_factors"]
    assert set(flip) == {"-1 -1 -1"}
    with pytest.raises(IcilError, match="no environment test-beyond"):
        _grid(tmp_path, ["bc"], ("test-beyond",), laws)


def test_changing_a_test_law_or_the_test_environment_changes_no_selection(tmp_path):
    """Model selection reads held-out training demonstrations only: whatever the test laws and test
    environments scored, every run selects the same config with the same held-out score."""
    text = tiny_grid_toml("figure3-selected", [2], runs=2, episodes=2, steps=40, eval_envs=["train0", "test"])
    text += "\n[selection]\nn_configs = 3\noracle = false\n\n[selection.space.bc]\nlearning_rate = { log_uniform = [1e-4, 1e-2] }\n"
    path = tmp_path / "selected.toml"
    path.write_text(text)
    (cell,) = load_grid("figure3-selected", file=path).cells()
    datasets = [demonstrations(get_suite("cartpole"), 2, run) for run in range(2)]
    suites = [
        get_suite("cartpole"),
        get_suite("cartpole", test_laws=LAWS),
        get_suite("cartpole", test_laws=[{"name": "inside", "fixed": 7.0, "id": 9.0}]),
        get_suite("cartpole", test_factors="eigenvectors"),
    ]
    envs = [("train0", "test"), ("train0", "test", "test-inside", "test-flip"), ("test-inside",), ("test",)]
    outcomes = [
        search_cell(dataclasses.replace(cell, eval_envs=e), s, datasets)
        for s, e in zip(suites, envs, strict=True)
    ]
    for outcome in outcomes[1:]:
        assert outcome.selected.tolist() == outcomes[0].selected.tolist()
        for fit, first in zip(outcome.fits, outcomes[0].fits, strict=True):
            np.testing.assert_array_equal(fit.val_loglik, first.val_loglik)
    assert set(outcomes[1].rows["env"]) == {"train0", "test", "test-inside", "test-flip"}


# --------------------------------------------------------------------------- the calibration rule


def _rows(
    label: str, bc_train: list[float], bc_test: list[float], causal: float, spurious: float
) -> pd.DataFrame:
    rows = []
    for run, (train, test) in enumerate(zip(bc_train, bc_test, strict=True)):
        rows += [
            {"method": "bc", "env": "train0", "normalized_return": train},
            {"method": "bc", "env": "test", "normalized_return": test},
            {"method": "causal-only", "env": "test", "normalized_return": causal},
            {"method": "spurious-only", "env": "train0", "normalized_return": spurious},
        ]
        for row in rows[-4:]:
            row.update(run=run, variant=label, n_spurious=3, status="ok")
    return pd.DataFrame(rows)


def _variants(*labels_and_noise):
    return {label: Variant(label, label, 3, {"noise_std": noise}) for label, noise in labels_and_noise}


def test_the_rule_checks_each_condition_by_hand():
    rows = _rows("a", [1.0, 1.0, 1.0, 1.0], [0.2, 0.4, 0.3, 0.5], causal=0.9, spurious=0.85)
    check = cc.check_variant("a", rows)
    gaps = np.array([0.8, 0.6, 0.7, 0.5])
    assert check.values["bc_damage"] == pytest.approx(gaps.mean())
    assert check.values["bc_damage_se"] == pytest.approx(gaps.std(ddof=1) / 2)
    assert [c.passed for c in check.conditions] == [True, True, True]
    weak = cc.check_variant("b", _rows("b", [1.0, 1.0], [0.2, 1.0], causal=0.7, spurious=0.5))
    assert [c.passed for c in weak.conditions] == [False, False, False]  # 0.4 ± 0.4: neither 0.5 nor 2 s.e.


def test_the_largest_damage_wins_and_a_tie_goes_to_the_smaller_noise():
    frame = pd.concat(
        [
            _rows("paper", [1.0, 1.0], [0.4, 0.42], 1.0, 1.0),
            _rows("noisy", [1.0, 1.0], [0.404, 0.416], 0.9, 1.0),  # the same damage to 2 decimals
            _rows("big", [1.0, 1.0], [0.0, 0.02], 0.5, 1.0),  # the largest damage, but causal-only fails
        ]
    )
    variants = _variants(("paper", 0.001), ("noisy", 0.1), ("big", 1.0))
    choice = cc.choose_variant(frame, variants)
    assert choice.chosen == "paper" and "tied with noisy" in choice.reason
    none = cc.choose_variant(frame[frame["variant"] == "big"], variants)
    assert none.chosen is None and "big: condition 1 (causal-only test 0.500 < 0.8)" in none.reason


def test_the_calibrated_grid_reads_its_suites_choice_into_the_suite_options(tmp_path):
    choice = tmp_path / "calibration" / "acrobot" / "choice.json"
    choice.parent.mkdir(parents=True)
    chosen = {
        "label": "noise0.3-k3",
        "name": "noise0.3",
        "n_spurious": 3,
        "suite_options": {"noise_std": 0.3},
    }
    choice.write_text(json.dumps({"chosen": chosen, "reason": "test"}))
    grid = load_grid("calibrated", suites=["acrobot"], chosen_variant=choice_reader(tmp_path))
    cell = grid.cells()[0]
    suite = ControlExperiment.of(cell).suite
    assert cell.table_folder == () and suite.noise_std == 0.3 and len(suite.test_laws) == 3
    assert grid.runs == 30 and set(grid.eval_envs) == {"train0", *suite.env_names[2:]}
    assert {"causal-only", "spurious-only"} <= set(grid.methods)
    with pytest.raises(IcilError, match="one suite at a time"):
        load_grid("calibrated", chosen_variant=choice_reader(tmp_path))
    with pytest.raises(IcilError, match="not found"):
        load_grid("calibrated", suites=["cartpole"], chosen_variant=choice_reader(tmp_path))


def test_the_calibration_runs_one_suite_at_a_time():
    with pytest.raises(IcilError, match="give one with --suite"):
        load_grid("calibration")
    grid = load_grid("calibration", suites=["lunarlander"])
    assert grid.experiment == "calibration-lunarlander" and set(grid.methods) == {
        "bc",
        "causal-only",
        "spurious-only",
    }
    assert all(isinstance(cell.suite_options, tuple) for cell in grid.cells())
    assert isinstance(ControlExperiment.of(grid.cells()[-1]).suite, ControlSuite)


def test_a_law_parses_from_a_frozen_table():
    law = TestLaw.parse((("name", "flip"), ("fixed", (-1.0,))))
    assert law == TestLaw("flip", "fixed", (-1.0,))


def test_a_variant_may_set_its_own_k_and_its_folder_says_it(tmp_path):
    text = tiny_grid_toml("figure3", [1], runs=1, episodes=1, steps=5, eval_envs=["train0"])
    text += '\n[[variants]]\nname = "paper"\n\n[[variants]]\nname = "all"\nn_spurious = 8\ncopied = [0, 1, 2, 3]\n'
    path = tmp_path / "grid.toml"
    path.write_text(text)
    grid = load_grid("figure3", file=path)
    check_known(grid)
    paper, every = grid.cells()
    assert (paper.n_spurious, paper.table_folder, paper.suite_options) == (3, ("paper-k3",), ())
    assert (every.n_spurious, every.table_folder) == (8, ("all-k8",))
    assert dict(every.suite_options) == {"copied": (0, 1, 2, 3)}  # k is the cell's, not a suite option
    suite = ControlExperiment.of(every).suite
    assert suite.n_spurious == 8 and suite.obs_dim == 4 + 8 + 1
    path.write_text(text.replace("n_spurious = 8", "n_spurious = -1"))
    with pytest.raises(IcilError, match="variant all n_spurious must be at least 0"):
        load_grid("figure3", file=path)
