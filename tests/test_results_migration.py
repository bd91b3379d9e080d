"""The one-off migration of results folders to the current results schema (``icil results migrate``):
on copies of committed schema-1 folders (``tests/data/schema1``), every number kept, the hashes
today's, every cell already done for the grid that wrote it, and a second run a no-op."""

from __future__ import annotations

import csv
import io
import json
import shutil
from pathlib import Path

import pytest

from icil.errors import IcilError
from icil.experiments.results.results_migration import migrate_results, schema1_hashes
from icil.experiments.results.results_schema import RESULTS_SCHEMA_VERSION, SCHEMA_FILE, schema_version
from icil.experiments.results.results_table import ALL_COLUMNS, ResultsTable, read_results
from icil.experiments.run.sweep_state import sweep_plan
from icil.experiments.spec.grid import load_grid
from in_process import run_icil

SCHEMA1 = Path(__file__).parent / "data" / "schema1"
FULL = ("train-test", {"n_traj": [1]})
"""The grid of ``train-test/cartpole``'s cells there (the committed table's N = 1 cells)."""
QUICK = ("train-test", {"quick": True})
ADDED = {"selection": "paper", "config_id": "-1"}
"""What a schema-1 table without the model-selection columns meant; the rest (intervals) empty."""


def table_rows(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    """A CSV's header and rows, each field as written."""
    rows = list(csv.reader(io.StringIO(path.read_text(), newline="")))
    return rows[0], [dict(zip(rows[0], row, strict=True)) for row in rows[1:]]


def files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def grid_cells(experiment: str, options: dict) -> list:
    return load_grid(experiment, suites=["cartpole"], **options).cells()


@pytest.fixture
def migrated(tmp_path):
    """A copy of the schema-1 folders (with a kept config of a stopped cell and a superseded row
    of a config no cell computes today), before and after the migration."""
    before, root = tmp_path / "before", tmp_path / "results"
    shutil.copytree(SCHEMA1, before)
    folder = before / "train-test" / "cartpole"
    header, rows = table_rows(folder / "results.csv")
    bc = next(row["config_hash"] for row in rows if row["method"] == "bc")
    fit = folder / "partial" / bc / "config_0" / "fit.json"
    fit.parent.mkdir(parents=True)
    fit.write_text(json.dumps({"config_hash": bc, "config_id": 0, "val_loglik": [float("nan")]}) + "\n")
    stale = [line for line in (folder / "results.csv").read_text().splitlines() if f",{bc}," in line][:2]
    superseded = [",".join(header), *(line.replace(bc, "0123456789ab") for line in stale)]
    (folder / "superseded.csv").write_text("\n".join(superseded) + "\n")
    shutil.copytree(before, root)
    reports = migrate_results(root)
    return before, root, reports


def test_a_table_of_schema_1_is_refused_with_the_command_that_migrates_it(tmp_path):
    shutil.copytree(SCHEMA1, tmp_path / "results")
    table = tmp_path / "results" / "train-test" / "cartpole" / "results.csv"
    with pytest.raises(IcilError, match=rf"{table}: written in results schema 1.*'icil results migrate "):
        read_results(table)
    experiment, options = FULL
    with pytest.raises(IcilError, match="icil results migrate"):  # a sweep into it: before any work
        sweep_plan(load_grid(experiment, suites=["cartpole"], **options), tmp_path / "results")


def test_every_field_but_the_hash_is_kept_and_the_hashes_are_todays(migrated):
    before, root, _ = migrated
    curves: dict[str, str] = {}  # train-test/cartpole's renamed hashes
    for table, (experiment, options) in (("train-test/cartpole", FULL), ("quick/train-test/cartpole", QUICK)):
        _, old_rows = table_rows(before / table / "results.csv")
        header, rows = table_rows(root / table / "results.csv")
        assert header == list(ALL_COLUMNS) and len(rows) == len(old_rows) > 0
        for old, new in zip(old_rows, rows, strict=True):
            assert {c: new[c] for c in header if c != "config_hash"} == {
                c: old.get(c, ADDED.get(c, "")) for c in header if c != "config_hash"
            }
        cells = {cell.config_hash(): cell for cell in grid_cells(experiment, options)}
        assert {row["config_hash"] for row in rows} == set(cells)
        renamed = {old["config_hash"]: new["config_hash"] for old, new in zip(old_rows, rows, strict=True)}
        curves = curves or renamed
        assert all(old in schema1_hashes(cells[new]) for old, new in renamed.items())
        assert any(old != schema1_hashes(cells[new])[0] for old, new in renamed.items())  # ICIL's earlier one
        configs = json.loads((root / table / "configs.json").read_text())
        old_configs = json.loads((before / table / "configs.json").read_text())
        assert set(configs) == set(cells)
        for old, new in renamed.items():
            assert configs[new]["cell"] == json.loads(json.dumps(cells[new].as_json()))
            recorded = old_configs[old]["method_config"]
            assert {k: v for k, v in configs[new]["method_config"].items() if k in recorded} == recorded
        assert schema_version(root / table) == RESULTS_SCHEMA_VERSION
    # the curves under today's hash, the numbers as they were
    folder, old_folder = root / "train-test" / "cartpole", before / "train-test" / "cartpole"
    for old, new in curves.items():
        assert (folder / "curves" / f"{new}.csv").read_bytes() == (
            old_folder / "curves" / f"{old}.csv"
        ).read_bytes()
        content = json.loads((folder / "curves" / f"{new}.json").read_text())
        old_content = json.loads((old_folder / "curves" / f"{old}.json").read_text())
        assert content["fits"] == old_content["fits"] and content["config_hash"] == new
        assert not (folder / "curves" / f"{old}.json").exists()


def test_a_stopped_cells_kept_configs_move_and_an_unknown_config_stays(migrated):
    before, root, reports = migrated
    folder = root / "train-test" / "cartpole"
    bc = next(c for c in grid_cells(*FULL) if c.method == "bc")
    (old,) = [h for h in (p.name for p in (before / "train-test/cartpole/partial").iterdir())]
    fit = json.loads((folder / "partial" / bc.config_hash() / "config_0" / "fit.json").read_text())
    assert fit["config_hash"] == bc.config_hash() and not (folder / "partial" / old).exists()
    _, superseded = table_rows(folder / "superseded.csv")
    assert {row["config_hash"] for row in superseded} == {"0123456789ab"}  # no cell computes it: kept
    (report,) = [r for r in reports if r.folder == folder]
    assert report.unknown == {"results.csv": {}, "superseded.csv": {"0123456789ab": 2}}
    assert "1 hash(es) of 2 rows in superseded.csv left as they are" in report.line(root)


def test_after_the_migration_the_grid_finds_every_cell_done(migrated):
    _, root, _ = migrated
    for (experiment, options), out in ((FULL, root), (QUICK, root / "quick")):
        grid = load_grid(experiment, suites=["cartpole"], **options)
        assert len(grid.cells()) > 0 and sweep_plan(grid, out) == []


def test_a_second_migration_changes_nothing(migrated, capsys):
    _, root, reports = migrated
    assert [r.state for r in reports] == ["migrated", "migrated"]
    written = files(root)
    done = run_icil(capsys, "results", "migrate", str(root))
    assert done.returncode == 0, done.stderr
    assert files(root) == written
    assert "quick/train-test/cartpole: current" in done.stdout
    assert "0 of 2 results folders migrated to results schema 2" in done.stdout


def test_a_dry_run_writes_nothing_and_a_foreign_table_is_skipped(tmp_path, capsys):
    root = tmp_path / "results"
    shutil.copytree(SCHEMA1, root)
    (root / "diagnosis").mkdir()
    (root / "diagnosis" / "results.csv").write_text("suite,variant,method\ncartpole,id,bc\n")
    written = files(root)
    done = run_icil(capsys, "results", "migrate", str(root), "--dry-run")
    assert done.returncode == 0, done.stderr
    assert files(root) == written and not list(root.rglob(SCHEMA_FILE))
    assert "train-test/cartpole: 2 config hashes migrated (40 rows in results.csv)" in done.stdout
    assert "diagnosis: skipped (not a grid's results table)" in done.stdout
    assert "2 of 3 results folders would be migrated" in done.stdout


@pytest.mark.parametrize("source", ["_builtin_hashes", "_recorded_hashes"])
def test_either_the_built_in_grids_or_the_records_beside_a_table_name_its_cells(
    source, tmp_path, monkeypatch
):
    """A cell of a grid run with other options than the built-in one (``--episodes 100``) is known
    by its record in configs.json and curves/; a table without records, by the built-in grids."""
    from icil.experiments.results import results_migration

    monkeypatch.setattr(results_migration, source, lambda *args: {})
    root = tmp_path / "results"
    shutil.copytree(SCHEMA1, root)
    migrate_results(root)
    for (experiment, options), out in ((FULL, root), (QUICK, root / "quick")):
        assert sweep_plan(load_grid(experiment, suites=["cartpole"], **options), out) == []


def test_a_write_marks_the_folder_and_a_newer_schema_is_refused(tmp_path):
    path = tmp_path / "figure3" / "cartpole" / "results.csv"
    ResultsTable(path).append([])  # an empty table, as a sweep that ran nothing leaves it
    assert schema_version(path.parent) == RESULTS_SCHEMA_VERSION and read_results(path).empty
    (path.parent / SCHEMA_FILE).write_text('{"results_schema": 3}\n')
    with pytest.raises(IcilError, match="results schema 3 by a newer icil"):
        read_results(path)
    with pytest.raises(IcilError, match="newer than this icil's"):
        migrate_results(tmp_path)


def test_a_schema1_config_with_icils_removed_grad_clip_norm_off_maps_to_todays_cell():
    """The calibrated CartPole ICIL cell at N = 20 was trained while ICIL had ``grad_clip_norm``
    (off, 0.0) and not yet ``rep_norm`` or ``dyn_learning_rate``: its recorded hash is one of the
    cell's schema-1 hashes, so the migration keeps its 30 runs."""
    from icil.experiments.results.results_migration import _recorded_cell

    laws = [[["name", "inside"], ["uniform", [1.0, 2.0]]], [["name", "beyond"], ["uniform", [2.0, 4.0]]]]
    laws.append([["fixed", -1.0], ["name", "flip"]])
    record = {
        "ablation": "full", "episodes": 300, "eval_envs": ["train0", "test", "test-inside", "test-beyond", "test-flip"],
        "experiment": "calibrated", "method": "icil", "n_spurious": 3, "n_traj": 20, "overrides": [], "runs": 30,
        "steps": 10000, "suite": "cartpole", "suite_options": [["noise_std", 0.001], ["test_laws", laws]],
    }  # fmt: skip
    cell = _recorded_cell(record)
    assert cell is not None and "cf2dfb0d3f18" in schema1_hashes(cell)
    assert cell.config_hash() != "cf2dfb0d3f18"
