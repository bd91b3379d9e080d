"""Model selection on the training environments: the held-out split, the searched configs, the
choice by held-out log-likelihood (never reading the test environment), and what a sweep writes."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from grids import tiny_grid_toml
from icil.errors import IcilError
from icil.experiments.report.figures import report_directory
from icil.experiments.results.results_migration import migrate_results
from icil.experiments.results.results_table import ALL_COLUMNS, COLUMNS, KEY_COLUMNS, read_results
from icil.experiments.run import selection
from icil.experiments.run.holdout import pick, split_holdout
from icil.experiments.run.runner import run_grid
from icil.experiments.run.selection import fit_search, search_cell
from icil.experiments.run.suites import demonstrations
from icil.experiments.run.sweep_files import SUPERSEDED_SEARCH_FILE, record_search
from icil.experiments.run.trained_configs import FIT_FILE
from icil.experiments.spec.grid import load_grid
from icil.experiments.spec.known import check_known
from icil.methods import METHODS, get_method
from icil.suites.control import ControlSuite, get_suite

SELECTION = """
[selection]
n_configs = 2
oracle = true

"""


def selected_grid_toml(n_traj: int, space: str) -> str:
    tiny = tiny_grid_toml(
        "figure3-selected", [n_traj], runs=2, episodes=3, steps=40, eval_envs=["train0", "test"]
    )
    return tiny + SELECTION + space + "\n"


SPACE = """[selection.space.bc]
learning_rate = { log_uniform = [1e-4, 1e-2] }
"""


def tiny_grid(tmp_path, n_traj: int = 5):
    path = tmp_path / "tiny.toml"
    path.write_text(selected_grid_toml(n_traj, SPACE))
    return load_grid("figure3-selected", file=path)


def keys(data) -> set[tuple[int, int, int]]:
    return set(zip(data.env_ids.tolist(), data.episode_ids.tolist(), data.timesteps.tolist(), strict=True))


# --------------------------------------------------------------------------- the split


def test_the_split_is_deterministic_disjoint_and_holds_out_whole_trajectories(cartpole_suite):
    data = demonstrations(cartpole_suite, 5, 0)
    train, heldout = split_holdout(data, 0.2, (0, 0))
    again_train, again_heldout = split_holdout(data, 0.2, (0, 0))
    assert keys(train) == keys(again_train) and keys(heldout) == keys(again_heldout)
    assert not keys(train) & keys(heldout)
    assert keys(train) | keys(heldout) == keys(data)
    for env in range(data.n_envs):
        held = set(heldout.episode_ids[heldout.env_ids == env].tolist())
        kept = set(train.episode_ids[train.env_ids == env].tolist())
        assert len(held) == 1 and len(kept) == 4 and not held & kept  # 20% of 5, whole trajectories
    # another run (or grid seed) holds out other trajectories somewhere
    splits = {tuple(sorted(keys(split_holdout(data, 0.2, (0, run))[1]))) for run in range(6)}
    assert len(splits) > 1


def test_a_single_trajectory_holds_out_its_last_transitions(cartpole_suite):
    data = demonstrations(cartpole_suite, 1, 0)
    train, heldout = split_holdout(data, 0.2, (0, 0))
    assert keys(train) | keys(heldout) == keys(data) and not keys(train) & keys(heldout)
    for env in range(data.n_envs):
        count = int((data.env_ids == env).sum())
        held_steps = heldout.timesteps[heldout.env_ids == env]
        assert len(held_steps) == math.ceil(0.2 * count)
        assert held_steps.min() > train.timesteps[train.env_ids == env].max()


# --------------------------------------------------------------------------- the search space


def test_config_zero_is_the_paper_default_and_the_search_is_reproducible_and_in_bounds():
    grid = load_grid("figure3-selected")
    selection = grid.selection
    assert selection.n_configs >= 8 and set(grid.methods) == set(METHODS)
    assert grid.eval_envs == ("train0", "test") and grid.runs == 10 and grid.episodes == 300
    for cell in grid.cells()[: len(grid.methods)]:
        configs = cell.selection.configs(cell.method)
        assert len(configs) == selection.n_configs and configs[0] == {}
        assert cell.method_config() == get_method(cell.method).Config(steps=grid.steps).to_dict()
        assert configs == load_grid("figure3-selected").selection.configs(cell.method)
        space = selection.space(cell.method)
        assert "learning_rate" in space
        for config in configs[1:]:
            assert set(config) == set(space)
            for name, value in config.items():
                dist = space[name]
                if dist.kind == "choice":
                    assert value in dist.values
                else:
                    assert dist.values[0] <= value <= dist.values[1]
                    assert isinstance(value, int) == (dist.kind == "int_uniform")
    bc, icil = selection.configs("bc"), selection.configs("icil")
    assert bc[1]["learning_rate"] != icil[1]["learning_rate"]  # a seed per method


def test_the_search_is_the_same_in_another_process_with_another_string_hash_seed():
    script = "from icil.experiments.spec.grid import load_grid; print(load_grid('figure3-selected').selection.configs('icil'))"
    env = {**os.environ, "PYTHONHASHSEED": "12345"}
    printed = subprocess.run(
        [sys.executable, "-c", script], env=env, capture_output=True, text=True, check=True
    )
    assert printed.stdout.strip() == str(load_grid("figure3-selected").selection.configs("icil"))


def test_select_applies_the_default_spaces_and_quick_shrinks_the_search():
    grid = load_grid("figure3", select="train-val", quick=True)
    assert grid.selection.n_configs == 4 and grid.experiment == "figure3"
    steps = [c["steps"] for c in grid.selection.configs("valuedice")[1:]]
    assert all(2000 <= s <= 6000 for s in steps)
    assert load_grid("figure3-selected", select="train-val", n_configs=3).selection.n_configs == 3
    assert load_grid("figure3-selected", select="paper").selection is None
    assert load_grid("figure3").selection is None
    with pytest.raises(IcilError, match="--n-configs applies to a model selection"):
        load_grid("figure3", n_configs=3)


@pytest.mark.parametrize(
    ("space", "message"),
    [
        (
            SPACE + "[selection.space.bc-irm]\nirm_weight = { log_uniform = [1.0, 1e4] }",
            "bc-irm.*'irm_weight'",
        ),
        ("[selection.space.bc]\nlearning_rate = { normal = [0, 1] }", "choose from log_uniform"),
        ("[selection.space.bc]\nlearning_rate = { log_uniform = [0, 1] }", "positive low bound"),
        ("[selection.space.bc]\nbatch_size = { int_uniform = [64, 8] }", "low < high"),
        (SPACE + "[selection.space.bogus]\nlearning_rate = { uniform = [0, 1] }", "bogus.*unknown method"),
        ("", "no search space for bc"),
    ],
)
def test_a_bad_search_space_is_a_one_line_error_naming_the_file(tmp_path, space, message):
    path = tmp_path / "bad.toml"
    path.write_text(selected_grid_toml(5, space))
    with pytest.raises(IcilError, match=message) as error:
        load_grid("figure3-selected", file=path)
    assert str(path) in str(error.value) and "\n" not in str(error.value)


@pytest.mark.parametrize(
    ("grid", "message"),
    [
        (dict(experiment="table2-paper", select="train-val", oracle=True), "icu-hospitals has none"),
        (dict(experiment="figure3-selected", eval_envs=["train0"]), "oracle needs 'test' in eval_envs"),
    ],
)
def test_a_selection_that_cannot_run_is_refused_before_any_work(grid, message):
    with pytest.raises(IcilError, match=message):
        check_known(load_grid(**grid))


def test_the_cli_refuses_an_unknown_select_in_one_line(capsys, monkeypatch):
    from icil.cli import main

    monkeypatch.setattr(sys, "argv", ["icil", "reproduce", "figure3", "--select", "best", "--out", "x"])
    with pytest.raises(SystemExit) as exit_info:
        main()
    error = capsys.readouterr().err.strip()
    assert exit_info.value.code == 2 and "--select 'best'" in error and "\n" not in error


# --------------------------------------------------------------------------- the choice


def test_pick_takes_the_highest_score_ties_to_the_lowest_config_and_never_a_nan():
    scores = np.array([[0.0, 1.0, np.nan, -1.0], [0.0, 2.0, np.nan, np.nan], [0.5, 2.0, np.nan, -2.0]])
    assert pick(scores).tolist() == [2, 1, 0, 0]


class NoTestSuite(ControlSuite):
    """A suite whose test environment cannot be read: selection must not need it."""

    def test_env(self, seed: int):
        raise AssertionError("the test environment was read")


class OtherTestSuite(ControlSuite):
    """The same suite with other test-environment factors."""

    def test_env(self, seed: int):
        return super().test_env(seed + 1000)


def held_out_loglik(policy, data) -> float:
    """Mean log pi(a | x) per training environment, averaged: computed here from the logits."""
    per_env = []
    for env in range(data.n_envs):
        part = data.for_env(env)
        logits = policy.logits(part.obs)[0].astype(np.float64)
        log_probs = logits - np.log(np.exp(logits).sum(axis=1, keepdims=True))
        per_env.append(log_probs[np.arange(len(part)), part.actions].mean())
    return float(np.mean(per_env))


def test_selection_takes_the_argmax_of_held_out_loglik_and_never_reads_the_test_env(tmp_path, capsys):
    base = get_suite("cartpole")
    (cell,) = tiny_grid(tmp_path).cells()
    datasets = [demonstrations(base, 5, run) for run in range(2)]
    blind = dataclasses.replace(
        cell, eval_envs=("train0",), selection=dataclasses.replace(cell.selection, oracle=False)
    )
    outcome = search_cell(blind, NoTestSuite("cartpole"), datasets)
    scores = np.array(
        [
            [
                held_out_loglik(fit.policy.run(run), split_holdout(datasets[run], 0.2, (0, run))[1])
                for run in range(2)
            ]
            for fit in outcome.fits
        ]
    )
    np.testing.assert_allclose(np.stack([f.val_loglik for f in outcome.fits]), scores, rtol=1e-5)
    assert outcome.selected.tolist() == scores.argmax(axis=0).tolist()
    assert set(outcome.rows["env"]) == {"train0"} and set(outcome.rows["selection"]) == {"train-val"}
    assert outcome.rows["config_id"].tolist() == outcome.selected.tolist()
    # a line per trained config, as it finishes, with the scores it was selected on
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == len(outcome.fits) == 2
    for fit, line in zip(outcome.fits, lines, strict=True):
        assert line.startswith(f"  {blind.label()}: config {fit.config_id + 1}/2 trained in ")
        assert f"held-out log-lik {np.mean(fit.val_loglik):.3f}" in line
    # with the test environment rolled out, and its factors changed, the choice stays the same
    seen = [search_cell(cell, suite, datasets) for suite in (base, OtherTestSuite("cartpole"))]
    for other in seen:
        assert other.selected.tolist() == outcome.selected.tolist()
        oracle = other.rows[(other.rows["env"] == "test") & (other.rows["selection"] == "oracle")]
        assert oracle["normalized_return"].tolist() == other.test_return.max(axis=0).tolist()
    factors = [other.rows[other.rows["env"] == "test"]["factors"].iloc[0] for other in seen]
    assert factors[0] != factors[1]


def test_a_stopped_selection_cell_resumes_from_its_saved_configs_with_the_same_numbers(
    tmp_path, capsys, monkeypatch
):
    import jax

    (cell,) = tiny_grid(tmp_path).cells()
    suite = get_suite("cartpole")
    datasets = [demonstrations(suite, 5, run) for run in range(2)]
    saved = tmp_path / "partial"
    first = fit_search(cell, suite, datasets, saved)
    (saved / "config_1" / FIT_FILE).unlink()  # stopped while saving its second config
    capsys.readouterr()
    again = fit_search(cell, suite, datasets, saved)
    lines = capsys.readouterr().out.splitlines()
    assert f"config 1/2 restored from {saved / 'config_0'}" in lines[0]
    assert "config 2/2 trained in" in lines[1]
    assert again.selected.tolist() == first.selected.tolist()
    for before, after in zip(first.fits, again.fits, strict=True):
        for name in ("val_loglik", "train_accuracy", "heldout_accuracy"):
            np.testing.assert_array_equal(getattr(after, name), getattr(before, name))
        assert after.history == before.history and after.overrides == before.overrides
        for old, new in zip(
            jax.tree.leaves(before.policy.params), jax.tree.leaves(after.policy.params), strict=True
        ):
            np.testing.assert_array_equal(np.asarray(new), np.asarray(old))
    # both saved now: nothing trains; another cell (another hash) does not read them
    monkeypatch.setattr(selection, "train_config", lambda *a: pytest.fail("a saved config was trained again"))
    assert fit_search(cell, suite, datasets, saved).selected.tolist() == first.selected.tolist()
    other = dataclasses.replace(cell, selection=dataclasses.replace(cell.selection, seed=1))
    with pytest.raises(pytest.fail.Exception, match="trained again"):
        fit_search(other, suite, datasets, saved)


# --------------------------------------------------------------------------- a sweep


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    tmp_path = tmp_path_factory.mktemp("sweep")
    grid = tiny_grid(tmp_path, n_traj=1)
    (table,) = run_grid(grid, tmp_path / "out")
    return grid, table


def test_a_selection_sweep_writes_its_rows_search_configs_and_curves(sweep):
    grid, table = sweep
    (cell,) = grid.cells()
    rows = read_results(table)
    assert set(rows["status"]) == {"ok"}
    assert sorted(set(rows["selection"])) == ["oracle", "train-val"]
    chosen = rows[rows["selection"] == "train-val"]
    assert len(chosen) == 4 and set(chosen["env"]) == {"train0", "test"}
    search = pd.read_csv(table.with_name("search.csv"))
    assert len(search) == 4 and set(search["config_id"]) == {0, 1}  # 2 configs x 2 runs
    for row in chosen.to_dict("records"):
        scores = search[search["run"] == row["run"]].set_index("config_id")["val_loglik"]
        assert row["config_id"] == scores.idxmax() and row["val_loglik"] == pytest.approx(scores.max())
    configs = json.loads(table.with_name("configs.json").read_text())
    record = configs[cell.config_hash()]["selection"]
    assert record["search_space"] == {"learning_rate": {"log_uniform": [1e-4, 1e-2]}}
    assert len(record["configs"]) == 2 and record["configs"][0]["overrides"] == {}
    assert record["configs"][0]["method_config"] == cell.method_config()
    assert record["selected"] == chosen[chosen["env"] == "test"].sort_values("run")["config_id"].tolist()
    assert np.array(record["val_loglik"]).shape == (2, 2) and len(record["oracle"]) == 2
    curves = json.loads((table.parent / "curves" / f"{cell.config_hash()}.json").read_text())
    assert [fit["config_id"] for fit in curves["fits"]] == [0, 1]
    history = curves["fits"][0]["history"]
    assert history[-1]["step"] == 40 and len(history[-1]["loss"]) == 2  # per chunk, per run
    assert len(curves["fits"][1]["final"]["heldout_accuracy"]) == 2
    assert not (table.parent / "partial").exists()  # the saved configs go once the cell is in the table


def test_a_resumed_selection_sweep_keeps_its_record_and_the_report_draws_it(sweep):
    grid, table = sweep
    before = table.read_text()
    run_grid(grid, table.parent.parent.parent)
    assert table.read_text() == before
    configs = json.loads(table.with_name("configs.json").read_text())
    assert "selection" in configs[grid.cells()[0].config_hash()]
    out = table.parent.parent.parent
    paper = out / "figure3" / "cartpole"  # the paper-default table, drawn beside
    shutil.copytree(Path(__file__).parent / "data" / "results" / "figure3" / "cartpole", paper)
    names = {path.name for path in report_directory(out)}
    drawn = {f"figure3-selected_cartpole{suffix}.png" for suffix in ("", "_train-val", "_oracle")}
    assert drawn <= names
    report = (table.parent / "report.md").read_text()
    assert "## Figure 3: cartpole\n" in report and "(selected by train-domain validation)" in report
    assert "(test-env oracle, upper bound)" in report and "train0" in report


def test_a_rerun_cell_moves_its_earlier_search_beside_the_table_and_keeps_the_others(sweep, tmp_path):
    grid, table = sweep
    (cell,) = grid.cells()
    search = pd.read_csv(table.with_name("search.csv"), dtype={"config_hash": str})
    earlier = search.assign(config_hash="0123456789ab")  # the same cell under an earlier search space
    other = search.assign(method="rcal")  # another cell's search
    path = tmp_path / "search.csv"
    pd.concat([earlier, other, search], ignore_index=True).to_csv(path, index=False)
    rows = search.drop(columns=[*KEY_COLUMNS]).to_dict("records")
    record_search(path, cell, rows)
    kept = pd.read_csv(path, dtype={"config_hash": str})
    assert len(kept) == 2 * len(search)  # the other cell's and this cell's new rows, once
    pd.testing.assert_frame_equal(kept[kept["method"] == "rcal"].reset_index(drop=True), other)
    assert set(kept.loc[kept["method"] == cell.method, "config_hash"]) == {cell.config_hash()}
    moved = pd.read_csv(tmp_path / SUPERSEDED_SEARCH_FILE, dtype={"config_hash": str})
    pd.testing.assert_frame_equal(moved, earlier)
    record_search(path, cell, rows)  # rerun under the same config: replaced, nothing more moved
    assert len(pd.read_csv(path)) == 2 * len(search)
    assert len(pd.read_csv(tmp_path / SUPERSEDED_SEARCH_FILE)) == len(earlier)


def test_a_table_from_before_model_selection_reads_once_migrated_and_a_bad_selection_is_refused(tmp_path):
    path = tmp_path / "results.csv"
    row = "figure3,cartpole,bc,1,0,test,45.0,0.05,0.5,,,,3,full,0.1 0.2 0.3,abc123,0.1.0,1.0,0.5,0.5,ok,"
    path.write_text(",".join(COLUMNS) + "\n" + row + "\n")  # as icil 0.1 wrote it
    with pytest.raises(
        IcilError,
        match=re.escape(
            f"schema 1, and this icil reads schema 2; migrate it once with 'icil results migrate {tmp_path}'"
        ),
    ):
        read_results(path)
    migrate_results(tmp_path)
    frame = read_results(path)
    assert frame.loc[0, "selection"] == "paper" and frame.loc[0, "config_id"] == -1
    assert math.isnan(frame.loc[0, "val_loglik"]) and math.isnan(frame.loc[0, "auc_lo"])
    path.write_text(
        ",".join(ALL_COLUMNS)
        + "\n"
        + row
        + ",best,0,1.0"
        + "," * 6
        + "\n"
        + row
        + ",paper,-1,"
        + "," * 6
        + "\n"
    )
    with pytest.raises(IcilError, match="line 2: selection 'best'"):
        read_results(path)
