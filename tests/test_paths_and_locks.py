"""Shared outputs: two real processes appending to one results table keep every row, a second
sweep into a held directory is refused, a truncated last row runs again, files honour the umask,
and paths built from names stay inside their root."""

from __future__ import annotations

import logging
import os
import re
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pandas as pd
import pytest

from grids import tiny_grid_toml
from icil.errors import IcilError
from icil.experiments.results.results_table import ResultsTable
from icil.experiments.run.runner import run_grid
from icil.experiments.spec.grid import load_grid
from icil.io import atomic_write, check_name, output_lock, resolve_inside, staging_directory
from in_process import run_icil_process

ROWS_PER_WRITER = 25


def row(method: str) -> dict:
    return {
        "experiment": "figure3",
        "suite": "cartpole",
        "method": method,
        "n_traj": 1,
        "run": 0,
        "env": "test",
        "return": 1.0,
        "n_spurious": 3,
        "ablation": "full",
        "config_hash": "h",
        "status": "ok",
        "error": "",
    }


def python(code: str, **kwargs) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", textwrap.dedent(code)], text=True, **kwargs)


def test_two_processes_appending_to_one_table_keep_every_row(tmp_path):
    path, start = tmp_path / "results.csv", tmp_path / "go"
    writer = f"""
        import sys, time
        from pathlib import Path
        from icil.experiments.results.results_table import ResultsTable
        name = sys.argv[1]
        table = ResultsTable(Path({str(path)!r}))  # loaded before the other writer's rows exist
        Path({str(tmp_path)!r}, "ready-" + name).touch()
        while not Path({str(start)!r}).exists():
            time.sleep(0.005)
        for i in range({ROWS_PER_WRITER}):
            table.append([{{**{row("")!r}, "method": f"w{{name}}-{{i}}"}}])
    """
    writers = [
        subprocess.Popen([sys.executable, "-c", textwrap.dedent(writer), name], stderr=subprocess.PIPE)
        for name in ("a", "b")
    ]
    deadline = time.monotonic() + 60
    while len(list(tmp_path.glob("ready-*"))) < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    start.touch()  # both start appending at once
    for process in writers:
        assert process.wait(timeout=120) == 0, process.stderr.read()
    methods = pd.read_csv(path)["method"]
    expected = {f"w{name}-{i}" for name in "ab" for i in range(ROWS_PER_WRITER)}
    assert len(methods) == 2 * ROWS_PER_WRITER and set(methods) == expected


def test_a_second_holder_of_the_output_lock_is_refused_or_waits(tmp_path):
    holder = python(
        f"""
        import sys, time
        from icil.io import output_lock
        with output_lock({str(tmp_path)!r}):
            print("held", flush=True)
            sys.stdin.readline()
            time.sleep(0.5)
        """,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
    )
    assert holder.stdout.readline().strip() == "held"
    refusal = f"{tmp_path}: another sweep (pid {holder.pid}) is writing there"
    with pytest.raises(IcilError, match=re.escape(refusal)), output_lock(tmp_path):
        pass
    holder.stdin.write("release\n")
    holder.stdin.flush()
    asked = time.monotonic()
    with output_lock(tmp_path, wait=True):  # returns once the holder lets go, half a second later
        assert time.monotonic() - asked > 0.4
        with output_lock(tmp_path):  # re-entrant in one process
            pass
    assert holder.wait(timeout=30) == 0


def test_reproduce_refuses_an_output_directory_another_sweep_holds(tmp_path):
    out = tmp_path / "out"
    holder = python(
        f"""
        import sys
        from icil.io import output_lock
        with output_lock({str(out)!r}):
            print("held", flush=True)
            sys.stdin.readline()
        """,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
    )
    assert holder.stdout.readline().strip() == "held"
    command = ["reproduce", "figure3", "--suite", "cartpole", "--methods", "bc", "--out", str(out)]
    done = run_icil_process(*command)
    holder.communicate("release\n", timeout=30)
    assert done.returncode == 2 and f"another sweep (pid {holder.pid})" in done.stderr
    assert done.stderr.strip().count("\n") == 0
    assert not (out / "figure3").exists()


TINY_GRID = tiny_grid_toml(n_traj=[1, 2])


