"""How ``icil results migrate`` rewrites one results folder once it knows what each config hash
becomes (``icil.experiments.results.results_migration`` knows that, and the schema it migrates from).

Each known hash is replaced in ``results.csv``, ``superseded.csv``, ``search.csv``,
``superseded_search.csv``, ``configs.json`` (keys, and each entry's cell with every field and its
method's full config), ``curves/`` (file names and their ``cell`` and ``config_hash``) and
``partial/`` (folder names and each kept config's hash). A results table gets every column of
``ALL_COLUMNS`` (then a user's own); every other field is copied as written, byte for byte. Each
file is replaced atomically, the table last and ``schema.json`` after it.
"""

from __future__ import annotations

import csv
import io
import json
import os
from pathlib import Path
from typing import Any, NamedTuple

from icil.errors import IcilError
from icil.experiments.report.curves import CURVES_FOLDER, SEARCH_FILE
from icil.experiments.results.results_schema import write_schema
from icil.experiments.results.results_table import ALL_COLUMNS, SUPERSEDED_FILE
from icil.experiments.run.sweep_files import CONFIGS_FILE, SUPERSEDED_SEARCH_FILE
from icil.experiments.run.sweep_state import PARTIAL_FOLDER
from icil.experiments.run.trained_configs import FIT_FILE
from icil.experiments.spec.cell import Cell
from icil.io import atomic_write

TABLES = ("results.csv", SUPERSEDED_FILE)


class Target(NamedTuple):
    """What an earlier config hash becomes."""

    new: str
    """The cell's hash today."""
    cell: Cell
    newest: bool
    """Whether it was the cell's newest earlier hash (its ``configs.json`` entry wins)."""


Mapping = dict[str, Target]


def rewrite_folder(
    folder: Path, mapping: Mapping, missing: dict[str, str], write: bool
) -> dict[str, dict[str, int]]:
    """Replace each hash of ``mapping`` in ``folder``'s files and give each table every column
    (``missing``: the value a column that a table lacks means, as written; others empty), where
    ``write``; returns the rows of each hash in each table, read before anything is written."""
    rewritten, seen = {}, {}
    for name in TABLES:
        if (folder / name).is_file():
            seen[name] = {}
            rewritten[folder / name] = _rewrite_table(folder / name, mapping, seen[name], missing)
            _check_one_hash_per_cell(folder / name, mapping, seen[name])
    for name in (SEARCH_FILE, SUPERSEDED_SEARCH_FILE):
        if (folder / name).is_file():
            rewritten[folder / name] = _rewrite_table(folder / name, mapping, {}, None)
    configs = folder / CONFIGS_FILE
    if configs.is_file():
        rewritten[configs] = _migrated_configs(configs, mapping)
    if write:
        _migrate_curves(folder / CURVES_FOLDER, mapping)
        _migrate_partial(folder / PARTIAL_FOLDER, mapping)
        for path in sorted(rewritten, key=lambda p: p.name == "results.csv"):  # the table last
            atomic_write(path, rewritten[path].encode())
        write_schema(folder)
    return seen


def read_csv(path: Path) -> tuple[list[str], list[list[str]]]:
    """A CSV file's header and rows, as written; a row with another number of fields than the
    header (a write cut short, an edit) is refused, so that nothing is migrated by a guess."""
    try:
        rows = list(csv.reader(io.StringIO(path.read_text(encoding="utf-8"), newline="")))
    except (UnicodeDecodeError, csv.Error) as error:
        raise IcilError(f"{path}: not a readable CSV table ({error})") from None
    if not rows:
        raise IcilError(f"{path}: the file is empty; delete it before migrating")
    for line, row in enumerate(rows[1:], start=2):
        if len(row) != len(rows[0]):
            raise IcilError(
                f"{path}: row {line} has {len(row)} fields where the header has {len(rows[0])}; "
                "fix or delete that row before migrating"
            )
    return rows[0], rows[1:]


def read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise IcilError(
            f"{path}: not readable JSON ({error}); fix it or move it away before migrating"
        ) from None


