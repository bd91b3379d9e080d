"""Hardening, second pass (issue 45): bounded counts, honest table columns, errors that name the
right flag, nothing half-written, one error formatter, and results tables that keep what they do
not know. Each category: one line naming the file, field or flag, exit code 2, nothing left behind."""

from __future__ import annotations

import json
import logging
import re
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from grids import tiny_grid_toml
from icil.data.store import load_dataset, save_dataset
from icil.errors import LOG_DIR_VARIABLE, IcilError, user_message
from icil.experiments.report.figures import report_directory
from icil.experiments.results.results_schema import write_schema
from icil.experiments.results.results_table import COLUMNS, ResultsTable, read_results
from icil.experiments.run import runner
from icil.experiments.run.runner import cell_columns, run_grid
from icil.experiments.run.sweep_files import ERRORS_LOG
from icil.experiments.run.sweep_state import sweep_plan, table_path
from icil.experiments.spec.grid import load_grid
from icil.io import staged_output
from icil.suites.control import get_suite
from in_process import run_icil
from test_bad_input_cli import OK_ROW, table
from test_bad_input_data import TABLE_OPTIONS, stays_table

GRID = tiny_grid_toml()
COLLECT = ["collect", "--suite", "cartpole", "--n-traj", "1"]
TABLE_ARGS = ["--covariates", "x1,x2", "--history", "2"]
ABSOLUTE_SOURCE = re.compile(r"/\S+\.py\b")


def listing(root: Path) -> list[Path]:
    return sorted(root.rglob("*"))


def refused(capsys, root: Path, *argv, expected: str | tuple[str, ...] = ()) -> str:
    """``icil ARGV`` refused in one line with exit code 2, every part of ``expected`` in it, and
    nothing under ``root`` changed; the line."""
    before = listing(root)
    done = run_icil(capsys, *map(str, argv))
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1, done.stderr
    assert "Traceback" not in done.stderr and not ABSOLUTE_SOURCE.search(done.stderr), done.stderr
    for part in (expected,) if isinstance(expected, str) else expected:
        assert part in lines[0], lines[0]
    assert listing(root) == before, "the refused command left something behind"
    return lines[0]


@pytest.fixture
def dataset(tmp_path, cartpole_data) -> Path:
    """A real CartPole dataset, as 'icil collect' writes it."""
    return save_dataset(tmp_path / "data", cartpole_data, {"suite": get_suite("cartpole").to_json()})


# --------------------------------------------------------------------------- bounded counts


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["--seeds", "99999999999"], "--seeds must be a count from 1 to 1000"),
        (
            ["--seeds", "5000000000"],
            "--seeds must be a count from 1 to 1000 (runs train together), got 5000000000",
        ),
        (["--seeds", ",".join(map(str, range(1001)))], "--seeds lists 1001 seeds; at most 1000"),
    ],
    ids=["count", "5e9", "list"],
)
def test_the_number_of_seeds_is_bounded(argv, expected, dataset, tmp_path, capsys):
    train = ["train", "--method", "bc", "--data", dataset, "--out", tmp_path / "p"]
    refused(capsys, tmp_path, *train, *argv, expected=expected)


def test_the_number_of_runs_of_a_grid_is_bounded(tmp_path, capsys):
    grid = tmp_path / "grid.toml"
    grid.write_text(GRID.replace("runs = 1", "runs = 99999999999"))
    reproduce = ["reproduce", "figure3", "--grid-file", grid, "--out", tmp_path / "out"]
    refused(capsys, tmp_path, *reproduce, expected="grid field 'runs' must be a whole number from 1 to 1000")
    grid.write_text(GRID)
    refused(
        capsys, tmp_path, *reproduce, "--runs", "5000000000", expected="--runs must be a whole number from 1"
    )


# --------------------------------------------------------------------------- tables


def _lists(frame: pd.DataFrame) -> pd.DataFrame:
    return frame.assign(x1=[np.array([1.0, 2.0])] * len(frame))


def _dates(frame: pd.DataFrame) -> pd.DataFrame:
    return frame.assign(x1=pd.Timestamp("2021-01-01") + pd.to_timedelta(frame["hour"], unit="h"))


def _long_site(frame: pd.DataFrame) -> pd.DataFrame:
    return frame.assign(site=frame["site"].replace("C", "C" * 300))


