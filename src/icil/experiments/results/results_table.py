"""``results.csv``: one row per (cell, run, evaluation environment) of an experiment grid, every
column in every row, in the folder's results schema (``icil.experiments.results.results_schema``)."""

from __future__ import annotations

import csv
import logging
import math
from collections.abc import Callable, Sequence
from io import StringIO
from pathlib import Path
from typing import Any

import pandas as pd

from icil.errors import IcilError
from icil.evaluation.metrics import INTERVAL_NAMES
from icil.experiments.results.results_schema import check_schema, write_schema
from icil.experiments.spec.search_space import LABELS
from icil.io import check_name, file_lock, stacked, write_csv

COLUMNS = (
    "experiment",
    "suite",
    "method",
    "n_traj",
    "run",
    "env",
    "return",
    "normalized_return",
    "action_match",
    "acc",
    "auc",
    "apr",
    "n_spurious",
    "ablation",
    "test_factors",
    "config_hash",
    "code_version",
    "wall_s",
    "train_s",
    "eval_s",
    "status",
    "error",
)
SELECTION_COLUMNS: dict[str, Any] = {"selection": "paper", "config_id": -1, "val_loglik": math.nan}
"""The model-selection columns, and the values of a row appended without them: a paper-default
cell, no searched config, no held-out log-likelihood."""
INTERVAL_COLUMNS: dict[str, float] = dict.fromkeys(INTERVAL_NAMES, math.nan)
"""Bootstrap intervals of ACC, AUC and APR (clinical rows); NaN in other rows."""
ALL_COLUMNS = (*COLUMNS, *SELECTION_COLUMNS, *INTERVAL_COLUMNS)
"""Every column icil writes, in its order; a table holds each of them."""
KEY_COLUMNS = ("experiment", "suite", "method", "n_traj", "n_spurious", "ablation", "config_hash")


SUPERSEDED_FILE = "superseded.csv"
"""Beside a results table: rows of cells that were run again with another config."""
STATUSES = ("ok", "failed")
log = logging.getLogger(__name__)


