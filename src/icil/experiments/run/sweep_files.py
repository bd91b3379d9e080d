"""The files a sweep keeps beside each results table: ``configs.json`` (each cell's full config
and, for a model-selection cell, its search and choices), ``search.csv`` (a selection cell's
scores per config and run), ``errors.log`` (each failed cell's traceback) and every cell's
training curves: ``curves/<config_hash>.json`` (with the cell's config) and
``curves/<config_hash>.csv`` (one row per chunk, config and run; see ``icil.experiments.report.curves``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from icil.errors import IcilError, write_log
from icil.experiments.report.curves import CURVES_FOLDER, write_curves_csv
from icil.experiments.results.results_table import KEY_COLUMNS
from icil.experiments.run.sweep_state import cell_key
from icil.experiments.spec.cell import Cell
from icil.io import atomic_write, file_lock, resolve_inside, stacked, write_csv

CONFIGS_FILE = "configs.json"
ERRORS_LOG = "errors.log"
"""Beside a results table: the full traceback of each failed cell (its row's ``error`` is one line)."""


def record_failure(path: Path, cell: Cell, text: str) -> None:
    """Append a failed cell's label, config hash and traceback to ``errors.log``."""
    with file_lock(path):
        write_log(path, f"{cell.label()} (config {cell.config_hash()})", text)


def record_configs(path: Path, cells: Sequence[Cell], searches: dict[str, Any] | None = None) -> None:
    """Add the cells' full method configs to ``configs.json`` (keyed by config hash) beside their table,
    with ``searches[hash]`` (a selection cell's search and choices) or the search recorded before."""
    with file_lock(path):
        configs = _read_configs(path)
        for cell in cells:
            key = cell.config_hash()
            search = (searches or {}).get(key, configs.get(key, {}).get("selection"))
            configs[key] = {
                "cell": cell.as_json(),
                "method_config": cell.method_config(),
                **({"selection": search} if search is not None else {}),
            }
        atomic_write(
            path, (json.dumps(_finite(configs), indent=2, sort_keys=True, default=str) + "\n").encode()
        )


def _finite(value: Any) -> Any:
    """``value`` with every non-finite float as None: JSON has no NaN (a diverged config has some)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


def record_curves(
    folder: Path,
    cell: Cell,
    curves: list[dict[str, Any]],
    search_rows: Sequence[dict[str, Any]] | None = None,
) -> None:
    """``curves/<config_hash>.json`` and ``.csv``: the cell's training curves (per chunk, per run;
    in the CSV, ``selected`` marks each run's chosen config, from a selection cell's ``search_rows``)."""
    path = resolve_inside(folder, CURVES_FOLDER, f"{cell.config_hash()}.json")
    content = {"cell": cell.as_json(), "config_hash": cell.config_hash(), "fits": curves}
    atomic_write(path, (json.dumps(_finite(content), indent=1, sort_keys=True, default=str) + "\n").encode())
    write_curves_csv(folder, cell.config_hash(), curves, search_rows)


SUPERSEDED_SEARCH_FILE = "superseded_search.csv"
"""Beside ``search.csv``: the searches of cells that were run again with another config."""


def record_search(path: Path, cell: Cell, rows: Sequence[dict[str, Any]]) -> None:
    """Put a selection cell's rows (one per config and run) into ``search.csv``, replacing its old
    ones. The search of an earlier config of the cell (another hash than the cell's, as in
    ``superseded.csv``) moves to ``superseded_search.csv``: ``search.csv`` holds one search per cell."""
    key = dict(zip(KEY_COLUMNS, cell_key(cell), strict=True))
    new = pd.DataFrame([{**key, **row} for row in rows])
    with file_lock(path):
        current = _read_search(path)
        if current is not None and not current.empty:
            same_cell = np.logical_and.reduce([current[name] == key[name] for name in KEY_COLUMNS[:-1]])
            earlier = same_cell & (current["config_hash"] != key["config_hash"])
            if earlier.any():
                superseded = path.with_name(SUPERSEDED_SEARCH_FILE)
                write_csv(stacked(_read_search(superseded), current[earlier]), superseded)
            current = current[~same_cell]
        write_csv(stacked(current, new), path)


def _read_search(path: Path) -> pd.DataFrame | None:
    if not path.exists():
        return None
    try:
        frame = pd.read_csv(path, dtype={"config_hash": str})
    except (UnicodeDecodeError, pd.errors.ParserError, pd.errors.EmptyDataError) as error:
        raise IcilError(
            f"{path}: not a readable search table ({error}); move it away to start it anew"
        ) from None
    if "config_hash" not in frame:
        raise IcilError(f"{path}: column config_hash missing; is it an icil search table?")
    return frame


def _read_configs(path: Path) -> dict[str, Any]:
    if not path.exists():
        return {}
    try:
        configs = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise IcilError(
            f"{path}: not a readable configs file ({error}); move it away to start it anew"
        ) from None
    if not isinstance(configs, dict):
        raise IcilError(f"{path}: expected a JSON object of configs by hash, got {type(configs).__name__}")
    return configs
