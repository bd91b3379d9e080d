"""The experiment runner: resumption after a kill, failed cells, the Ray backend, and the report."""

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from grids import tiny_grid_toml, write_table
from icil.experiments.report.figures import report_directory
from icil.experiments.results.results_table import COLUMNS, ResultsTable, read_results
from icil.experiments.run.runner import run_grid
from icil.experiments.run.sweep_state import partial_folder, saved_configs, sweep_plan
from icil.experiments.run.trained_configs import FIT_FILE, config_folder
from icil.experiments.spec.grid import load_grid
from in_process import run_icil

TINY_GRID = tiny_grid_toml(n_traj=[1, 2], runs=2, episodes=3, eval_envs=["train0", "test"])
TIMING = ["wall_s", "train_s", "eval_s", "code_version"]


@pytest.fixture
def grid_file(tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY_GRID)
    return path


def numbers(path: Path) -> pd.DataFrame:
    return pd.read_csv(path).drop(columns=TIMING)


# about 45 s here (a reference sweep, then a killed one and its resumption, in processes of their own);
# CI keeps the truncated-row resumptions (test_paths_and_locks.py) and SIGTERM to a sweep (test_workers.py)
@pytest.mark.slow
def test_killed_sweep_resumes_to_the_same_table(tmp_path, grid_file):
    reference = tmp_path / "reference"
    run_grid(load_grid("figure3", file=grid_file), reference)
    interrupted = tmp_path / "interrupted"
    command = [
        sys.executable,
        "-m",
        "icil.cli",
        "reproduce",
        "figure3",
        "--grid-file",
        str(grid_file),
        "--out",
        str(interrupted),
        "--jobs",  # one cell at a time, so the kill falls between cells
        "1",
    ]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    table = interrupted / "figure3" / "cartpole" / "results.csv"
    deadline = time.time() + 240
    while not table.exists() and time.time() < deadline:
        time.sleep(0.2)
    process.send_signal(signal.SIGKILL)
    process.wait()
    partial = pd.read_csv(table)
    assert 0 < len(partial) < 8  # killed after the first cell, before the last
    run_grid(load_grid("figure3", file=grid_file), interrupted)
    pd.testing.assert_frame_equal(numbers(table), numbers(reference / "figure3" / "cartpole" / "results.csv"))


def test_a_failing_cell_is_recorded_and_the_sweep_goes_on(tmp_path):
    grid = load_grid(
        "figure3",
        suites=["cartpole"],
        methods=["bc", "no-such-method"],
        n_traj=[1],
        runs=2,
        steps=20,
        episodes=2,
    )
    (path,) = run_grid(grid, tmp_path)
    frame = pd.read_csv(path, keep_default_na=False)
    failed = frame[frame["status"] == "failed"]
    assert len(failed) == 1 and "unknown method 'no-such-method'" in failed["error"].iloc[0]
    assert (frame[frame["method"] == "bc"]["status"] == "ok").sum() == 2
    assert not (path.parent / "partial").exists()  # the done cell's training checkpoint is gone
    # resuming does not redo the failed cell unless asked
    assert ResultsTable(path).finished() == ResultsTable(path).finished(retry_failed=False)
    assert len(ResultsTable(path).finished(retry_failed=True)) == 1


@pytest.mark.slow  # starting a local Ray cluster alone takes about a minute on 2 cores
def test_ray_backend_gives_the_same_rows(tmp_path, grid_file):
    pytest.importorskip("ray")
    local = run_grid(load_grid("figure3", file=grid_file), tmp_path / "local")[0]
    remote = run_grid(load_grid("figure3", file=grid_file), tmp_path / "ray", backend="ray")[0]
    pd.testing.assert_frame_equal(numbers(remote), numbers(local))