def _rewrite_table(path: Path, mapping: Mapping, seen: dict[str, int], missing: dict[str, str] | None) -> str:
    """``path``'s text with each known hash replaced (the rows of each hash counted in ``seen``)
    and, with ``missing`` (a results table), every column of ``ALL_COLUMNS``, then a user's own."""
    header, records = read_csv(path)
    if "config_hash" not in header:
        raise IcilError(f"{path}: column config_hash missing; is it an icil table?")
    columns = header if missing is None else [*ALL_COLUMNS, *(c for c in header if c not in ALL_COLUMNS)]
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")  # as pandas writes a table
    writer.writerow(columns)
    for record in records:
        row = dict(zip(header, record, strict=True))
        seen[row["config_hash"]] = seen.get(row["config_hash"], 0) + 1
        if row["config_hash"] in mapping:
            row["config_hash"] = mapping[row["config_hash"]].new
        writer.writerow([row.get(column, (missing or {}).get(column, "")) for column in columns])
    return out.getvalue()


def _check_one_hash_per_cell(table: Path, mapping: Mapping, seen: dict[str, int]) -> None:
    """Refuse a table where two earlier hashes of one cell both hold rows: merged under one hash,
    they would be two sets of rows for one cell."""
    by_new: dict[str, list[str]] = {}
    for old in seen:
        if old in mapping:
            by_new.setdefault(mapping[old].new, []).append(old)
    for olds in by_new.values():
        if len(olds) > 1:
            raise IcilError(
                f"{table}: the rows of {mapping[olds[0]].cell.label()} are under {' and '.join(olds)}, "
                "two hashes of one cell; move the rows of one of them away and migrate again"
            )


def _migrated_configs(path: Path, mapping: Mapping) -> str:
    """``configs.json`` with each known hash's entry under today's hash: the cell with every field
    and its method's full config; a model-selection record is kept as it is."""
    configs = read_json(path)
    if not isinstance(configs, dict):
        raise IcilError(f"{path}: expected a JSON object of configs by hash")
    migrated: dict[str, Any] = {}
    for key in sorted(configs, key=lambda k: k in mapping and mapping[k].newest):  # the newest last
        entry = configs[key]
        if key not in mapping:
            migrated.setdefault(key, entry)
            continue
        new, cell, _ = mapping[key]
        search = entry.get("selection", migrated.get(new, {}).get("selection"))
        migrated[new] = {
            "cell": cell.as_json(),
            "method_config": cell.method_config(),
            **({"selection": search} if search is not None else {}),
        }
    return json.dumps(migrated, indent=2, sort_keys=True, default=str) + "\n"  # as record_configs


def _migrate_curves(folder: Path, mapping: Mapping) -> None:
    """``curves/<hash>.json`` and ``.csv`` under today's hash (the JSON's cell and hash too)."""
    stems = sorted({path.stem for path in folder.glob("*.*")}) if folder.is_dir() else []
    for old in stems:
        if old not in mapping or mapping[old].new == old:
            continue
        new, cell, _ = mapping[old]
        source, target = folder / f"{old}.json", folder / f"{new}.json"
        if source.is_file() and not target.exists():
            content = {**read_json(source), "cell": cell.as_json(), "config_hash": new}
            atomic_write(target, (json.dumps(content, indent=1, sort_keys=True, default=str) + "\n").encode())
            source.unlink()
        if (folder / f"{old}.csv").is_file() and not (folder / f"{new}.csv").exists():
            os.replace(folder / f"{old}.csv", folder / f"{new}.csv")


def _migrate_partial(folder: Path, mapping: Mapping) -> None:
    """``partial/<hash>/`` (a stopped cell's kept configs and checkpoint) under today's hash."""
    for path in sorted(folder.iterdir()) if folder.is_dir() else []:
        old = path.name
        if old not in mapping or mapping[old].new == old or (folder / mapping[old].new).exists():
            continue
        new = mapping[old].new
        for fit in sorted(path.glob(f"config_*/{FIT_FILE}")):
            record = json.loads(fit.read_text(encoding="utf-8"))
            if record.get("config_hash") == old:
                atomic_write(
                    fit, (json.dumps({**record, "config_hash": new}, sort_keys=True) + "\n").encode()
                )
        os.replace(path, folder / new)
