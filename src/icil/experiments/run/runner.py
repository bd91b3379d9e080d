"""A resumable runner for experiment grids, in-process or on a Ray cluster.

Each cell trains its runs together (seeds vmapped), evaluates every learnt policy, and appends one
row per (run, evaluation environment) to ``<out>/<experiment>/<suite>/results.csv``. The table is
rewritten atomically after each cell, so a killed sweep loses at most the cell in progress and
resumes by skipping the cells already in the table. A cell that fails (an exception, a NaN) is
recorded with status ``failed`` and its error, and the sweep goes on.

Where a sweep stands (the tables, the cells still to run, a stopped cell's partial work) is
``icil.experiments.run.sweep_state``; the files beside each table are ``icil.experiments.run.sweep_files``.
"""

from __future__ import annotations

import functools
import math
import os
import time
from collections.abc import Callable, Iterator, Sequence
from multiprocessing.connection import wait
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pandas as pd

from icil.errors import MAX_MESSAGE, IcilError, traceback_text, user_message
from icil.experiments.report.curves import SEARCH_FILE
from icil.experiments.results.results_table import row_key
from icil.experiments.run.suites import experiment_suite
from icil.experiments.run.sweep_files import (
    CONFIGS_FILE,
    ERRORS_LOG,
    record_configs,
    record_curves,
    record_failure,
    record_search,
)
from icil.experiments.run.sweep_state import (
    EVALUATION_FOLDER,
    cell_key,
    partial_folder,
    pending_cells,
    remove_partial,
    results_tables,
    table_path,
)
from icil.experiments.run.trained_configs import TRAINING_FOLDER
from icil.experiments.spec.cell import Cell
from icil.experiments.spec.grid import Grid
from icil.io import output_lock
from icil.runtime.backend import available_cores, cpu_shares
from icil.runtime.workers import WorkerProcess
from icil.version import code_version


class CellOutput(NamedTuple):
    """What a cell sends back to the one process that writes the sweep's files."""

    rows: list[dict[str, Any]]
    curves: list[dict[str, Any]] | None
    """Per trained config: ``config_id``, ``overrides``, ``history`` (``FitResult.history``) and,
    in a selection cell, ``final`` training and held-out scores per run."""
    search: dict[str, Any] | None
    """A selection cell's ``record`` (for configs.json) and ``rows`` (for search.csv)."""
    traceback: str | None = None
    """A failed cell's full traceback, for ``errors.log`` beside its table."""


def cell_columns(cell: Cell) -> dict[str, Any]:
    """The columns that every row of ``cell`` shares in its results table."""
    return {
        "experiment": cell.experiment,
        "suite": cell.suite,
        "method": cell.method,
        "n_traj": cell.n_traj,
        "n_spurious": cell.n_spurious,
        "ablation": cell.ablation,
        "config_hash": cell.config_hash(),
        "code_version": code_version(),
        "selection": cell.selection.rule if cell.selection else "paper",
        "config_id": -1,
        "val_loglik": math.nan,
    }


def run_cell(cell: Cell, saved: Path | None = None) -> CellOutput:
    """Train and evaluate one cell; never raises (a failure becomes a ``failed`` row). A selection
    cell keeps each trained config in ``saved`` and resumes from those found there; any cell keeps
    a checkpoint of the training in progress there, and resumes from it."""
    started = time.perf_counter()
    base = cell_columns(cell)
    try:
        rows, train_s, curves, search = _train_and_evaluate(cell, saved)
        if any(not np.isfinite(row.get("return", 0.0)) for row in rows):
            raise IcilError("evaluation returned non-finite returns")
    except Exception as error:  # a failed cell is recorded, and the sweep goes on
        failed = {
            **base,
            "run": -1,
            "env": "",
            "wall_s": round(time.perf_counter() - started, 2),
            "status": "failed",
            # what a user reads: one line, no traceback; the traceback goes to the log beside the table
            "error": user_message(error, MAX_MESSAGE),
        }
        return CellOutput([failed], None, None, traceback_text(error))
    wall = time.perf_counter() - started
    timing = {"wall_s": round(wall, 2), "train_s": round(train_s, 2), "eval_s": round(wall - train_s, 2)}
    return CellOutput(
        [{**base, **row, **timing, "status": "ok", "error": ""} for row in rows], curves, search
    )