@pytest.mark.parametrize(
    ("name", "edit", "extra", "expected"),
    [
        ("t.parquet", _lists, [], ("t.parquet", "column 'x1'", "nested values", "rows 1, 2")),
        ("t.parquet", _dates, [], ("t.parquet", "column 'x1'", "dates or times", "convert the column")),
        ("t.csv", _long_site, [], ("t.csv", "column 'site'", "longer than 200 bytes", "rows 11")),
        (
            "t.csv",
            _long_site,
            ["--test-site", "C" * 300],
            ("t.csv", "column 'site'", "longer than 200 bytes"),
        ),
    ],
    ids=["parquet-lists", "datetime-covariate", "long-site", "long-test-site"],
)
def test_a_table_column_of_the_wrong_kind_is_refused(name, edit, extra, expected, tmp_path, capsys):
    path = tmp_path / name
    frame = edit(stays_table())
    frame.to_parquet(path) if name.endswith(".parquet") else frame.to_csv(path, index=False)
    out = tmp_path / "out"
    refused(
        capsys,
        tmp_path,
        "collect",
        "--from-table",
        path,
        *TABLE_ARGS,
        *extra,
        "--out",
        out,
        expected=expected,
    )
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_duplicate_column_names_in_a_csv_header_are_refused(tmp_path, capsys):
    path = tmp_path / "t.csv"
    path.write_text(stays_table().to_csv(index=False).replace("x1,x2,s", "x1,x2,x1"))
    argv = [
        "collect",
        "--from-table",
        path,
        "--covariate-prefix",
        "x",
        "--history",
        "2",
        "--out",
        tmp_path / "o",
    ]
    refused(capsys, tmp_path, *argv, expected=("t.csv", "names column(s) ['x1'] more than once"))


def test_a_datetime_hour_column_still_orders_the_rows(tmp_path):
    """Timestamps order the hours as numbers do; only values (covariates, actions) must be numbers."""
    from icil.data.tabular.from_table import transitions_from_table

    frame = stays_table()
    dated = frame.assign(hour=pd.Timestamp("2021-01-01") + pd.to_timedelta(frame["hour"], unit="h"))
    plain, _, _ = transitions_from_table(frame, **TABLE_OPTIONS)
    timed, _, _ = transitions_from_table(dated, **TABLE_OPTIONS)
    np.testing.assert_array_equal(plain.obs, timed.obs)


# --------------------------------------------------------------------------- results tables given to report


@pytest.mark.parametrize("column", ["normalized_return", "return", "acc"])
def test_text_in_a_numeric_results_column_names_the_line(column, tmp_path, capsys):
    values = dict(zip(COLUMNS, OK_ROW.split(","), strict=True))
    values[column] = "lots"
    path = tmp_path / "res" / "figure3" / "cartpole" / "results.csv"
    path.parent.mkdir(parents=True)
    write_schema(path.parent)
    path.write_text(table(",".join(values.values()), OK_ROW))
    expected = (str(path), "line 2", f"column '{column}' holds 'lots', not a number")
    refused(capsys, tmp_path, "report", tmp_path / "res", expected=expected)


# --------------------------------------------------------------------------- the right flag


def test_evaluate_a_policy_that_is_a_file_names_policy(tmp_path, capsys):
    (tmp_path / "afile").write_text("x")
    line = refused(capsys, tmp_path, "evaluate", "--policy", tmp_path / "afile", expected="--policy")
    assert "--out" not in line and "a file, not a policy directory" in line


# --------------------------------------------------------------------------- nothing half-written


def test_collect_into_a_link_to_an_empty_directory_writes_where_it_points(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "empty")
    done = run_icil(capsys, *COLLECT, "--out", str(tmp_path / "link"))
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "link").is_symlink() and (tmp_path / "empty" / "manifest.json").is_file()
    assert len(load_dataset(tmp_path / "link").transitions) > 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty", "link"]  # no staging folder left


@pytest.mark.parametrize("existing", [False, True], ids=["new-out", "empty-out"])
def test_a_stride_that_leaves_no_rows_writes_nothing_and_the_rerun_says_the_same(existing, tmp_path, capsys):
    out = tmp_path / "d"
    if existing:
        out.mkdir()
    argv = [*COLLECT, "--stride", "100000", "--out", out]
    expected = ("stride 100000 (--stride) leaves no transition", "train0")
    assert refused(capsys, tmp_path, *argv, expected=expected) == refused(
        capsys, tmp_path, *argv, expected=expected
    )
    assert out.exists() == existing and (not existing or not any(out.iterdir()))


