"""The one-off migration of results folders to ``RESULTS_SCHEMA_VERSION`` (``icil results migrate``).

This module exists for that migration alone and is the one place that knows results schema 1
(every folder written before ``schema.json``): there, a cell's config hash left the cell's empty
``selection``, ``variant`` and ``suite_options`` out, a cell also kept the hashes it had before
each of its method's later config fields existed (``_SCHEMA1_ADDED_FIELDS``, once the methods'
``ADDED_FIELDS``), and a table could lack the model-selection and interval columns. No sweep uses
it; once the committed results are migrated it can go.

Each results folder under the directory (one holding a grid's ``results.csv``) is migrated in
place: a row's schema-1 hash becomes its cell's hash today (``Cell.config_hash``) where a known
cell computes it, either a cell of a built-in grid (every experiment, quick or not, paper or
selected, on each suite) or a cell recorded beside the table (``configs.json``, ``curves/*.json``)
whose fields compute the hash it is recorded under; ``icil.experiments.results.results_rewrite`` then
replaces it in every file of the folder and gives the tables every column (a table from before
model selection or intervals: paper-default rows, no bounds), every other field copied as
written. Hashes that no known cell computes (a superseded config, a grid changed since) stay as
they are, and are reported. ``schema.json`` is written last, so the migration can be run again
after an interruption; on a migrated folder it changes nothing.
"""

from __future__ import annotations

import contextlib
import itertools
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from icil.errors import IcilError
from icil.experiments.report.curves import CURVES_FOLDER
from icil.experiments.results.results_rewrite import Mapping, Target, read_csv, read_json, rewrite_folder
from icil.experiments.results.results_schema import RESULTS_SCHEMA_VERSION, schema_version
from icil.experiments.results.results_table import COLUMNS
from icil.experiments.run.sweep_files import CONFIGS_FILE
from icil.experiments.spec.cell import Cell, content_digest
from icil.experiments.spec.grid_fields import frozen
from icil.experiments.spec.search_space import Distribution, Selection
from icil.io import LOCK_FILE, output_lock
from icil.suites.pixels import PIXEL_TASKS

_SCHEMA1_ADDED_FIELDS: dict[str, tuple[tuple[str, Any], ...]] = {
    **dict.fromkeys(("edm", "edm-irm"), (("energy_weight", 1.0),)),
    **dict.fromkeys(("valuedice", "valuedice-irm"), (("normalize_states", False),)),
    "icil": (
        ("inv_weight", 1.0),
        ("dyn_weight", 1.0),
        ("mi_weight", 1.0),
        ("energy_weight", 1.0),
        ("dyn_scale", "raw"),
        ("ebm_frame_pool", 2),
        ("rep_norm", "none"),
        ("dyn_learning_rate", 0.0),
    ),
}
"""Schema 1's ``ADDED_FIELDS`` of each method's config: fields added after results were committed,
oldest first, each with the value that computes what the config computed before it existed."""
_SCHEMA1_REMOVED_FIELDS: dict[str, tuple[tuple[str, Any], ...]] = {"icil": (("grad_clip_norm", 0.0),)}
"""Fields that schema-1 configs may still hold although the method no longer has them, each with
the value at which it changed nothing (ICIL's ``grad_clip_norm``, off at 0.0, removed in 355771b
unused: the calibrated CartPole ICIL cell at N = 20 was trained with it off)."""
_SCHEMA1_COLUMNS = {"selection": "paper", "config_id": "-1", "val_loglik": ""}
"""What a schema-1 table without a column meant, as written: a paper-default cell, no searched
config, no held-out log-likelihood; every other missing column (the intervals) is empty."""


def schema1_hashes(cell: Cell) -> tuple[str, ...]:
    """The hashes that ``cell``'s rows carry in schema 1: its hash, then those it had before each
    of its method's added fields existed (newest first), while those keep their earlier values."""
    fields = cell.as_json()
    for name in ("selection", "variant", "suite_options"):
        if not fields[name]:
            del fields[name]
    content = {**fields, "overrides": sorted(cell.method_overrides().items())}
    if cell.suite in PIXEL_TASKS:
        from icil.experts.atari import weights_digest

        content["demonstrator"] = weights_digest(cell.suite)
    config = cell.method_config()
    configs = [config]
    if config is not None:
        earlier = dict(config)
        for name, value in reversed(_SCHEMA1_ADDED_FIELDS.get(cell.learner, ())):
            if earlier.get(name) != value:
                break
            del earlier[name]
            configs.append(dict(earlier))
        removed = dict(_SCHEMA1_REMOVED_FIELDS.get(cell.learner, ()))
        configs += [{**each, **removed} for each in list(configs)] if removed else []
    hashes = [content_digest({**content, "method_config": each}) for each in configs]
    return tuple(dict.fromkeys(hashes))