def test_report_draws_every_figure(tmp_path):
    source = Path(__file__).parent / "data" / "results"
    target = tmp_path / "results"
    shutil.copytree(source, target)
    for png in target.rglob("*.png"):
        png.unlink()
    written = report_directory(target)
    names = sorted(p.name for p in written)
    for figure in (
        "figure3_cartpole.png",
        "figure5_cartpole.png",
        "figure6_cartpole.png",
        "figure7_cartpole.png",
    ):
        assert figure in names
    for path in written:
        assert path.stat().st_size > (10_000 if path.suffix == ".png" else 200)
    report = (target / "figure3" / "cartpole" / "report.md").read_text()
    assert "| method |" in report and "ICIL" in report.upper()
    # the ICIL-against-best-baseline rows, recomputed here from the table
    rows = pd.read_csv(target / "figure3" / "cartpole" / "results.csv")
    rows = rows[(rows["env"] == "test") & (rows["status"] == "ok")]
    stats = rows.groupby(["n_traj", "method"])["normalized_return"].agg(["mean", "std", "count"])
    stats["sem"] = stats["std"] / np.sqrt(stats["count"])
    for n_traj in sorted(set(rows["n_traj"])):
        baselines = stats.loc[n_traj].drop(index="icil")
        best = baselines["mean"].idxmax()
        icil, baseline = stats.loc[(n_traj, "icil")], baselines.loc[best]
        paired = (
            rows[rows["method"] == "icil"].set_index(["n_traj", "run"])["normalized_return"]
            - rows[rows["method"] == best].set_index(["n_traj", "run"])["normalized_return"]
        )
        gaps = paired.loc[n_traj]
        expected = (
            f"| {n_traj} | {best.upper()} | {baseline['mean']:.3f} ± {baseline['sem']:.3f} | "
            f"{icil['mean']:.3f} ± {icil['sem']:.3f} | {gaps.mean():+.3f} ± {gaps.std() / np.sqrt(len(gaps)):.3f} |"
        )
        assert expected in report


def test_results_table_rejects_foreign_csv(tmp_path):
    path = tmp_path / "results.csv"
    path.write_text("a,b\n1,2\n")
    from icil.errors import IcilError

    with pytest.raises(IcilError, match="column"):
        ResultsTable(path)
    assert list(COLUMNS)[:3] == ["experiment", "suite", "method"]


def test_each_cell_records_its_full_config(tmp_path, grid_file):
    import json

    (path,) = run_grid(load_grid("figure3", file=grid_file), tmp_path)
    configs = json.loads((path.parent / "configs.json").read_text())
    hashes = set(pd.read_csv(path)["config_hash"])
    assert set(configs) == hashes
    entry = next(iter(configs.values()))
    assert entry["method_config"]["steps"] == 30 and entry["method_config"]["hidden_sizes"] == [64, 64]


@pytest.mark.slow  # two 8-cell sweeps, about 30 s; tests/test_workers.py runs --jobs 2 in CI
def test_cells_in_parallel_worker_processes_give_the_same_table(tmp_path, grid_file):
    grid = load_grid("figure3", file=grid_file)
    run_grid(grid, tmp_path / "one", jobs=1)
    run_grid(grid, tmp_path / "two", jobs=2)
    one, two = (numbers(tmp_path / name / "figure3" / "cartpole" / "results.csv") for name in ("one", "two"))
    assert len(one) == 8
    pd.testing.assert_frame_equal(one, two)


COMMITTED = [
    ("figure3", "cartpole"),
    ("figure3", "acrobot"),
    ("figure3", "lunarlander"),
    ("ablations", "cartpole"),
    ("train-test", "cartpole"),
    ("noise", "cartpole"),
]


@pytest.mark.parametrize(("experiment", "suite"), COMMITTED)
def test_the_committed_tables_are_what_a_rerun_keeps(experiment, suite):
    """Every cell of the paper's grids has its rows in results/ under its hash today, so
    `icil reproduce` reruns nothing there; a changed default that makes them stale fails here."""
    table = Path(__file__).parents[1] / "results" / experiment / suite / "results.csv"
    hashes = set(read_results(table)["config_hash"])
    stale = [
        cell.label()
        for cell in load_grid(experiment, suites=[suite]).cells()
        if cell.config_hash() not in hashes
    ]
    assert stale == []