def test_a_table_split_failing_half_way_leaves_nothing(tmp_path, capsys, monkeypatch):
    """The training sites are saved, the test site fails: neither is left, nor the --out folder."""
    import icil.data.store

    saved = []
    original = icil.data.store.save_dataset

    def second_fails(path, transitions, manifest):
        saved.append(path)
        if len(saved) == 2:
            raise OSError(28, "No space left on device", str(path))
        return original(path, transitions, manifest)

    monkeypatch.setattr(icil.data.store, "save_dataset", second_fails)
    stays_table().to_csv(tmp_path / "t.csv", index=False)
    out = tmp_path / "deep" / "out"
    argv = ["collect", "--from-table", tmp_path / "t.csv", *TABLE_ARGS, "--test-site", "C", "--out", out]
    refused(capsys, tmp_path, *argv, expected="No space left on device")
    assert len(saved) == 2 and not (tmp_path / "deep").exists()  # the parent made for it is gone too


def test_staged_output_refuses_a_directory_filled_meanwhile(tmp_path):
    target = tmp_path / "out"
    with pytest.raises(IcilError, match="directory is not empty"), staged_output(target) as staging:
        (staging / "a").write_text("new")
        target.mkdir()
        (target / "theirs").write_text("x")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"] and [p.name for p in target.iterdir()] == [
        "theirs"
    ]


def test_train_refuses_a_non_empty_directory_that_is_not_a_policy(dataset, tmp_path, capsys):
    argv = ["train", "--method", "bc", "--data", dataset, "--steps", "20", "--out", dataset]
    refused(capsys, tmp_path, *argv, expected=(str(dataset), "directory is not empty", "manifest.json"))


def test_train_refuses_a_manifest_whose_suite_is_a_string(dataset, tmp_path, capsys):
    manifest = json.loads((dataset / "manifest.json").read_text())
    (dataset / "manifest.json").write_text(json.dumps({**manifest, "suite": "cartpole"}))
    argv = ["train", "--method", "bc", "--data", dataset, "--steps", "20", "--out", tmp_path / "p"]
    refused(
        capsys, tmp_path, *argv, expected=("manifest.json", "field 'suite' must be an object", "'cartpole'")
    )


def test_a_trained_policy_is_moved_into_place_whole(dataset, tmp_path, capsys):
    """Into a new --out: the policy's files and nothing else (no staging folder beside it)."""
    out = tmp_path / "p"
    done = run_icil(
        capsys, "train", "--method", "bc", "--data", str(dataset), "--steps", "20", "--out", str(out)
    )
    assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in out.iterdir()) == ["history.csv", "params.msgpack", "policy.json"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data", "p"]


# --------------------------------------------------------------------------- sweeps: errors, columns, warnings


def _grid(tmp_path: Path, text: str = GRID):
    path = tmp_path / "grid.toml"
    path.write_text(text)
    return load_grid("figure3", file=path)


def _done_row(cell, **changes) -> dict:
    """A finished row of ``cell``, as a sweep writes it."""
    return {
        **cell_columns(cell),
        "run": 0,
        "env": "test",
        "return": 20.0,
        "normalized_return": 0.04,
        "wall_s": 1.0,
        "status": "ok",
        "error": "",
        **changes,
    }


def test_a_failed_cell_records_one_line_and_its_traceback_beside_the_table(tmp_path, monkeypatch):
    source = Path(runner.__file__).resolve()

    def broken(cell, saved):
        raise ValueError(f"bad shapes in {source}:12\nsecond line")

    monkeypatch.setattr(runner, "_train_and_evaluate", broken)
    (path,) = run_grid(_grid(tmp_path), tmp_path / "out")
    frame = pd.read_csv(path, keep_default_na=False)
    (error,) = frame["error"]
    assert error == "ValueError: bad shapes in icil/experiments/run/runner.py:12 second line"
    log = (path.parent / ERRORS_LOG).read_text()
    assert "Traceback (most recent call last)" in log and "broken" in log and "bc N=1" in log
    report_directory(tmp_path / "out")
    report = (path.parent / "report.md").read_text()
    assert "ValueError: bad shapes" in report and str(source) not in report


def test_a_resumed_sweep_keeps_a_column_of_the_users(tmp_path):
    grid = _grid(tmp_path)
    (cell,) = grid.cells()
    path = table_path(tmp_path / "out", cell)
    ResultsTable(path).append([_done_row(cell)])
    frame = pd.read_csv(path)
    frame.insert(3, "note", "checked by hand")
    frame.to_csv(path, index=False)
    assert run_grid(grid, tmp_path / "out") == [path]  # nothing to run: the table is merged and reordered
    kept = read_results(path)
    assert list(kept["note"]) == ["checked by hand"] and list(pd.read_csv(path)["note"]) == [
        "checked by hand"
    ]
    ResultsTable(path).append([_done_row(cell, method="other", config_hash="h2")])
    assert list(pd.read_csv(path, keep_default_na=False)["note"]) == ["checked by hand", ""]


def test_a_damaged_last_line_is_warned_about_once(tmp_path, caplog):
    grid = _grid(tmp_path)
    (cell,) = grid.cells()
    path = table_path(tmp_path / "out", cell)
    ResultsTable(path).append([_done_row(cell), _done_row(cell, method="other", config_hash="h2")])
    path.write_text(path.read_text()[:-20])  # a write cut short in the last line
    with caplog.at_level(logging.WARNING):
        assert sweep_plan(grid, tmp_path / "out") == []  # the sweep reads its table three times
        run_grid(grid, tmp_path / "out")
    warnings = [r.getMessage() for r in caplog.records if "dropped" in r.getMessage()]
    assert len(warnings) == 1 and "line 3 dropped (a partial line: a write cut short)" in warnings[0]
    assert len(read_results(path)) == 1


# --------------------------------------------------------------------------- grid files


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ('experiment = "figure3"\n', ("incomplete grid: field(s) suites, methods", "eval_envs missing")),
        (
            GRID + "overrides = { batch_size = [32] }\n",
            "config field 'batch_size' must be one number, got [32]",
        ),
        (
            GRID + "[method_overrides.bc]\nlearning_rate = [0.1]\n",
            "config field 'learning_rate' must be one number",
        ),
        (GRID + "overrides = { hidden_sizes = [[64]] }\n", "'hidden_sizes' must be a list of numbers"),
        (
            GRID + "[selection]\nn_configs = 2\n[selection.space.bc]\nbatch_size = { choice = [[1], 2] }\n",
            ("searched config 1", "config field 'batch_size' must be one number, got [1]"),
        ),
        (GRID + "[suite_options]\nstride = [2]\n", "suite option 'stride' takes one value, got [2]"),
    ],
    ids=[
        "incomplete",
        "overrides-list",
        "method-overrides-list",
        "nested-list",
        "searched-list",
        "suite-option",
    ],
)
def test_a_grid_file_of_the_wrong_form_names_the_field(text, expected, tmp_path, capsys):
    (tmp_path / "grid.toml").write_text(text)
    argv = ["reproduce", "figure3", "--grid-file", tmp_path / "grid.toml", "--out", tmp_path / "out"]
    line = refused(capsys, tmp_path, *argv, expected=expected)
    assert "__init__" not in line and "not supported between" not in line