class ResultsTable:
    """``results.csv`` of one experiment and suite, rewritten atomically on every append.

    An append re-reads the table under its lock and merges, so rows that another process added
    since this one loaded it are kept. Every write marks the folder with the current results schema.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.frame = read_results(self.path) if self.path.exists() else _empty()

    def finished(self, retry_failed: bool = False) -> set[tuple]:
        frame = self.frame if not retry_failed else self.frame[self.frame["status"] == "ok"]
        return {row_key(row) for row in frame[list(KEY_COLUMNS)].to_dict("records")}

    def append(self, rows: Sequence[dict[str, Any]]) -> None:
        """Add a cell's rows. Rows of the same cell under another config hash move to
        ``superseded.csv`` beside the table: a table holds one config per cell, and the rows of an
        earlier one are kept. Paper-default and selected rows are different cells."""
        # a row without a choice is a paper-default one (and config_id stays a whole number on disk)
        new = pd.DataFrame([{**SELECTION_COLUMNS, **row} for row in rows], columns=list(ALL_COLUMNS))
        with file_lock(self.path):
            current = read_results(self.path) if self.path.exists() else self.frame
            if not current.empty:
                # A retried failed cell replaces its failed row.
                keys = {row_key(row) for row in rows}
                current = current[~current.apply(lambda r: row_key(r) in keys, axis=1)]
                current = self._supersede(current, rows, {r["config_hash"] for r in rows})
            if new.empty:
                self.frame = current
            elif current.empty:  # its own columns kept (a user's column too)
                self.frame = new.reindex(columns=[*new.columns, *extra_columns(current)])
            else:
                self.frame = pd.concat([current, new], ignore_index=True)
            self._write()

    def _supersede(
        self, current: pd.DataFrame, rows: Sequence[dict[str, Any]], kept: set[str]
    ) -> pd.DataFrame:
        """``current`` without the rows of ``rows``' cells under a hash not in ``kept``, which are
        added to ``superseded.csv`` (under the table's lock, held by the caller)."""
        cells = {_cell_of(row) for row in rows}
        earlier = current.apply(lambda r: _cell_of(r) in cells and r["config_hash"] not in kept, axis=1)
        if not earlier.any():
            return current
        moved = current[earlier]
        path = self.path.with_name(SUPERSEDED_FILE)
        before = read_results(path) if path.exists() else None
        write_csv(stacked(before, moved), path)
        log.warning(
            "%s: %d row(s) of an earlier config of %s moved to %s",
            self.path,
            len(moved),
            ", ".join(sorted({f"{r['method']} N={r['n_traj']}" for _, r in moved.iterrows()})),
            SUPERSEDED_FILE,
        )
        return current[~earlier]

    def reorder(self, order: Callable[[pd.DataFrame], pd.DataFrame]) -> None:
        """Rewrite the table (as on disk, under its lock) with its rows put in ``order``."""
        with file_lock(self.path):
            current = read_results(self.path) if self.path.exists() else self.frame
            self.frame = order(current)
            self._write()

    def _write(self) -> None:
        """The table on disk (atomically), its folder marked with the current results schema (first:
        the table was read in it, or is the folder's first)."""
        write_schema(self.path.parent)
        write_csv(self.frame, self.path)


def _empty() -> pd.DataFrame:
    return pd.DataFrame(columns=list(ALL_COLUMNS))


def extra_columns(frame: pd.DataFrame) -> list[str]:
    """The columns of ``frame`` that icil does not write (a user's own), in their order."""
    return [c for c in frame.columns if c not in ALL_COLUMNS]


NUMBER_COLUMNS = (
    "return",
    "normalized_return",
    "action_match",
    "acc",
    "auc",
    "apr",
    "wall_s",
    "train_s",
    "eval_s",
    "val_loglik",
    *INTERVAL_NAMES,
)
"""Columns of numbers (empty where a row has none)."""
WHOLE_NUMBER_COLUMNS = ("n_traj", "n_spurious", "run", "config_id")
_WARNED: set[tuple] = set()
"""Damaged lines already warned about, with the size and time of their file: one warning each."""


def read_results(path: Path) -> pd.DataFrame:
    """A results table, checked row by row.

    A damaged last row (a partial line, a wrong number of fields, a status other than ok or
    failed: what a write cut short leaves) is dropped with a warning, so its cell runs again;
    damage anywhere else, or a suite or experiment that is not a safe name, is an error. So is a
    table of another results schema than this icil's (``check_schema``: an older one names the
    command that migrates it) and a table without one of ``ALL_COLUMNS``.
    """
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError:
        raise IcilError(f"{path}: not a readable results table (not UTF-8 text)") from None
    if "\0" in text:
        raise IcilError(f"{path}: not a readable results table (binary content)")
    lines = text.splitlines(keepends=True)
    if not lines:
        raise IcilError(f"{path}: the file is empty; delete it to start the table again")
    reader = csv.reader(lines)
    header = next(reader)
    missing = [c for c in COLUMNS if c not in header]
    if missing:
        raise IcilError(f"{path}: column(s) {', '.join(missing)} missing; is it an icil results table?")
    check_schema(path)
    missing = [c for c in ALL_COLUMNS if c not in header]
    if missing:
        raise IcilError(
            f"{path}: column(s) {', '.join(missing)} missing; write every column of a results table"
        )
    records, starts = [], []
    start = reader.line_num
    try:
        for record in reader:
            records.append(record)
            starts.append(start)
            start = reader.line_num
    except csv.Error as error:
        raise IcilError(f"{path}: line {start + 1}: not valid CSV ({error})") from None
    kept = len(lines)
    for index, record in enumerate(records):
        line = starts[index] + 1
        last = index == len(records) - 1
        problem = "a partial line" if last and not text.endswith("\n") else _row_problem(record, header)
        if problem is None:
            for column in ("experiment", "suite"):  # they name folders and files
                check_name(record[header.index(column)], f"{path}: line {line}: {column}")
            value_problem = _value_problem(record, header)
            if value_problem is not None:  # not what a write cut short leaves: the row was edited
                raise IcilError(f"{path}: line {line}: {value_problem}; fix or delete that row")
        elif not last:
            raise IcilError(f"{path}: line {line}: {problem}; fix or delete that row")
        else:
            _warn_once(
                path,
                len(text),
                line,
                f"line {line} dropped ({problem}: a write cut short); its cell runs again",
            )
            kept = starts[index]
    # a hash of digits only (or digits and one "e") must not be read as a number
    frame = pd.read_csv(
        StringIO("".join(lines[:kept])), keep_default_na=False, na_values=[""], dtype={"config_hash": str}
    )
    for column in NUMBER_COLUMNS:  # a 'nan' or 'inf' written by hand reads as text: as a number here
        if not pd.api.types.is_numeric_dtype(frame[column]):
            frame[column] = frame[column].map(lambda v: float(v) if isinstance(v, str) else v).astype(float)
    return frame[[*ALL_COLUMNS, *extra_columns(frame)]]


def _warn_once(path: Path, size: int, line: int, message: str) -> None:
    """Log ``message`` about ``path`` once while the file is unchanged: a sweep reads its table
    several times before it rewrites it."""
    try:
        stamp = path.stat().st_mtime_ns
    except OSError:
        stamp = None
    key = (str(path.resolve()), size, stamp, line)
    if key not in _WARNED:
        _WARNED.add(key)
        log.warning(f"{path}: {message}")


def _row_problem(record: list[str], header: list[str]) -> str | None:
    """What is wrong with one row of a results table, or None."""
    if len(record) != len(header):
        return f"{len(record)} fields where the header has {len(header)}"
    row = dict(zip(header, record, strict=True))
    if row["status"] not in STATUSES:
        return f"status {row['status']!r} is not ok or failed"
    if row["selection"] not in LABELS:
        return f"selection {row['selection']!r} is not one of {', '.join(LABELS)}"
    for column in WHOLE_NUMBER_COLUMNS:
        try:
            int(row[column])
        except ValueError:
            return f"{column} {row[column]!r} is not a whole number"
    return None


def _value_problem(record: list[str], header: list[str]) -> str | None:
    """A column of numbers holding something else (text, a list), in a whole row."""
    row = dict(zip(header, record, strict=True))
    for column in NUMBER_COLUMNS:
        value = row.get(column, "").strip()
        if value:
            try:
                float(value)
            except ValueError:
                return f"column '{column}' holds {value[:40]!r}, not a number"
    return None


def _cell_of(row: Any) -> tuple:
    """A row's cell without its config: a paper-default cell and a selection cell are two cells."""
    selection = row.get("selection", SELECTION_COLUMNS["selection"])  # an appended row may leave it out
    return (*row_key(row)[:-1], selection == SELECTION_COLUMNS["selection"])


def row_key(row: Any) -> tuple:
    return (
        row["experiment"],
        row["suite"],
        row["method"],
        int(row["n_traj"]),
        int(row["n_spurious"]),
        row["ablation"],
        row["config_hash"],
    )
