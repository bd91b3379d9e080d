"""Long tables of ICU stays: round trips of ICU-Sepsis cohorts and every validation error."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from icil.data.tabular.from_table import transitions_from_table
from icil.data.tabular.history import history_observations
from icil.data.tabular.to_table import transitions_to_table
from icil.data.transitions import Transitions
from icil.errors import IcilError
from icil.suites.clinical import get_clinical_suite

FIELDS = ("obs", "actions", "next_obs", "terminated", "env_ids", "episode_ids", "timesteps")


def assert_same(a: Transitions, b: Transitions) -> None:
    assert a.env_names == b.env_names and a.n_actions == b.n_actions
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


@pytest.fixture(scope="module", params=["vasopressor", "full"])
def icu(request):
    suite = get_clinical_suite(n_patients=50, action=request.param)
    return suite, suite.cohorts(seed=0)


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_icu_sepsis_round_trip(tmp_path, icu, suffix):
    suite, cohorts = icu
    path = tmp_path / f"cohorts{suffix}"
    table = suite.to_table(cohorts, path)
    assert len(table) == len(cohorts.train) + len(cohorts.test)
    assert table.shape[1] == 4 + 47 + 20
    train, test, summary = transitions_from_table(path, **suite.table_options())
    assert_same(train, cohorts.train)
    assert_same(test, cohorts.test)
    assert summary.n_rows == sum(summary.rows.values()) == len(table)
    assert summary.train_sites == suite.train_env_names and summary.test_site == suite.test_env_name
    assert summary.stays == {name: 50 for name in suite.env_names}
    assert summary.obs_dim == suite.obs_dim and not summary.renumbered_stays


def small_table() -> pd.DataFrame:
    """Three sites, two stays each; x1, x2 per hour and one current-only column s."""
    rows = []
    for site in ("A", "B", "C"):
        for stay, length in ((10, 3), (11, 2)):
            for hour in range(length):
                rows.append(
                    {
                        "site": site,
                        "stay_id": stay,
                        "hour": hour,
                        "action": (stay + hour) % 2,
                        "x1": float(hour),
                        "x2": float(stay) + 0.5,
                        "s": float(hour % 2),
                    }
                )
    return pd.DataFrame(rows)


OPTIONS = {"covariates": ["x1", "x2"], "current_covariates": ["s"], "history": 2}


def test_small_table_builds_histories():
    train, test, summary = transitions_from_table(small_table(), test_site="C", **OPTIONS)
    assert train.env_names == ("A", "B") and test.env_names == ("C",)
    assert train.obs_dim == 2 * 2 + 1 and len(train) == 10 and len(test) == 5
    first = train.for_env(0)
    # Stay 10, hour 0: [zeros, x(0), s(0)]; hour 1: [x(0), x(1), s(1)]; the last row is terminal.
    np.testing.assert_array_equal(first.obs[0], [0, 0, 0, 10.5, 0])
    np.testing.assert_array_equal(first.obs[1], [0, 10.5, 1, 10.5, 1])
    np.testing.assert_array_equal(first.next_obs[2], [2, 10.5, 0, 0, 0])
    assert first.terminated.tolist() == [False, False, True, False, True]
    assert first.episode_ids.tolist() == [10, 10, 10, 11, 11] and first.timesteps.tolist() == [0, 1, 2, 0, 1]
    assert summary.n_actions == 2 and summary.n_actions_inferred
    assert summary.rows == {"A": 5, "B": 5, "C": 5} and summary.stays == {"A": 2, "B": 2, "C": 2}
    assert summary.lines()[0].endswith("2 actions (inferred)")


def test_no_test_site_and_prefix_selection():
    table = small_table().rename(columns={"x1": "cov_a", "x2": "cov_b"})
    train, test, summary = transitions_from_table(table, covariate_prefix="cov_", history=3)
    assert test is None and train.env_names == ("A", "B", "C") and train.obs_dim == 6
    assert summary.covariates == ("cov_a", "cov_b")


def test_interleaved_rows_and_string_stays():
    table = small_table()
    shuffled = table.sort_values(["hour", "site"], kind="stable")  # stays interleaved, hours in order
    a = transitions_from_table(table, test_site="C", **OPTIONS)
    b = transitions_from_table(shuffled, test_site="C", **OPTIONS)
    for x, y in zip(a[:2], b[:2], strict=True):
        assert_same(x, y)
    named = table.assign(stay_id="icu-" + table["stay_id"].astype(str))
    train, _, summary = transitions_from_table(named, test_site="C", **OPTIONS)
    assert summary.renumbered_stays and train.for_env(0).episode_ids.tolist() == [0, 0, 0, 1, 1]


def test_forward_fill_is_counted():
    table = small_table()
    table.loc[1, "x1"] = np.nan  # stay A/10, hour 1: carried forward from hour 0
    train, _, summary = transitions_from_table(table, test_site="C", **OPTIONS)
    assert summary.forward_filled == {"x1": 1, "x2": 0, "s": 0}
    assert train.obs[1, 2] == 0.0  # x1 at hour 1 = x1 at hour 0
    assert any("forward-filled 1" in line for line in summary.lines())


def test_hour_gaps_are_counted():
    table = small_table()
    table.loc[table["stay_id"] == 11, "hour"] *= 3
    _, _, summary = transitions_from_table(table, test_site="C", **OPTIONS)
    assert summary.stays_with_hour_gaps == 3


def error(table, match, **options):
    with pytest.raises(IcilError, match=match):
        transitions_from_table(table, **{"test_site": "C", **OPTIONS, **options})


def test_missing_columns():
    error(small_table().drop(columns=["x2"]), r"missing column\(s\) \['x2'\]")
    error(small_table().drop(columns=["hour"]), r"missing column\(s\) \['hour'\]")
    error(small_table(), r"no column starts with 'lab_'", covariates=None, covariate_prefix="lab_")


def test_non_numeric_covariate():
    table = small_table().astype({"x2": object})
    table.loc[4, "x2"] = "high"
    error(
        table, r"column 'x2': non-numeric covariate values \('high'\) in rows 5 \(data rows numbered from 1"
    )


def test_missing_left_after_forward_fill():
    table = small_table()
    table.loc[[0, 3], "x1"] = np.nan  # the first hour of two stays: nothing to carry forward
    error(table, r"column 'x1': missing values left after forward fill .* rows 1, 4 ")


def test_duplicate_hours():
    table = small_table()
    table.loc[2, "hour"] = 1
    error(table, r"column 'hour': duplicate hours within a stay in rows 2, 3 ")


def test_unsorted_hours():
    table = small_table()
    table.loc[[1, 2], "hour"] = [2, 1]
    error(table, r"column 'hour': hours go backwards within a stay in rows 3 ")


def test_missing_hours():
    table = small_table().astype({"hour": float})
    table.loc[6, "hour"] = np.nan
    error(table, r"column 'hour': missing hours in rows 7 ")


def test_non_integer_actions():
    table = small_table().astype({"action": float})
    table.loc[2, "action"] = 0.5
    error(table, r"column 'action': actions must be integers.* rows 3 ")
    table = small_table().astype({"action": object})
    table.loc[8, "action"] = "vaso"
    error(table, r"column 'action': actions must be integers, not 'vaso', in rows 9 ")


def test_missing_actions():
    table = small_table().astype({"action": float})
    table.loc[5, "action"] = np.nan
    error(table, r"column 'action': missing actions in rows 6 ")


def test_negative_actions():
    table = small_table()
    table.loc[0, "action"] = -1
    error(table, r"column 'action': actions outside \[0, .*\) in rows 1 ")


def test_actions_beyond_n_actions():
    table = small_table()
    table.loc[[7, 12], "action"] = 2
    error(table, r"column 'action': actions outside \[0, 2\) in rows 8, 13 ", n_actions=2)
    train, _, summary = transitions_from_table(table, test_site="C", **OPTIONS)  # inferred: 3 actions
    assert train.n_actions == 3 == summary.n_actions


def test_fewer_than_two_training_sites():
    table = small_table()
    error(table[table["site"] != "B"], r"at least two training sites, found \['A'\] besides test site 'C'")
    error(table[table["site"] == "A"], r"at least two training sites, found \['A'\]", test_site=None)


def test_test_site_not_present():
    error(small_table(), r"test site 'Z' is not in the table; sites are \['A', 'B', 'C'\]", test_site="Z")


def test_bad_site_names_and_files(tmp_path):
    table = small_table()
    table.loc[0, "site"] = "a/b"
    error(table, r"column 'site': site names .* rows 1 ")
    with pytest.raises(IcilError, match="file not found"):
        transitions_from_table(tmp_path / "none.csv", covariates=["x1"])
    (tmp_path / "t.xlsx").write_text("x")
    with pytest.raises(IcilError, match="unknown table format"):
        transitions_from_table(tmp_path / "t.xlsx", covariates=["x1"])


def test_csv_row_numbers_are_data_rows(tmp_path):
    table = small_table()
    table.loc[9, "action"] = 7
    path = tmp_path / "stays.csv"
    table.to_csv(path, index=False)
    with pytest.raises(IcilError, match=r"stays.csv: column 'action': actions outside \[0, 2\) in rows 10 "):
        transitions_from_table(path, test_site="C", n_actions=2, **OPTIONS)


def test_writer_refuses_other_layouts(cartpole_data):
    with pytest.raises(IcilError, match="would not read back identically"):
        transitions_to_table(cartpole_data, history=1)


def test_history_observations_shapes():
    frames = np.arange(10, dtype=np.float32).reshape(5, 2)
    obs, next_obs, terminated, timesteps = history_observations(frames, None, np.array([2, 3]), 2)
    assert obs.shape == next_obs.shape == (5, 4)
    assert terminated.tolist() == [False, True, False, False, True]
    assert timesteps.tolist() == [0, 1, 0, 1, 2]
    np.testing.assert_array_equal(obs[2], [0, 0, 4, 5])
    np.testing.assert_array_equal(next_obs[4], [8, 9, 0, 0])