# --------------------------------------------------------------------------- the one error formatter


def test_an_unexpected_error_is_one_line_and_its_traceback_goes_to_a_log(tmp_path, capsys, monkeypatch):
    import icil.experiments.report.figures

    source = Path(icil.experiments.report.figures.__file__).resolve()

    def crash(directory):
        raise TypeError(f"unsupported operand in {source}")

    monkeypatch.setattr(icil.experiments.report.figures, "report_directory", crash)
    monkeypatch.setenv(LOG_DIR_VARIABLE, str(tmp_path / "logs"))
    (tmp_path / "res").mkdir()
    done = run_icil(capsys, "report", str(tmp_path / "res"))
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 1 and len(lines) == 1, done.stderr
    assert lines[0].startswith("error: TypeError: unsupported operand in icil/experiments/report/figures.py")
    assert str(source) not in done.stderr and "Traceback" not in done.stderr
    (log,) = (tmp_path / "logs").iterdir()
    assert str(log) in lines[0] and "Traceback (most recent call last)" in log.read_text()
    assert list((tmp_path / "res").iterdir()) == []


def test_a_memory_error_is_one_line(tmp_path, capsys, monkeypatch):
    import icil.experiments.report.figures

    def exhausted(directory):
        raise MemoryError

    monkeypatch.setattr(icil.experiments.report.figures, "report_directory", exhausted)
    monkeypatch.setenv(LOG_DIR_VARIABLE, str(tmp_path / "logs"))
    done = run_icil(capsys, "report", str(tmp_path))
    assert done.returncode == 1 and done.stderr.startswith("error: out of memory (MemoryError)"), done.stderr
    assert done.stderr.strip().count("\n") == 0


def test_user_message_keeps_user_paths_and_drops_source_paths():
    source = Path(shutil.__file__).resolve()
    message = user_message(RuntimeError(f"in {source}, reading /data/stays.csv\n  twice"))
    assert message == "RuntimeError: in shutil.py, reading /data/stays.csv twice"
    assert user_message(OSError(36, "File name too long", "/x/y")) == "File name too long: /x/y"
    assert len(user_message(ValueError("x" * 900), limit=100)) == 100
