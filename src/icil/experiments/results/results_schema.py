"""The version of a results folder's files: ``schema.json`` beside each results table.

A results folder (``OUT/<experiment>/[<variant>-k<k>/]<suite>/``) holds ``results.csv`` and the
files keyed by its rows' config hashes (``superseded.csv``, ``search.csv``, ``configs.json``,
``curves/``, ``partial/``); ``schema.json`` says which version of the results schema they follow,
and every write of a table writes the current one. A table without it was written before the
schema was versioned (version 1: config hashes that left a cell's empty fields out and followed
the methods' added config fields); reading one is an error that names the command migrating it
once (``icil.experiments.results.results_migration``).

Versions: 1 (unversioned, icil 0.1), 2 (``Cell.config_hash`` a digest of every field of the cell
and its method's full config; every column in every table).
"""

from __future__ import annotations

import json
from pathlib import Path

from icil.errors import IcilError
from icil.io import atomic_write

RESULTS_SCHEMA_VERSION = 2
SCHEMA_FILE = "schema.json"
"""Beside a results table: ``{"results_schema": <version>}``."""
UNVERSIONED = 1
"""The version of a results folder without ``schema.json``."""
MIGRATE_COMMAND = "icil results migrate"


def schema_version(folder: Path) -> int:
    """The results schema of ``folder`` (``UNVERSIONED`` where it has no ``schema.json``)."""
    path = Path(folder) / SCHEMA_FILE
    if not path.is_file():
        return UNVERSIONED
    try:
        version = json.loads(path.read_text(encoding="utf-8"))["results_schema"]
    except (UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError):
        raise IcilError(f'{path}: not a results schema file (expected {{"results_schema": N}})') from None
    if isinstance(version, bool) or not isinstance(version, int) or version < UNVERSIONED:
        raise IcilError(f"{path}: results_schema must be a whole number from 1, got {version!r}")
    return version


def check_schema(table: Path) -> None:
    """Refuse a table whose folder follows another results schema than this icil's."""
    table = Path(table)
    version = schema_version(table.parent)
    if version < RESULTS_SCHEMA_VERSION:
        raise IcilError(
            f"{table}: written in results schema {version}, and this icil reads schema "
            f"{RESULTS_SCHEMA_VERSION}; migrate it once with '{MIGRATE_COMMAND} {table.parent}' "
            "(or the results root above it)"
        )
    if version > RESULTS_SCHEMA_VERSION:
        raise IcilError(
            f"{table}: written in results schema {version} by a newer icil; this one reads schema "
            f"{RESULTS_SCHEMA_VERSION} (upgrade icil)"
        )


def write_schema(folder: Path) -> None:
    """Mark ``folder`` as following this icil's results schema (where it does not say so yet)."""
    path = Path(folder) / SCHEMA_FILE
    if path.is_file() and schema_version(folder) == RESULTS_SCHEMA_VERSION:
        return
    atomic_write(path, (json.dumps({"results_schema": RESULTS_SCHEMA_VERSION}) + "\n").encode())
