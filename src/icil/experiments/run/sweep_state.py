"""Where a sweep into an output folder stands: each cell's results table, the cells not yet in
their tables (what a sweep would run, and what they may cost), and the partial work a stopped
sweep left of its cells (a selection cell's trained configs, a training checkpoint).

A cell is done when its table holds rows under its key and its config hash.
"""

from __future__ import annotations

import contextlib
import shutil
from collections.abc import Sequence
from pathlib import Path

import pandas as pd

from icil.experiments.results.results_table import KEY_COLUMNS, ResultsTable
from icil.experiments.run.trained_configs import TRAINING_FOLDER, kept_configs
from icil.experiments.spec.cell import Cell
from icil.experiments.spec.grid import Grid, experiment_folder
from icil.io import resolve_inside


def cell_key(cell: Cell) -> tuple:
    """What names the cell's rows in its results table: its key and its config hash."""
    return (*cell.key, cell.config_hash())


PARTIAL_FOLDER = "partial"
"""Beside a results table: ``partial/<config_hash>/``, the configs a selection cell has trained so
far and the checkpoint of the training in progress; removed once the cell's rows are in the table."""


EVALUATION_FOLDER = "evaluation"
"""In a cell's ``partial`` folder: the rows of a long evaluation (games on pixels) finished so far."""


def partial_folder(out: Path, cell: Cell) -> Path:
    """Where a sweep into ``out`` keeps ``cell``'s trained configs until the cell is done."""
    return resolve_inside(table_path(out, cell).parent, PARTIAL_FOLDER, cell.config_hash())


def saved_configs(out: Path, cell: Cell) -> int:
    """How many of ``cell``'s configs a stopped sweep into ``out`` has kept (``partial_folder``)."""
    return kept_configs(partial_folder(out, cell))


def saved_training(out: Path, cell: Cell) -> tuple[str, int, int] | None:
    """Where a stopped sweep into ``out`` left ``cell``'s training in progress: the folder of its
    checkpoint (relative to the cell's), its phase index and the updates done in that phase."""
    from icil.engine.checkpoint import PROGRESS_FILE, saved_progress

    folder = partial_folder(out, cell)
    for progress_file in sorted(folder.glob(f"**/{TRAINING_FOLDER}/{PROGRESS_FILE}")):
        progress = saved_progress(progress_file.parent)
        if progress is not None:
            return (str(progress_file.parent.parent.relative_to(folder)), *progress)
    return None


def remove_partial(folder: Path) -> None:
    """A done cell's saved configs, and the ``partial`` folder once no cell has any."""
    shutil.rmtree(folder, ignore_errors=True)
    with contextlib.suppress(OSError):  # another cell's configs are still there
        folder.parent.rmdir()


def table_path(out: Path, cell: Cell) -> Path:
    """``OUT/<experiment folder>/[<variant>-k<k>/]<suite>/results.csv``: a grid variant's table is
    its own; the experiment's folder is its name, or ``EXPERIMENT_FOLDERS``' (table 2's)."""
    return resolve_inside(
        out, *experiment_folder(cell.experiment), *cell.table_folder, cell.suite, "results.csv"
    )


def results_tables(out: Path, cells: Sequence[Cell]) -> dict[Path, ResultsTable]:
    """The results table of each of ``cells`` in ``out``, by path (cells share a table)."""
    return {path: ResultsTable(path) for path in dict.fromkeys(table_path(out, cell) for cell in cells)}


def pending_cells(
    out: Path, cells: Sequence[Cell], tables: dict[Path, ResultsTable], retry_failed: bool
) -> list[Cell]:
    """The cells not yet in their tables (nor failed there, unless ``retry_failed``)."""
    finished = {path: table.finished(retry_failed) for path, table in tables.items()}
    return [cell for cell in cells if cell_key(cell) not in finished[table_path(out, cell)]]


def sweep_plan(grid: Grid, out: Path, retry_failed: bool = False) -> list[tuple[Cell, float | None]]:
    """The cells of ``grid`` that a sweep into ``out`` would run (those not yet in their tables),
    each with the median wall time of its method's cells already in its table (under the same
    selection rule): what it may cost on the machine that ran those, or None where there are none."""
    cells = grid.cells()
    tables = results_tables(out, cells)
    medians = {path: _median_cell_seconds(table.frame) for path, table in tables.items()}
    return [
        (cell, medians[table_path(out, cell)].get((cell.method, cell.selection is not None)))
        for cell in pending_cells(out, cells, tables, retry_failed)
    ]


def _median_cell_seconds(frame: pd.DataFrame) -> dict[tuple[str, bool], float]:
    """(method, selected?) -> the median wall time of the table's finished cells of that kind."""
    ok = frame[frame["status"] == "ok"].assign(selected=lambda rows: rows["selection"] != "paper")
    per_cell = ok.groupby([*KEY_COLUMNS, "selected"])["wall_s"].first()
    return per_cell.groupby(["method", "selected"]).median().to_dict()