Trained = tuple[list[dict[str, Any]], float, list[dict[str, Any]] | None, dict[str, Any] | None]
"""A cell's rows (without the shared columns), training seconds, curves and search record."""


def _train_and_evaluate(cell: Cell, saved: Path | None) -> Trained:
    """Train ``cell``'s method on its suite's data and score it, whichever suite it is."""
    from icil.engine.checkpoint import TrainingCheckpoint
    from icil.engine.training import fit
    from icil.methods import build_method
    from icil.methods.method import DataSpec
    from icil.policy.trained import from_fit

    started = time.perf_counter()
    suite = experiment_suite(cell)
    reference = suite.reference_rows(cell)  # read off the data: nothing to select
    if reference is not None:
        return reference, 0.0, None, None
    if cell.selection is not None:
        searched = suite.search(cell, saved)
        search = {"record": searched.outcome.record(cell), "rows": searched.outcome.search_rows()}
        return searched.rows, searched.train_s, searched.outcome.curves(), search
    seeds = list(range(cell.runs))
    datasets = suite.training_data(cell)
    learner = build_method(cell.learner, DataSpec.of(datasets[0]), cell.method_overrides())
    checkpoint = None if saved is None else TrainingCheckpoint(saved / TRAINING_FOLDER)
    result = fit(learner, datasets, seeds, checkpoint=checkpoint)
    _check_finite(result.history)
    train_s = time.perf_counter() - started
    curves = [{"config_id": -1, "overrides": {}, "history": result.history}]
    policy = from_fit(learner, result.state, tuple(seeds), {"suite": suite.to_json()})
    return (
        suite.evaluate(policy, cell, None if saved is None else saved / EVALUATION_FOLDER),
        train_s,
        curves,
        None,
    )


def _check_finite(history: list[dict[str, Any]]) -> None:
    for entry in history:
        for name, values in entry.items():
            if name in ("phase", "step"):
                continue
            if not np.isfinite(np.asarray(values, dtype=np.float64)).all():
                raise IcilError(f"non-finite '{name}' in phase {entry['phase']} by step {entry['step']}")


CellHook = Callable[[Cell, list[dict[str, Any]], int, int], None]
"""Called after each cell with (cell, its rows, cells done, cells to do); a selection cell's oracle
rows (an upper bound, not a result) are left out."""


def run_grid(
    grid: Grid,
    out: Path,
    backend: str = "local",
    address: str | None = None,
    retry_failed: bool = False,
    on_cell: CellHook | None = None,
    jobs: int = 1,
    wait: bool = False,
) -> list[Path]:
    """Run every cell of ``grid`` not yet in its results table; returns the tables written.

    ``jobs`` cells are in flight at once on the local backend, each in a worker process with its
    share of the cores (``available_cores() // jobs``); this process is the one writer of the
    tables, and rows are written as cells finish, then put in grid order. The numbers do not
    depend on ``jobs``. The sweep holds ``output_lock(out)``: a second sweep into ``out`` is
    refused (or waits, with ``wait``).
    """
    if jobs < 1:
        raise IcilError(f"jobs must be at least 1, got {jobs}")
    if backend not in ("local", "ray"):
        raise IcilError(f"unknown backend '{backend}'; choose local or ray")
    with output_lock(out, wait=wait):
        return _run_grid_locked(grid, out, backend, address, retry_failed, on_cell, jobs)