def test_a_selected_cell_does_not_supersede_the_paper_default_one(tmp_path):
    committed = Path(__file__).parents[1] / "results" / "figure3-selected" / "cartpole" / "results.csv"
    rows = pd.read_csv(committed, dtype={"config_hash": str})
    bc_run0 = rows[(rows["method"] == "bc") & (rows["run"] == 0)]
    one_cell = bc_run0[bc_run0["config_hash"] == bc_run0["config_hash"].iloc[0]]
    bc = one_cell.to_dict("records")  # its train-val and oracle rows
    paper = [{**row, "selection": "paper", "config_id": -1, "config_hash": "0" * 12} for row in bc[:1]]
    table = ResultsTable(tmp_path / "results.csv")
    table.append(paper)
    table.append(bc)  # the same cell searched: beside the paper-default rows
    assert len(pd.read_csv(tmp_path / "results.csv")) == 1 + len(bc)
    assert not (tmp_path / "superseded.csv").exists()
    table.append([{**row, "config_hash": "1" * 12} for row in paper])  # the paper cell again, another config
    after = pd.read_csv(tmp_path / "results.csv", dtype={"config_hash": str})
    assert sorted(after["config_hash"]) == sorted([bc[0]["config_hash"]] * len(bc) + ["1" * 12])
    assert pd.read_csv(tmp_path / "superseded.csv", dtype={"config_hash": str})["config_hash"].tolist() == [
        "0" * 12
    ]


def test_plan_lists_the_cells_left_to_run_with_their_recorded_times(tmp_path, capsys):
    committed = Path(__file__).parents[1] / "results" / "figure3-selected" / "cartpole" / "results.csv"
    table = pd.read_csv(committed, dtype={"config_hash": str})
    table = table[~((table["method"] == "bc") & (table["n_traj"] == 1)) & (table["method"] != "icil")]
    copy = write_table(table, tmp_path / "figure3-selected" / "cartpole" / "results.csv")
    written = copy.read_bytes()
    grid = load_grid("figure3-selected", suites=["cartpole"])
    plan = sweep_plan(grid, tmp_path)
    pending = [cell for cell, _ in plan]
    in_table = set(zip(table["method"], table["n_traj"], strict=True))
    assert {(c.method, c.n_traj) for c in pending} == {(c.method, c.n_traj) for c in grid.cells()} - in_table
    estimates = {(cell.method, cell.n_traj): seconds for cell, seconds in plan}
    bc_cells = table[table["method"] == "bc"].groupby("n_traj")["wall_s"].first()
    assert estimates[("bc", 1)] == pytest.approx(bc_cells.median())
    assert all(estimates[("icil", n)] is None for n in grid.n_traj)  # none of its cells in the table

    done = run_icil(
        capsys, "reproduce", "figure3-selected", "--suite", "cartpole", "--out", str(tmp_path), "--plan"
    )
    assert done.returncode == 0, done.stderr
    printed = done.stdout
    assert f"to run: cartpole bc N=1 train-val x8 (about {bc_cells.median() / 60:.0f} min)" in printed
    assert "to run: cartpole icil N=20 train-val x8 (no recorded time)" in printed
    assert f"{len(grid.cells()) - len(pending)} of {len(grid.cells())} cells already in the tables" in printed
    assert copy.read_bytes() == written  # a plan runs nothing and writes nothing
    assert sorted(p.name for p in copy.parent.iterdir()) == ["results.csv", "schema.json"]
    # a cell stopped part way: the plan says how many of its configs a rerun reads back
    icil_cell = next(c for c in pending if c.method == "icil" and c.n_traj == 20)
    for config in (0, 1, 2):
        saved = config_folder(partial_folder(tmp_path, icil_cell), config) / FIT_FILE
        saved.parent.mkdir(parents=True)
        saved.write_text("{}")
    (saved.parent.parent / "config_3").mkdir()  # a save cut short: not counted
    assert saved_configs(tmp_path, icil_cell) == 3
    # ... and the config in training, stopped 4000 updates into its second phase
    progress = saved.parent.parent / "config_3" / "training" / "progress.json"
    progress.parent.mkdir()
    progress.write_text(json.dumps({"phase_index": 1, "steps_done": 4000}))
    printed = run_icil(
        capsys, "reproduce", "figure3-selected", "--suite", "cartpole", "--out", str(tmp_path), "--plan"
    ).stdout
    line = (
        "to run: cartpole icil N=20 train-val x8 (no recorded time; 3 of 8 configs kept from a stopped sweep;"
        " the training of config_3 resumes from update 4000 of phase 2)"
    )
    assert line in " ".join(printed.split())