@pytest.fixture(scope="module")
def complete_sweep(tmp_path_factory) -> tuple[Path, Path]:
    """The tiny grid's file and a results root where its sweep has finished (copied by each test)."""
    root = tmp_path_factory.mktemp("complete")
    grid_file = root / "grid.toml"
    grid_file.write_text(TINY_GRID)
    run_grid(load_grid("figure3", file=grid_file), root / "out")
    return grid_file, root / "out"


@pytest.mark.parametrize(
    "damage",
    [
        lambda text: text[: text.rindex(",ok,") + 3],  # a partial line: no newline, a field short
        lambda text: text[:-1].rsplit(",", 2)[0] + "\n",  # a whole line with too few fields
        lambda text: text[: text.rindex(",ok,")] + ",o,\n",  # status cut short
    ],
    ids=["partial-line", "few-fields", "status"],
)
def test_a_truncated_last_row_is_dropped_and_its_cell_runs_again(damage, complete_sweep, tmp_path, caplog):
    grid_file, finished = complete_sweep
    shutil.copytree(finished, tmp_path, dirs_exist_ok=True)
    (path,) = tmp_path.glob("figure3/*/results.csv")
    complete = pd.read_csv(path)
    path.write_text(damage(path.read_text()))
    with caplog.at_level(logging.WARNING):
        table = ResultsTable(path)
    assert len(table.frame) == 1 and "line 3 dropped" in caplog.text
    run_grid(load_grid("figure3", file=grid_file), tmp_path)
    again = pd.read_csv(path)
    assert len(again) == 2 and set(again["status"]) == {"ok"}
    assert list(again["n_traj"]) == list(complete["n_traj"])


def test_damage_before_the_last_row_is_an_error(tmp_path):
    path = tmp_path / "results.csv"
    ResultsTable(path).append([row("a"), row("b")])
    text = path.read_text().replace(",ok,", ",maybe,", 1)
    path.write_text(text)
    with pytest.raises(IcilError, match="line 2: status 'maybe' is not ok or failed"):
        ResultsTable(path)


@pytest.mark.parametrize(
    ("umask", "file_mode", "directory_mode"), [(0o022, 0o644, 0o755), (0o077, 0o600, 0o700)]
)
def test_written_files_honour_the_umask(umask, file_mode, directory_mode, tmp_path):
    done = subprocess.run(
        [
            sys.executable,
            "-c",
            f"import os; os.umask({umask}); from pathlib import Path; from icil.io import atomic_write, "
            f"staging_directory; atomic_write(Path({str(tmp_path / 'f.csv')!r}), b'x'); "
            f"print(staging_directory(Path({str(tmp_path / 'd')!r})))",
        ],
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "f.csv").stat().st_mode & 0o777 == file_mode
    assert Path(done.stdout.strip()).stat().st_mode & 0o777 == directory_mode


def test_atomic_write_replaces_and_leaves_no_temporary_file(tmp_path):
    path = tmp_path / "a.txt"
    atomic_write(path, b"one")
    atomic_write(path, b"two")
    assert path.read_bytes() == b"two" and sorted(p.name for p in tmp_path.iterdir()) == ["a.txt"]
    assert staging_directory(path).name.startswith(".a.txt.")


@pytest.mark.parametrize("name", ["..", "../x", "/abs", "a/b", "", ".hidden", "-flag", "a..b", "x" * 300, 3])
def test_unsafe_names_are_refused(name):
    with pytest.raises(IcilError, match="suite"):
        check_name(name, "suite")


@pytest.mark.parametrize("name", ["cartpole", "icu-hospitals", "figure3", "bc-irm", "a_b.c"])
def test_safe_names_pass(name):
    assert check_name(name, "suite") == name


def test_resolve_inside_refuses_paths_that_leave_the_root(tmp_path):
    root = tmp_path / "root"
    (root / "sub").mkdir(parents=True)
    assert resolve_inside(root, "sub", "f.png") == (root / "sub" / "f.png").resolve()
    (root / "link").symlink_to(tmp_path, target_is_directory=True)
    for parts in (("..", "x"), ("/etc/passwd",), ("sub", "..", "..", "x"), ("link", "x")):
        with pytest.raises(IcilError, match="outside"):
            resolve_inside(root, *parts)
    os.symlink(tmp_path / "victim", root / "sub" / "f2.png")
    with pytest.raises(IcilError, match="outside"):
        resolve_inside(root, "sub", "f2.png")