def _run_grid_locked(
    grid: Grid,
    out: Path,
    backend: str,
    address: str | None,
    retry_failed: bool,
    on_cell: CellHook | None,
    jobs: int,
) -> list[Path]:
    cells = grid.cells()
    tables = results_tables(out, cells)
    pending = pending_cells(out, cells, tables, retry_failed)
    runners = {
        "local": functools.partial(_run_local, saved=functools.partial(partial_folder, out), jobs=jobs),
        "ray": functools.partial(_run_ray, address=address),
    }
    for done, (cell, output) in enumerate(runners[backend](pending), start=1):
        path = table_path(out, cell)
        # the cell's files before its rows: a cell in the table has its curves and search
        if output.curves is not None:
            record_curves(path.parent, cell, output.curves, output.search["rows"] if output.search else None)
        if output.search is not None:
            record_search(path.with_name(SEARCH_FILE), cell, output.search["rows"])
        if output.traceback is not None:
            record_failure(path.with_name(ERRORS_LOG), cell, output.traceback)
        tables[path].append(output.rows)
        searches = {cell.config_hash(): output.search["record"]} if output.search else None
        record_configs(path.with_name(CONFIGS_FILE), [cell], searches)
        if output.rows[0]["status"] == "ok":  # a failed cell keeps them for --retry-failed
            remove_partial(partial_folder(out, cell))
        if on_cell is not None:
            on_cell(cell, [r for r in output.rows if r["selection"] != "oracle"], done, len(pending))
    for table in tables.values():
        table.append([])  # merges what is on disk; writes the table even when nothing ran
        table.reorder(lambda frame: _in_grid_order(frame, cells))
    for path, table in tables.items():  # cells finished by an earlier sweep too (with today's hash)
        finished = table.finished()
        done_here = [c for c in cells if table_path(out, c) == path and cell_key(c) in finished]
        if done_here:
            record_configs(path.with_name(CONFIGS_FILE), done_here)
    return list(tables)


def _in_grid_order(frame: pd.DataFrame, cells: Sequence[Cell]) -> pd.DataFrame:
    """Rows sorted by their cell's place in the grid (a stable sort; rows of other cells last)."""
    if frame.empty:
        return frame
    place = {cell_key(cell): index for index, cell in enumerate(cells)}
    order = frame.apply(lambda row: place.get(row_key(row), len(place)), axis=1)
    return frame.iloc[np.argsort(order.to_numpy(), kind="stable")].reset_index(drop=True)


CELL_WORKER = "icil.experiments.run.cell_worker"


def _run_local(
    cells: Sequence[Cell], saved: Callable[[Cell], Path], jobs: int
) -> Iterator[tuple[Cell, CellOutput]]:
    """Cells in this process (``jobs == 1``), or ``jobs`` at a time in worker processes; a
    selection cell keeps its trained configs in ``saved(cell)``."""
    if jobs == 1 or len(cells) <= 1:
        for cell in cells:
            yield cell, run_cell(cell, saved(cell))
        return
    cores = str(max(1, available_cores() // jobs))
    workers = [
        WorkerProcess(CELL_WORKER, {"ICIL_CORES": cores, "ICIL_CPUS": ",".join(map(str, cpus))})
        for cpus in cpu_shares(jobs)[: len(cells)]
    ]
    busy: dict[WorkerProcess, Cell] = {}
    try:
        queue = list(reversed(cells))
        for worker in workers:
            busy[worker] = queue.pop()
            worker.send((busy[worker], saved(busy[worker])))
        while busy:
            for worker in wait(list(busy)):
                cell = busy.pop(worker)
                yield cell, worker.recv()
                if queue:
                    busy[worker] = queue.pop()
                    worker.send((busy[worker], saved(busy[worker])))
    finally:
        for worker in workers:  # a worker still busy here was interrupted: its cell is not wanted
            if worker in busy:
                worker.interrupt()  # it keeps its training's last finished chunk, to resume from
            else:
                worker.stop()


def _run_ray(cells: Sequence[Cell], address: str | None) -> Iterator[tuple[Cell, CellOutput]]:
    try:
        import ray
    except ImportError:
        raise IcilError("the Ray backend needs ray: pip install 'icil[ray]'") from None
    if not cells:
        return
    started_here = not ray.is_initialized()
    if started_here:
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=os.cpu_count(), include_dashboard=False, log_to_driver=False)
    try:
        # each task gets one core's share, like a local job; a cluster's nodes need not share
        # the sweep's disk, so a Ray cell keeps no partial configs
        remote = ray.remote(num_cpus=1, runtime_env={"env_vars": {"ICIL_CORES": "1"}})(run_cell)
        futures = {remote.remote(cell): cell for cell in cells}
        # Yield in grid order so a table is the same whichever cell finishes first.
        results: dict[Any, CellOutput] = {}
        order = list(futures)
        next_index = 0
        while next_index < len(order):
            ready, _ = ray.wait([f for f in order[next_index:] if f not in results], num_returns=1)
            for future in ready:
                results[future] = ray.get(future)
            while next_index < len(order) and order[next_index] in results:
                future = order[next_index]
                yield futures[future], results.pop(future)
                next_index += 1
    finally:
        if started_here:
            ray.shutdown()