def test_the_report_names_the_methods_that_do_not_fit_their_training_environment(tmp_path):
    def rows(method: str, n_traj: int, train0: float, experiment: str = "figure3") -> list[dict]:
        base = {column: "" for column in COLUMNS}
        base.update(experiment=experiment, suite="cartpole", method=method, n_traj=n_traj, n_spurious=3)
        base.update(ablation="full", config_hash=f"{method}{n_traj}", status="ok", test_factors="1 1 1")
        return [
            {**base, "run": run, "env": env, "return": 1.0, "normalized_return": value}
            for run in range(2)
            for env, value in (("train0", train0), ("test", 0.5))
        ]

    table = tmp_path / "figure3" / "cartpole" / "results.csv"
    frame = [
        *rows("bc", 1, 1.0),
        *rows("bc", 5, 0.95),
        *rows("valuedice", 5, 0.4),
        *rows("valuedice", 1, 0.3),
    ]
    write_table(frame, table)
    report_directory(tmp_path)
    text = (table.parent / "report.md").read_text()
    assert "Below 0.9 in train0, so not fitting their own training data: VDICE (N = 1, 5)." in text
    write_table([r for r in frame if r["method"] == "bc"], table)
    report_directory(tmp_path)
    assert "Every method reaches 0.9 in train0 at every N." in (table.parent / "report.md").read_text()

    figure6 = tmp_path / "train-test" / "cartpole" / "results.csv"  # figure 6 has train0 rows too
    write_table([*rows("bc", 1, 1.0, "train-test"), *rows("icil", 1, 0.85, "train-test")], figure6)
    report_directory(tmp_path)
    text = (figure6.parent / "report.md").read_text()
    assert "Below 0.9 in train0, so not fitting their own training data: ICIL (N = 1)." in text


def test_the_report_lists_methods_in_registry_order_whatever_order_the_table_has(tmp_path):
    base = {column: "" for column in COLUMNS}
    base.update(experiment="figure3", suite="cartpole", n_traj=5, n_spurious=3, ablation="full")
    base.update(status="ok", test_factors="1 1 1", run=0, env="test", normalized_return=0.5)
    base.update(train_s=1.0, eval_s=1.0)
    table = tmp_path / "figure3" / "cartpole" / "results.csv"
    finished_first = ["icil", "valuedice", "bc-irm", "bc"]  # the order cells happened to finish in
    rows = [{**base, "method": method, "config_hash": method} for method in finished_first]
    write_table(rows, table)
    report_directory(tmp_path)
    lines = (table.parent / "report.md").read_text().splitlines()
    listed = [line.split(" | ")[0].removeprefix("| ") for line in lines if line.startswith("| ")]
    assert listed[1:5] == ["BC", "BC-IRM", "VDICE", "ICIL"]
    assert listed[-4:] == ["bc", "bc-irm", "valuedice", "icil"]  # where the time went