@dataclass
class FolderReport:
    """What the migration did (or would do) in one results folder."""

    folder: Path
    state: str
    """``migrated``, ``current`` (already in this schema) or ``skipped`` (not a grid's table)."""
    rows: dict[str, int] = field(default_factory=dict)
    """Rows of each table (``results.csv``, ``superseded.csv``)."""
    mapped: dict[str, str] = field(default_factory=dict)
    """Schema-1 hash -> today's, of every hash replaced in the tables."""
    unknown: dict[str, dict[str, int]] = field(default_factory=dict)
    """Per table, the hashes that no known cell computes, left as they are, with their rows."""

    def line(self, root: Path) -> str:
        """One line for the terminal, the folder named relative to ``root``."""
        where = self.folder.relative_to(root) if self.folder != root else Path(".")
        if self.state != "migrated":
            return f"{where}: {self.state}"
        rows = ", ".join(f"{count} rows in {table}" for table, count in self.rows.items())
        text = f"{where}: {len(self.mapped)} config hashes migrated ({rows})"
        for table, hashes in self.unknown.items():
            if hashes:
                text += (
                    f"; {len(hashes)} hash(es) of {sum(hashes.values())} rows in {table} left as they are"
                    " (no known cell computes them)"
                )
        return text


def migrate_results(directory: Path, write: bool = True) -> list[FolderReport]:
    """Migrate every results folder under ``directory`` to this icil's results schema (nothing is
    written without ``write``); returns what was done in each folder. A folder already in this
    schema is left alone. A migration holds the output lock of ``directory`` and of every folder
    above it that a sweep has locked, so no sweep writes there meanwhile."""
    directory = Path(directory)
    if not directory.is_dir():
        raise IcilError(f"{directory}: not a directory (give a results root, e.g. results)")
    with contextlib.ExitStack() as locks:
        for folder in [*reversed(directory.resolve().parents), directory.resolve()] if write else []:
            if folder == directory.resolve() or (folder / LOCK_FILE).is_file():
                try:
                    locks.enter_context(output_lock(folder))
                except IcilError:
                    raise IcilError(
                        f"{folder}: a sweep is writing there; migrate once it has finished"
                    ) from None
        folders = sorted({path.parent for path in directory.rglob("results.csv")})
        reports = [_classify(folder) for folder in folders]
        pending = [report for report in reports if report.state == "migrated"]
        if pending:
            known = _builtin_hashes(directory, {name for r in pending for name in _experiments(r.folder)})
            for report in pending:
                _migrate_folder(report, known, write)
    return reports


def _classify(folder: Path) -> FolderReport:
    version = schema_version(folder)
    if version > RESULTS_SCHEMA_VERSION:
        raise IcilError(f"{folder}: results schema {version} is newer than this icil's; upgrade icil")
    if version == RESULTS_SCHEMA_VERSION:
        return FolderReport(folder, "current")
    header, _ = read_csv(folder / "results.csv")
    if any(column not in header for column in COLUMNS):
        return FolderReport(folder, "skipped (not a grid's results table)")
    return FolderReport(folder, "migrated")


def _experiments(folder: Path) -> set[str]:
    header, records = read_csv(folder / "results.csv")
    return {record[header.index("experiment")] for record in records}


def _builtin_hashes(directory: Path, experiments: set[str]) -> Mapping:
    """The schema-1 hashes of every cell of every built-in grid named ``experiments``."""
    cells = {cell for cell in _builtin_cells(directory) if cell.experiment in experiments}
    return _mapping(cells)


def _builtin_cells(directory: Path) -> Iterator[Cell]:
    """The cells of every built-in grid: quick or not, paper or selected, on its suites and on
    each suite alone, its calibrated variant read from each results root that holds the choice."""
    from icil.experiments.run.calibration import choice_reader
    from icil.experiments.spec.grid import EXPERIMENTS, SUITE_GRIDS, load_grid
    from icil.suites.clinical import SUITE_NAME
    from icil.suites.control import TASKS

    roots = _choice_roots(directory) or [directory]
    suites = (None, *(([s]) for s in (*TASKS, *PIXEL_TASKS, SUITE_NAME)))
    options = itertools.product((*EXPERIMENTS, *SUITE_GRIDS), (False, True), (None, "paper", "train-val"))
    for (experiment, quick, select), chosen, on in itertools.product(options, roots, suites):
        try:
            grid = load_grid(
                experiment, quick, select=select, chosen_variant=choice_reader(chosen), suites=on
            )
        except IcilError:  # a grid without that suite's choice, or a suite it refuses
            continue
        yield from grid.cells()


def _choice_roots(directory: Path) -> list[Path]:
    """The results roots that hold a calibration's choice: ``directory``, a folder above it or
    one inside it (``ROOT/calibration/<suite>/choice.json``, ``ROOT/table2/calibration/choice.json``)."""
    above = [directory, *directory.resolve().parents]
    roots = [
        r
        for r in above
        if any(r.glob("calibration/*/choice.json")) or (r / "table2/calibration/choice.json").is_file()
    ]
    for choice in sorted(path.resolve() for path in directory.rglob("choice.json")):
        if len(choice.parts) > 3 and (
            choice.parts[-3] == "calibration" or choice.parts[-3:-1] == ("table2", "calibration")
        ):
            roots.append(choice.parents[2])
    return list(dict.fromkeys(root.resolve() for root in roots))


def _mapping(cells: Any) -> Mapping:
    """Each schema-1 hash of ``cells`` -> (today's hash, cell); a hash that two cells with other
    hashes today compute is left out (it names neither)."""
    mapping: Mapping = {}
    ambiguous = set()
    for cell in cells:
        try:
            new, olds = cell.config_hash(), schema1_hashes(cell)
        except IcilError:  # a pixel suite without its shipped expert: no hash to compute
            continue
        for index, old in enumerate(olds):
            if old in mapping and mapping[old].new != new:
                ambiguous.add(old)
            mapping.setdefault(old, Target(new, cell, index == 0))
    return {old: target for old, target in mapping.items() if old not in ambiguous}


def _recorded_hashes(folder: Path) -> Mapping:
    """The schema-1 hashes of the cells recorded beside a table (``configs.json``, ``curves/``),
    each where the recorded fields compute the hash they are recorded under."""
    records: dict[str, Any] = {}
    for path in sorted((folder / CURVES_FOLDER).glob("*.json")):
        content = read_json(path)
        if isinstance(content, dict) and "cell" in content:
            records.setdefault(path.stem, content["cell"])
    if (folder / CONFIGS_FILE).is_file():
        for key, entry in read_json(folder / CONFIGS_FILE).items():
            if isinstance(entry, dict) and "cell" in entry:
                records[key] = entry["cell"]
    cells = []
    for key, record in records.items():
        cell = _recorded_cell(record)
        if cell is not None and key in schema1_hashes(cell):
            cells.append(cell)
    return _mapping(cells)


def _recorded_cell(record: Any) -> Cell | None:
    """The cell of a ``cell`` record (``Cell.as_json`` as JSON), or None where it is not one."""
    try:
        selection = record.get("selection")
        if selection:
            spaces = tuple(
                (method, tuple((name, Distribution(d["kind"], tuple(d["values"]))) for name, d in space))
                for method, space in selection["spaces"]
            )
            selection = Selection(**{**selection, "spaces": spaces})
        return Cell(
            **{
                **record,
                "eval_envs": tuple(record["eval_envs"]),
                "overrides": _pairs(record["overrides"]),
                "selection": selection or None,
                "variant": record.get("variant", ""),
                "suite_options": _pairs(record.get("suite_options", ())),
            }
        )
    except (AttributeError, KeyError, TypeError, ValueError):
        return None


def _pairs(pairs: Sequence[Sequence[Any]]) -> tuple[tuple[str, Any], ...]:
    return frozen({name: value for name, value in pairs})


def _migrate_folder(report: FolderReport, builtin: Mapping, write: bool) -> None:
    """Replace the schema-1 hashes of one folder's files (with ``write``), and report them."""
    mapping = {**builtin, **_recorded_hashes(report.folder)}
    for target in list(mapping.values()):  # a migration cut short: today's hashes stay
        mapping.setdefault(target.new, Target(target.new, target.cell, True))
    seen = rewrite_folder(report.folder, mapping, _SCHEMA1_COLUMNS, write)
    for table, hashes in seen.items():
        report.rows[table] = sum(hashes.values())
        report.mapped.update(
            {old: mapping[old].new for old in hashes if old in mapping and mapping[old].new != old}
        )
        report.unknown[table] = {old: rows for old, rows in hashes.items() if old not in mapping}
